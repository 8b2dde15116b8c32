"""Reading (and writing) the paper's real-robot log folders (docs/design.md, "Real robot log format").

A log folder (e.g. ``train_normal_4_1``) holds::

    sensor_combine_2_5Hz.txt   one row per 2.5 Hz step: 18 numbers (0-6 joint angles [rad],
                               7-13 joint torques, 14-17 tactile), space separated, rows end with a space
    imglist_entire_2_5Hz.dat   one image path per step (whole view), relative: camera_pickup/pickup_NNNN.png
    imglist_part_2_5Hz.dat     the same for the trimmed view: camera_trim/trim_NNNN.png
    mot_features_whole.dat     optional: per image row, the 18 sensor columns then 20 CAE features
    mot_features_trimmed.dat   optional: per image row, the 18 sensor columns then 30 CAE features

Quirks handled (and reported in ``notes``):

- one more sensor row than image rows: sensor row i goes with image row i and the unmatched last sensor
  row is not a step of its own; its joint angles serve as the last step's ``action`` (the next step's
  angles), which is also how :func:`export_real_log_format` writes episodes, so export -> import is exact;
- image folders absent (the published release has no PNGs): sensors and features are served;
- a feature file holding the sequence several times over (the release's whole-view file): first copy.

Bad logs raise :class:`egg_agent.errors.DataError` with one line ``<file>:<line>: <what>``. Nothing is
unpickled: text is parsed with ``float`` and images are read with OpenCV.
"""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict

from egg_agent.atomic import atomic_path
from egg_agent.data import schema as S
from egg_agent.errors import DataError

SENSOR_FILE = "sensor_combine_2_5Hz.txt"
IMAGE_LISTS = {"whole": "imglist_entire_2_5Hz.dat", "trimmed": "imglist_part_2_5Hz.dat"}
FEATURE_FILES = {"whole": "mot_features_whole.dat", "trimmed": "mot_features_trimmed.dat"}
IMAGE_DIRS = {"whole": "camera_pickup", "trimmed": "camera_trim"}
IMAGE_NAMES = {"whole": "pickup_{:04d}.png", "trimmed": "trim_{:04d}.png"}
#: raw camera frame of step i: the whole view takes every 4th frame from 0, the trimmed one from 1
FRAME_STRIDE, FRAME_OFFSET = 4, {"whole": 0, "trimmed": 1}
SENSOR_COLS = 18
JOINT_COLS, TORQUE_COLS, TACTILE_COLS = slice(0, 7), slice(7, 14), slice(14, 18)
#: the 18 sensor columns repeated in a feature file must equal the sensor file's to this tolerance
SENSOR_MATCH_ATOL = 1e-5
#: float32 written with 9 significant digits reads back bit-exact
FLOAT_FMT = "%.9g"

_INTERP = {"area": "INTER_AREA", "linear": "INTER_LINEAR", "nearest": "INTER_NEAREST", "cubic": "INTER_CUBIC"}


def is_real_log(folder: str | os.PathLike) -> bool:
    """A folder holding any file of the real-log format (reading it then names what is missing)."""
    folder = Path(folder)
    return any((folder / f).is_file() for f in (SENSOR_FILE, *IMAGE_LISTS.values(), *FEATURE_FILES.values()))


def parse_table(path: Path, ncols: int) -> np.ndarray:
    """Parse a whitespace-separated numeric table with exactly ``ncols`` finite numbers per row.

    Trailing blank lines are ignored; any other deviation raises ``DataError("<path>:<line>: ...")``.
    """
    try:
        text = path.read_text()
    except UnicodeDecodeError:
        raise DataError(f"{path}:1: not a text file") from None
    lines = text.splitlines()
    while lines and not lines[-1].strip():
        lines.pop()
    if not lines:
        raise DataError(f"{path}:1: empty file, expected rows of {ncols} numbers")
    rows = []
    for n, line in enumerate(lines, 1):
        toks = line.split()
        if len(toks) != ncols:
            raise DataError(f"{path}:{n}: expected {ncols} numbers, found {len(toks)}")
        row = []
        for c, tok in enumerate(toks):
            try:
                x = float(tok)
            except ValueError:
                raise DataError(f"{path}:{n}: column {c + 1}: not a number: {tok[:40]!r}") from None
            if not math.isfinite(x):
                raise DataError(f"{path}:{n}: column {c + 1}: non-finite value {tok[:40]!r}")
            row.append(x)
        rows.append(row)
    return np.asarray(rows, dtype=np.float64)


def parse_list(path: Path) -> list[str]:
    try:
        lines = path.read_text().splitlines()
    except UnicodeDecodeError:
        raise DataError(f"{path}:1: not a text file") from None
    while lines and not lines[-1].strip():
        lines.pop()
    if not lines:
        raise DataError(f"{path}:1: empty image list")
    out = []
    for n, line in enumerate(lines, 1):
        p = line.strip()
        if not p or len(p.split()) != 1:
            raise DataError(f"{path}:{n}: expected one image path, found {line.strip()[:60]!r}")
        if os.path.isabs(p) or ".." in Path(p).parts:
            raise DataError(f"{path}:{n}: image path must be relative and inside the log folder, found {p!r}")
        out.append(p)
    return out


def _read_image(file: Path, size: int, interpolation: str, where: str) -> np.ndarray:
    import cv2

    img = cv2.imread(str(file), cv2.IMREAD_COLOR)
    if img is None:
        raise DataError(f"{where}: cannot read image {file}")
    if img.shape[:2] != (size, size):
        img = cv2.resize(img, (size, size), interpolation=getattr(cv2, _INTERP[interpolation]))
    return np.ascontiguousarray(img[:, :, ::-1].transpose(2, 0, 1))  # BGR HWC -> RGB CHW


def _length_error(folder: Path, sensor: Path, n_sensor: int, ref: Path, n_ref: int, what: str) -> DataError:
    if n_sensor > n_ref:
        return DataError(f"{sensor}:{n_ref + 2}: {n_sensor} sensor rows but {n_ref} rows in {ref.name} "
                         f"(expected equal, or exactly one extra sensor row)")
    return DataError(f"{ref}:{n_sensor + 1}: {n_ref} {what} rows but only {n_sensor} rows in {SENSOR_FILE}")


def read_real_log(folder: str | os.PathLike, image_size: int = 128, interpolation: str = "area"
                  ) -> tuple[TensorDict, dict, list[str]]:
    """Read one real-log folder into an episode TensorDict [T] (docs/design.md "Data schema").

    Returns ``(episode, meta, notes)``: ``meta`` is JSON-able (source "real_log", origin, length, row
    counts, what is present); ``notes`` are one-line, human-readable statements of what was done about the
    log's quirks (the CLI prints them). ``action[t]`` is the joint angles of step t+1; for the last step,
    those of the unmatched extra sensor row if there is one, else the last step's own angles.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise DataError(f"{folder}: no such log folder")
    sensor = folder / SENSOR_FILE
    if not sensor.is_file():
        if not any(folder.iterdir()):
            raise DataError(f"{folder}: empty folder, expected {SENSOR_FILE} (a real-log folder)")
        raise DataError(f"{sensor}: missing (every real-log folder needs it)")
    notes: list[str] = []
    name = folder.name
    S_rows = parse_table(sensor, SENSOR_COLS)
    n_sensor = len(S_rows)

    lists = {v: parse_list(folder / f) for v, f in IMAGE_LISTS.items() if (folder / f).is_file()}
    if len(lists) == 2 and len(lists["whole"]) != len(lists["trimmed"]):
        a, b = folder / IMAGE_LISTS["whole"], folder / IMAGE_LISTS["trimmed"]
        n_a, n_b = len(lists["whole"]), len(lists["trimmed"])
        longer, n_short = (a, n_b) if n_a > n_b else (b, n_a)
        raise DataError(f"{longer}:{n_short + 1}: image lists differ in length ({a.name}: {n_a}, {b.name}: {n_b})")

    feats_raw = {v: parse_table(folder / f, SENSOR_COLS + S.FEATURE_DIMS[v])
                 for v, f in FEATURE_FILES.items() if (folder / f).is_file()}

    # -- how many steps (rows that have images) --
    if lists:
        view0 = next(iter(lists))
        ref_file, n_steps = folder / IMAGE_LISTS[view0], len(lists[view0])
        if n_sensor not in (n_steps, n_steps + 1):
            raise _length_error(folder, sensor, n_sensor, ref_file, n_steps, "image")
    elif feats_raw:
        view0 = next(iter(feats_raw))
        ref_file, n_rows = folder / FEATURE_FILES[view0], len(feats_raw[view0])
        fits = [c for c in (n_sensor - 1, n_sensor) if c > 0 and n_rows % c == 0]
        if not fits:
            raise _length_error(folder, sensor, n_sensor, ref_file, n_rows, "feature")
        matching = [c for c in fits if np.allclose(feats_raw[view0][:c, :SENSOR_COLS], S_rows[:c],
                                                   atol=SENSOR_MATCH_ATOL, rtol=0)]
        n_steps = (matching or fits)[0]  # no match: the column check below names the first bad row
        notes.append(f"{name}: no image lists: steps paired with the rows of {ref_file.name}")
    else:
        n_steps = n_sensor
        notes.append(f"{name}: no image lists and no feature files: serving sensors only")
    if n_steps < 1:
        raise DataError(f"{sensor}:1: no step has both sensors and images")
    if n_sensor == n_steps + 1:
        what = "image" if lists else "feature"
        notes.append(f"{name}: {n_sensor} sensor rows vs {n_steps} {what} rows: paired sensor row i with {what} "
                     f"row i; the last sensor row has no {what} and only gives the last step's action")

    # -- features: one row per step (first copy if the writer appended the sequence several times) --
    feats = {}
    for view, F in feats_raw.items():
        path = folder / FEATURE_FILES[view]
        rows = len(F)
        if rows != n_steps:
            if rows > n_steps and rows % n_steps == 0:
                notes.append(f"{name}: {path.name} holds the sequence {rows // n_steps} times ({rows} rows): "
                             f"using the first copy")
            else:
                raise DataError(f"{path}:{min(rows, n_steps) + 1}: {rows} rows, expected {n_steps} "
                                f"(one row per image row)")
        F = F[:n_steps]
        bad = np.abs(F[:, :SENSOR_COLS] - S_rows[:n_steps]) > SENSOR_MATCH_ATOL
        if bad.any():
            r = int(np.argwhere(bad.any(1))[0, 0])
            raise DataError(f"{path}:{r + 1}: sensor columns differ from {SENSOR_FILE} line {r + 1}")
        feats[view] = torch.from_numpy(F[:, SENSOR_COLS:].astype(np.float32))

    # -- images (only where the image folder exists) --
    images, missing = {}, []
    for view, paths in lists.items():
        list_file = folder / IMAGE_LISTS[view]
        paths = paths[:n_steps]
        dirs = {Path(p).parts[0] if len(Path(p).parts) > 1 else "." for p in paths}
        if not all((folder / d).is_dir() for d in dirs if d != "."):
            missing.append("/".join(sorted(d for d in dirs if not (folder / d).is_dir())) + "/")
            continue
        frames = np.empty((n_steps, 3, image_size, image_size), dtype=np.uint8)
        for i, p in enumerate(paths):
            f = folder / p
            if not f.is_file():
                raise DataError(f"{list_file}:{i + 1}: image file not found: {p}")
            frames[i] = _read_image(f, image_size, interpolation, f"{list_file}:{i + 1}")
        images[view] = torch.from_numpy(frames)
    if missing:
        serve = "sensors and features" if feats else "sensors"
        notes.append(f"{name}: images missing ({', '.join(missing)} not found): serving {serve}")

    # -- the episode --
    X = torch.from_numpy(S_rows.astype(np.float32))
    T = n_steps
    joint = X[:T, JOINT_COLS].contiguous()
    nxt = X[1:T + 1, JOINT_COLS] if n_sensor > T else torch.cat([X[1:T, JOINT_COLS], X[T - 1:T, JOINT_COLS]])
    td = TensorDict({
        "observation": {"joint_angle": joint, "joint_torque": X[:T, TORQUE_COLS].contiguous(),
                        "tactile": X[:T, TACTILE_COLS].contiguous()},
        "action": nxt.contiguous(),
        "episode": torch.zeros(T, dtype=torch.int64),
    }, batch_size=[T])
    for view, im in images.items():
        td.set(S.image_key(view), im)
    for view, F in feats.items():
        td.set(S.feature_key(view), F)
    last = torch.zeros(T, 1, dtype=torch.bool)
    last[-1] = True
    td.set(S.TERMINATED, last)
    td.set(S.TRUNCATED, torch.zeros(T, 1, dtype=torch.bool))
    td.set(S.DONE, last.clone())
    meta = {
        "source": "real_log", "origin": str(folder.resolve()), "name": name, "length": T,
        "sensor_rows": n_sensor, "image_rows": len(next(iter(lists.values()))) if lists else None,
        "dropped_sensor_rows": n_sensor - T,
        # the unmatched last sensor row (float32 values), so that an export writes it back as it was
        "extra_sensor_row": [float(x) for x in X[T].tolist()] if n_sensor > T else None,
        "images": {v: v in images for v in S.VIEWS}, "features": {v: v in feats for v in S.VIEWS},
        "ingredient": None, "heat": None, "seed": None, "outcome": None,
    }
    return td, meta, notes


def _fmt_rows(A: np.ndarray) -> str:
    return "".join(" ".join(FLOAT_FMT % x for x in row) + " \n" for row in A)


def export_real_log_format(dataset, episode_index: int, folder: str | os.PathLike) -> Path:
    """Write one episode as a real-log folder (written whole in a temp folder, then renamed in).

    ``dataset`` is an :class:`~egg_agent.data.dataset.EggDataset` (or an episode TensorDict, then
    ``episode_index`` is ignored). Writes ``sensor_combine_2_5Hz.txt`` with T + 1 rows (the real logs'
    convention: the extra last row carries the last step's action as joint angles and, for an imported log,
    that log's own extra row's torque and tactile values, else repeats the last step's), both image lists (T rows, frames named as the original pipeline did), PNGs under
    ``camera_pickup/`` and ``camera_trim/`` for the views the episode has images of, and
    ``mot_features_*.dat`` for the views it has features of. Floats are written with 9 significant digits,
    so :func:`read_real_log` (at the same image size) gives back identical sensors, actions, images and
    features. Missing torque/tactile are written as zeros.
    """
    import cv2

    if isinstance(dataset, TensorDict):
        td, extra = dataset, None
    else:
        td, extra = dataset.load_episode(episode_index), dataset.episodes[episode_index].get("extra_sensor_row")
    T = td.batch_size[0]
    keys = set(td.keys(include_nested=True))
    sens = np.zeros((T + 1, SENSOR_COLS), dtype=np.float32)
    sens[:T, JOINT_COLS] = td.get(S.JOINT).numpy()
    sens[T, JOINT_COLS] = td.get(S.ACTION)[-1].numpy()
    if S.TORQUE in keys:
        sens[:T, TORQUE_COLS] = td.get(S.TORQUE).numpy()
    if S.TACTILE in keys:
        sens[:T, TACTILE_COLS] = td.get(S.TACTILE).numpy()
    sens[T, 7:] = sens[T - 1, 7:]
    if extra is not None and len(extra) == SENSOR_COLS and np.array_equal(np.float32(extra[:7]), sens[T, :7]):
        sens[T] = np.asarray(extra, dtype=np.float32)  # an imported log's own extra row
    folder = Path(folder)
    with atomic_path(folder) as tmp:
        tmp = Path(tmp)
        tmp.mkdir(parents=True)
        (tmp / SENSOR_FILE).write_text(_fmt_rows(sens))
        for view in S.VIEWS:
            rel = [f"{IMAGE_DIRS[view]}/{IMAGE_NAMES[view].format(FRAME_STRIDE * i + FRAME_OFFSET[view])}" for i in range(T)]
            (tmp / IMAGE_LISTS[view]).write_text("".join(r + "\n" for r in rel))
            if S.image_key(view) in keys:
                (tmp / IMAGE_DIRS[view]).mkdir()
                imgs = td.get(S.image_key(view)).numpy()
                for i, r in enumerate(rel):
                    bgr = np.ascontiguousarray(imgs[i].transpose(1, 2, 0)[:, :, ::-1])
                    if not cv2.imwrite(str(tmp / r), bgr):
                        raise DataError(f"{folder / r}: cannot write image")
            if S.feature_key(view) in keys:
                F = td.get(S.feature_key(view)).numpy().astype(np.float32)
                (tmp / FEATURE_FILES[view]).write_text(_fmt_rows(np.concatenate([sens[:T], F], 1)))
    return folder

"""The dataset: episodes on disk (sim demos and imported real logs alike), served to training as whole
episodes, padded batches or SliceSampler slices from one concatenated memory-mapped TorchRL storage.

``build_dataset`` turns a list of sources (sim dataset dirs, real-log folders, parents of log folders)
into one dataset directory (cached); ``EggDataset`` reads it.
"""

from __future__ import annotations

import fcntl
import hashlib
import json
import os
import shutil
from collections.abc import Mapping, Sequence
from contextlib import contextmanager
from pathlib import Path

import torch
from tensordict import TensorDict

from egg_agent.atomic import atomic_path, write_json
from egg_agent.data import schema as S
from egg_agent.data.config import NormConfig
from egg_agent.data.normalize import Normalizer
from egg_agent.data.real_log import SENSOR_FILE, is_real_log, read_real_log
from egg_agent.data.writer import EpisodeWriter, read_meta
from egg_agent.errors import ConfigError, DataError

CACHE = "cache"
FEATURES = "features"
FEATURE_INDEX = "index.json"
NORMALIZER = "normalizer.json"
#: ``meta.json`` field of a dataset whose sensor values are clipped to a training range on reading
#: (``data.out_of_range=clip``): the training normaliser's ``to_dict()``
CLIP_RANGE = "clip_to_training_range"
#: sensor keys clipped under ``CLIP_RANGE`` and the normaliser modality whose range they take
CLIP_KEYS = ((S.JOINT, "motor"), (S.ACTION, "motor"), (S.TORQUE, "torque"), (S.TACTILE, "tactile"))
#: a note says a modality lies largely outside the training range when more than this fraction is clipped
CLIP_WARN_FRACTION = 0.05


@contextmanager
def _locked(target: Path):
    """Serialise builders of ``target`` across processes (e.g. parallel Hydra multirun jobs) with an
    advisory lock on its parent folder (no lock file is left behind)."""
    target.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(target.parent, os.O_RDONLY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        fcntl.flock(fd, fcntl.LOCK_UN)
        os.close(fd)


def _fingerprint(obj) -> str:
    return hashlib.sha1(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()[:16]


class EggDataset:
    """A dataset directory (see :mod:`egg_agent.data.schema`) opened for reading.

    ``cache_dir`` (default ``<root>/cache``) receives derived data: the concatenated storage
    (``storage-<fingerprint>/``), CAE features added with :meth:`add_features` (``features/<view>/``)
    and the fitted normaliser (``normalizer.json``).
    """

    def __init__(self, root: str | os.PathLike, cache_dir: str | os.PathLike | None = None):
        self.root = Path(root)
        self.meta = read_meta(self.root)
        self.episodes: list[dict] = list(self.meta["episodes"])
        if not self.episodes:
            raise DataError(f"{self.root / S.META}: the dataset has no episodes")
        self.cache_dir = Path(cache_dir) if cache_dir is not None else self.root / CACHE
        self.notes: list[str] = list(self.meta.get("notes", []))
        #: the training range this dataset's sensor values are clipped to on reading (``data.out_of_range``)
        self.clip_range: Normalizer | None = (Normalizer.from_dict(self.meta[CLIP_RANGE])
                                              if self.meta.get(CLIP_RANGE) else None)
        self._features: dict[str, torch.Tensor] = {}
        self._offsets = [0]
        for e in self.episodes:
            self._offsets.append(self._offsets[-1] + int(e["length"]))
        self._load_features()

    # -- basic facts --
    def __len__(self) -> int:
        return len(self.episodes)

    @property
    def num_steps(self) -> int:
        return self._offsets[-1]

    @property
    def lengths(self) -> list[int]:
        return [int(e["length"]) for e in self.episodes]

    @property
    def image_size(self) -> tuple[int, int] | None:
        s = self.meta.get("image_size")
        return tuple(s) if s else None

    def episode_path(self, i: int) -> Path:
        p = Path(self.episodes[i]["path"])
        return p if p.is_absolute() else self.root / p

    def has_key(self, key) -> bool:
        """Whether every episode stores ``key`` (a tensordict key, e.g. ``"action"``)."""
        return S.key_str(key) in self._stored_keys()

    def _stored_keys(self) -> set[str]:
        """Keys (``key_str`` form) present in every episode, plus added features."""
        common = None
        for e in self.episodes:
            ks = set(e.get("keys", []))
            common = ks if common is None else common & ks
        return (common or set()) | {S.key_str(S.feature_key(v)) for v in self._features}

    @property
    def modality_info(self) -> dict[str, dict]:
        """IO modalities present in every episode, in the paper's T[t] order, e.g.
        ``{"image_whole": {"images": False, "features": True, "dim": 20}, "torque": {"dim": 7}, ...}``."""
        info = S.modalities_of(self._stored_keys())
        dims = self.feature_dims
        for k, v in info.items():
            if k.startswith("image_"):
                v["dim"] = dims.get(k[len("image_"):])
            else:
                v["dim"] = {"torque": 7, "tactile": 4, "motor": 7}[k]
        return info

    @property
    def modalities(self) -> list[str]:
        """Names of the IO modalities present (via images or features): subset of
        ``["image_whole", "image_trimmed", "torque", "tactile", "motor"]`` in that order."""
        return list(self.modality_info)

    @property
    def feature_dims(self) -> dict[str, int]:
        out = {v: int(t.shape[-1]) for v, t in self._features.items()}
        keys = self._stored_keys()
        for v in S.VIEWS:
            if v not in out and S.key_str(S.feature_key(v)) in keys:
                out[v] = int(self.load_episode(0, with_features=False).get(S.feature_key(v)).shape[-1])
        return out

    # -- episodes --
    def load_episode(self, i: int, with_features: bool = True) -> TensorDict:
        """Episode ``i`` (0-based position in the dataset) as a memory-mapped TensorDict [T].

        ``"episode"`` is set to ``i`` (unique within this dataset), ``"is_init"`` [T, 1] marks step 0
        (unless stored), and features added with :meth:`add_features` override stored ones. The tensors map
        the files copy-on-write: in-place changes stay in memory and never reach the dataset. In a dataset
        built with a training range (``data.out_of_range=clip``, :attr:`clip_range`) the joint angles,
        actions, torques and tactile values are clamped to it.
        """
        if not 0 <= i < len(self.episodes):
            raise IndexError(f"episode {i} out of range (dataset has {len(self.episodes)})")
        path = self.episode_path(i)
        try:
            td = TensorDict.load_memmap(path, allow_pickle=False, mode="r")
        except Exception as e:  # noqa: BLE001 - report which folder is broken, one line
            raise DataError(f"{path}: cannot load episode ({e.__class__.__name__}: {str(e).splitlines()[0] if str(e) else ''})") from None
        T = int(self.episodes[i]["length"])
        if td.batch_size != torch.Size([T]):
            raise DataError(f"{path}: episode has batch size {list(td.batch_size)}, meta.json says [{T}]")
        td = td.copy()
        if self.clip_range is not None:
            clip_sensors(td, self.clip_range)
        td.set(S.EPISODE, torch.full((T,), i, dtype=torch.int64))
        if S.IS_INIT not in td.keys():
            init = torch.zeros(T, 1, dtype=torch.bool)
            init[0] = True
            td.set(S.IS_INIT, init)
        if with_features:
            a, b = self._offsets[i], self._offsets[i + 1]
            for view, F in self._features.items():
                td.set(S.feature_key(view), F[a:b])
        return td

    def __getitem__(self, i: int) -> TensorDict:
        return self.load_episode(i)

    def _storage_keys(self) -> list:
        keys = self._stored_keys() | {S.key_str(S.EPISODE), S.key_str(S.IS_INIT)}
        return sorted((S.str_key(k) for k in keys), key=S.key_str)

    # -- normalisation --
    def fit_normalizer(self, ranges: NormConfig | Mapping | None = None, save: bool = True) -> Normalizer:
        """Min-max statistics of motor (joint angles and actions together, so that commands stay inside
        the range), torque and tactile over all episodes of this (training) dataset, with the target
        ``ranges`` (paper defaults when ``None``). Saved to ``<cache_dir>/normalizer.json`` unless
        ``save=False``."""
        if ranges is None:
            ranges = NormConfig()
        if hasattr(ranges, "as_dict"):
            ranges = ranges.as_dict()
        elif not isinstance(ranges, Mapping):  # an OmegaConf node with motor/torque/tactile
            ranges = {k: tuple(getattr(ranges, k)) for k in ("motor", "torque", "tactile")}
        keys = self._stored_keys()
        mods = {"motor": [S.JOINT, S.ACTION]}
        if S.key_str(S.TORQUE) in keys:
            mods["torque"] = [S.TORQUE]
        if S.key_str(S.TACTILE) in keys:
            mods["tactile"] = [S.TACTILE]
        data = {m: [] for m in mods}
        for i in range(len(self)):
            td = self.load_episode(i, with_features=False)
            for m, ks in mods.items():
                data[m] += [torch.as_tensor(td.get(k)).float() for k in ks]
        norm = Normalizer.fit({m: torch.cat(v) for m, v in data.items()}, {m: tuple(ranges[m]) for m in mods})
        if save:
            write_json(self.cache_dir / NORMALIZER, norm.to_dict())
        return norm

    # -- the concatenated storage --
    def storage_fingerprint(self) -> str:
        feats = {v: self._feature_index(v) for v in sorted(self._features)}
        return _fingerprint({"version": S.VERSION, "episodes": [[e["id"], str(self.episode_path(i)), e["length"]]
                             for i, e in enumerate(self.episodes)],
                             "keys": [S.key_str(k) for k in self._storage_keys()], "features": feats})

    def to_storage(self):
        """A ``TensorStorage`` over all episodes concatenated in one memory-mapped TensorDict [N]
        (built once with ``memmap_like`` into ``<cache_dir>/storage-<fingerprint>/``; stale ones removed)."""
        from torchrl.data import TensorStorage

        return TensorStorage(self.concatenated())

    def concatenated(self) -> TensorDict:
        """All episodes in one memory-mapped TensorDict [N] (keys common to all episodes)."""
        path = self.cache_dir / f"storage-{self.storage_fingerprint()}"
        with _locked(path):
            if not (path / "meta.json").exists():
                keys = self._storage_keys()
                proto = self.load_episode(0).select(*keys)[0]
                with atomic_path(path) as tmp:
                    big = proto.expand(self.num_steps).memmap_like(prefix=tmp)
                    for i in range(len(self)):
                        a, b = self._offsets[i], self._offsets[i + 1]
                        big[a:b].update_(self.load_episode(i).select(*keys))
                    del big
                for old in self.cache_dir.glob("storage-*"):
                    if old != path and old.is_dir():
                        shutil.rmtree(old, ignore_errors=True)
        return TensorDict.load_memmap(path, allow_pickle=False, mode="r")

    def replay_buffer(self, slice_len: int | None = None, batch_episodes: int = 8, seed: int = 0,
                      replacement: bool = False):
        """A ``TensorDictReplayBuffer`` over :meth:`to_storage` serving [batch_episodes, L] batches
        (``output_layout="batch_time"``) that never cross an episode boundary (``traj_key="episode"``).

        ``slice_len`` None/0: whole episodes (L = the longest episode; shorter ones are padded, see
        ``("collector", "mask")``). Without replacement (default) iterating the buffer is one epoch: every
        episode once (one slice each when ``slice_len`` is shorter than the episode). ``is_init`` marks
        every slice start; ``("next", "truncated")`` every slice end.
        """
        from torchrl.data import (
            ImmutableDatasetWriter,
            SliceSampler,
            SliceSamplerWithoutReplacement,
            TensorDictReplayBuffer,
        )

        L = int(slice_len) if slice_len else max(self.lengths)
        kw = dict(num_slices=int(batch_episodes), traj_key=S.EPISODE, strict_length=False, output_layout="batch_time")
        sampler = SliceSampler(cache_values=True, **kw) if replacement else SliceSamplerWithoutReplacement(**kw)
        return TensorDictReplayBuffer(storage=self.to_storage(), sampler=sampler, writer=ImmutableDatasetWriter(),
                                      batch_size=int(batch_episodes) * L,
                                      generator=torch.Generator().manual_seed(int(seed)))

    def padded_episodes(self, keys: Sequence | None = None, indices: Sequence[int] | None = None
                        ) -> tuple[TensorDict, torch.Tensor]:
        """Whole episodes stacked and zero-padded to the longest: ``(TensorDict [B, Tmax], mask [B, Tmax])``
        (mask True on real steps). ``keys``: which entries (default: everything but images)."""
        indices = list(range(len(self))) if indices is None else list(indices)
        if keys is None:
            keys = [k for k in self._storage_keys() if not (isinstance(k, tuple) and k[:2] == ("observation", "image"))]
        eps = [self.load_episode(i).select(*keys) for i in indices]
        Tmax = max(e.batch_size[0] for e in eps)
        out = eps[0][0].expand(len(eps), Tmax).clone().zero_()
        mask = torch.zeros(len(eps), Tmax, dtype=torch.bool)
        for b, e in enumerate(eps):
            T = e.batch_size[0]
            out[b, :T] = e
            mask[b, :T] = True
        return out, mask

    # -- CAE features ("features" training stage) --
    def _feature_index(self, view: str) -> dict:
        return {"view": view, "ids": [int(e["id"]) for e in self.episodes], "lengths": self.lengths,
                "dim": int(self._features[view].shape[-1]) if view in self._features else None}

    def _load_features(self) -> None:
        base = self.cache_dir / FEATURES
        for view in S.VIEWS:
            d = base / view
            if not (d / FEATURE_INDEX).exists():
                continue
            idx = json.loads((d / FEATURE_INDEX).read_text())
            if idx.get("ids") != [int(e["id"]) for e in self.episodes] or idx.get("lengths") != self.lengths:
                continue  # features of another version of the dataset: ignored (recomputed by the caller)
            self._features[view] = TensorDict.load_memmap(d / "data", allow_pickle=False, mode="r")["feature"]

    def add_features(self, view: str, features_per_episode) -> None:
        """Store CAE features of ``view`` ("whole" | "trimmed") for every episode, atomically, in
        ``<cache_dir>/features/<view>/``; afterwards they appear as ``("observation", "feature", view)``
        in episodes, padded batches and the storage (overriding features stored with the episodes).
        ``features_per_episode``: a list of [T_i, D] tensors (dataset order) or one [num_steps, D] tensor."""
        if view not in S.VIEWS:
            raise ValueError(f"view must be one of {S.VIEWS}, got {view!r}")
        if isinstance(features_per_episode, torch.Tensor):
            F = features_per_episode
        else:
            feats = list(features_per_episode)
            if len(feats) != len(self):
                raise ValueError(f"expected features for {len(self)} episodes, got {len(feats)}")
            for i, (f, T) in enumerate(zip(feats, self.lengths)):
                if f.shape[0] != T:
                    raise ValueError(f"episode {i}: {f.shape[0]} feature rows for {T} steps")
            F = torch.cat([torch.as_tensor(f) for f in feats])
        F = F.detach().to("cpu", torch.float32)
        if F.dim() != 2 or F.shape[0] != self.num_steps:
            raise ValueError(f"expected features [{self.num_steps}, D], got {list(F.shape)}")
        if not torch.isfinite(F).all():
            raise DataError(f"{view} features: non-finite values")
        d = self.cache_dir / FEATURES / view
        with atomic_path(d) as tmp:
            Path(tmp).mkdir(parents=True)
            TensorDict({"feature": F}, batch_size=[F.shape[0]]).memmap(prefix=Path(tmp) / "data")
            idx = {"view": view, "ids": [int(e["id"]) for e in self.episodes], "lengths": self.lengths,
                   "dim": int(F.shape[-1])}
            (Path(tmp) / FEATURE_INDEX).write_text(json.dumps(idx) + "\n")
        self._features[view] = TensorDict.load_memmap(d / "data", allow_pickle=False, mode="r")["feature"]


# ---------------------------------------------------------------------------------------------------
# building a dataset from sources


def _stat(p: Path) -> list:
    st = p.stat()
    return [p.name, st.st_size, st.st_mtime_ns]


def _log_signature(folder: Path) -> list:
    sig = []
    for p in sorted(folder.iterdir()):
        if p.is_file():
            sig.append(_stat(p))
        elif p.is_dir():
            sig.append([p.name, p.stat().st_mtime_ns, sum(1 for _ in p.iterdir())])
    return sig


def resolve_sources(paths: Sequence[str | os.PathLike]) -> list[tuple[str, Path]]:
    """Expand ``paths`` into ``[("sim"|"real_log", folder), ...]``: a dataset dir (``meta.json``), a
    real-log folder (``sensor_combine_2_5Hz.txt``) or a parent whose sub-folders are such (sorted)."""
    out = []
    for p in paths:
        p = Path(os.path.expanduser(str(p)))
        if not p.is_dir():
            raise DataError(f"{p}: no such folder (data.paths / data.eval_dirs)")
        if (p / S.META).is_file():
            out.append(("sim", p))
        elif is_real_log(p):
            out.append(("real_log", p))
        else:
            subs = sorted(q for q in p.iterdir() if q.is_dir())
            found = [("sim", q) if (q / S.META).is_file() else ("real_log", q)
                     for q in subs if (q / S.META).is_file() or is_real_log(q)]
            if not found:
                if not any(p.iterdir()):
                    raise DataError(f"{p}: empty folder, expected a real-log folder ({SENSOR_FILE}) or a dataset (meta.json)")
                raise DataError(f"{p}: not a dataset (no meta.json), not a real-log folder (no {SENSOR_FILE}) "
                                f"and no sub-folder is either")
            out.extend(found)
    if not out:
        raise DataError("data.paths: no data given")
    return out


def clip_sensors(td: TensorDict, norm: Normalizer) -> dict[str, tuple[int, int]]:
    """Clamp the sensor entries of episode ``td`` (in place, new tensors) to the training [min, max] of
    ``norm``; returns ``{key: (values outside, values)}`` for the keys present (:data:`CLIP_KEYS`)."""
    keys = set(td.keys(include_nested=True))
    counts = {}
    for key, m in CLIP_KEYS:
        if key in keys and m in norm.stats:
            x = td.get(key)
            counts[S.key_str(key)] = (int(norm.outside(m, x).sum()), int(x.numel()))
            td.set(key, norm.clip_raw(m, x))
    return counts


def _clip_note(entry: dict, path: Path, counts: dict[str, tuple[int, int]]) -> str:
    """One line: which file of episode ``entry`` was clipped, and how many values per modality."""
    where = Path(entry["origin"]) / SENSOR_FILE if entry.get("source") == "real_log" and entry.get("origin") else path
    name = entry.get("name") or f"episode {entry['id']}"
    by_mod: dict[str, list[int]] = {}
    for key, m in CLIP_KEYS:
        k = S.key_str(key)
        if k in counts:
            label = "actions" if key == S.ACTION else "joint angles" if m == "motor" else m
            c = by_mod.setdefault(label, [0, 0])
            c[0] += counts[k][0]
            c[1] += counts[k][1]
    if not any(n for n, _ in by_mod.values()):
        return f"{name}: {where}: every sensor value inside the training range (data.out_of_range=clip: nothing clipped)"
    parts = [f"{m} {n}/{tot} ({100 * n / max(tot, 1):.1f}%)" for m, (n, tot) in by_mod.items()]
    far = [m for m, (n, tot) in by_mod.items() if n > CLIP_WARN_FRACTION * tot]
    line = (f"{name}: {where}: values outside the training range clipped to it, i.e. normalised to the target "
            f"interval (data.out_of_range=clip): " + ", ".join(parts))
    if far:
        line += (f"; more than {CLIP_WARN_FRACTION:.0%} of its {', '.join(far)} lie outside what the model was "
                 f"trained on")
    return line


def build_dataset(paths: Sequence[str | os.PathLike], out_dir: str | os.PathLike, image_size: int = 128,
                  interpolation: str = "area", clip_range: Normalizer | None = None) -> EggDataset:
    """One dataset at ``out_dir`` from ``paths`` (see :func:`resolve_sources`).

    Real logs are imported (read, checked, written in the on-disk format); episodes of sim datasets are
    referenced and read in place. The result is cached: if ``out_dir`` was built from the same sources
    (same files, sizes, mtimes) with the same settings it is reused. The build happens in a temp folder
    renamed onto ``out_dir`` at the end, so a bad log (``DataError``) leaves nothing half-written and
    an earlier build intact. Notes about the logs' quirks are in ``dataset.notes``.

    ``clip_range`` (a training normaliser; ``data.out_of_range=clip`` for held-out data): the dataset's
    joint angles, actions, torques and tactile values are clamped to its training [min, max] whenever
    they are read (:meth:`EggDataset.load_episode`), and a note per episode names the file and how many
    values of each modality lay outside.
    """
    out_dir = Path(out_dir)
    sources = resolve_sources(paths)
    with _locked(out_dir):
        return _build_dataset(sources, out_dir, int(image_size), interpolation, clip_range)


def _build_dataset(sources, out_dir: Path, image_size: int, interpolation: str,
                   clip_range: Normalizer | None = None) -> EggDataset:
    sig = []
    for kind, p in sources:
        sig.append([kind, str(p.resolve()), _stat(p / S.META) if kind == "sim" else _log_signature(p)])
    key = {"version": S.VERSION, "image_size": int(image_size), "interpolation": interpolation, "sources": sig}
    if clip_range is not None:
        key["clip_range"] = clip_range.to_dict()
    fp = _fingerprint(key)
    if (out_dir / S.META).is_file():
        try:
            old = read_meta(out_dir)
        except DataError:
            old = {}
        if old.get("build", {}).get("fingerprint") == fp:
            return EggDataset(out_dir)
        if "build" not in old:
            raise DataError(f"{out_dir}: holds a dataset that was not built from sources; refusing to overwrite it")
    elif out_dir.exists() and any(out_dir.iterdir()):
        raise DataError(f"{out_dir}: exists and is not a built dataset; refusing to overwrite it")

    notes: list[str] = []
    with atomic_path(out_dir) as tmp:
        w = EpisodeWriter(tmp, image_size=image_size, source="real_log")
        for kind, p in sources:
            if kind == "real_log":
                td, meta, n = read_real_log(p, image_size=image_size, interpolation=interpolation)
                notes.extend(n)
                w.append(td, meta)
            else:
                src = EggDataset(p)
                for i, e in enumerate(src.episodes):
                    entry = dict(e)
                    entry.setdefault("origin", str(p.resolve()))
                    w.append_reference(src.episode_path(i), entry)
        fields = {}
        if clip_range is not None:  # count on the stored values, then declare the range (clipped on reading)
            plain = EggDataset(tmp)
            for i, entry in enumerate(plain.episodes):
                counts = clip_sensors(plain.load_episode(i, with_features=False), clip_range)
                notes.append(_clip_note(entry, plain.episode_path(i), counts))
            fields[CLIP_RANGE] = clip_range.to_dict()
        w.set_fields(notes=notes, build={"fingerprint": fp, "sources": [[k, str(p.resolve())] for k, p in sources],
                                         "image_size": int(image_size), "interpolation": interpolation}, **fields)
    return EggDataset(out_dir)


def dataset_from_config(cfg, which: str = "train", root: str | os.PathLike | None = None,
                        work_dir: str | os.PathLike | None = None) -> EggDataset:
    """Build/open the training (``which="train"``: ``cfg.paths``) or held-out (``"eval"``:
    ``cfg.eval_dirs``) dataset of a :class:`~egg_agent.data.config.DataConfig`. It goes to
    ``<cfg.cache_dir or root or ./outputs/datasets>/<which>-<hash of the paths and settings>``.
    ``work_dir``: the returned dataset's ``cache_dir`` (storage, CAE features, normaliser), e.g. a run
    dir, so that runs with different CAEs do not share features (default: inside the dataset).

    ``cfg.out_of_range == "clip"`` (held-out data only): the held-out dataset is built with the training
    range (min-max of ``cfg.paths`` as :meth:`EggDataset.fit_normalizer` fits it with ``cfg.norm``) and its
    sensor values are clipped to it (:func:`build_dataset`'s ``clip_range``; notes per file), in a folder
    of its own (``eval-<hash>-clip-<hash of the range>``)."""
    paths = list(cfg.paths if which == "train" else cfg.eval_dirs)
    if not paths:
        raise DataError(f"data.{'paths' if which == 'train' else 'eval_dirs'}: expected at least one folder, found []")
    base = Path(cfg.cache_dir) if cfg.cache_dir else Path(root) if root else Path.cwd() / "outputs" / "datasets"
    key = _fingerprint([str(Path(p).resolve()) for p in paths] + [int(cfg.image_size), str(cfg.interpolation)])
    clip_range, name = None, f"{which}-{key}"
    if which == "eval" and str(getattr(cfg, "out_of_range", "keep")) == "clip":
        clip_range = training_range(cfg, root)
        name = f"{name}-clip-{_fingerprint(clip_range.to_dict())}"
    ds = build_dataset(paths, base / name, image_size=int(cfg.image_size),
                       interpolation=str(cfg.interpolation), clip_range=clip_range)
    return ds if work_dir is None else EggDataset(ds.root, cache_dir=Path(work_dir))


def training_range(cfg, root: str | os.PathLike | None = None) -> Normalizer:
    """The training normaliser of a :class:`~egg_agent.data.config.DataConfig`: min-max of the training
    data (``cfg.paths``, built/opened as :func:`dataset_from_config` does) with ``cfg.norm``'s intervals --
    the statistics the ``train`` command fits (nothing is written)."""
    if not list(cfg.paths):
        raise ConfigError("data.out_of_range=clip: the training range comes from data.paths, which is empty")
    return dataset_from_config(cfg, "train", root).fit_normalizer(cfg.norm, save=False)

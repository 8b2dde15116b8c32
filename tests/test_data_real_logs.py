"""Real-log import (the paper's recording format), its quirks, bad logs, and export -> import."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest
import torch

from egg_agent.data import EggDataset, build_dataset, export_real_log_format, read_real_log
from egg_agent.errors import DataError
from tests.conftest import REAL_LOGS, have_paper_logs
from tests.fixtures.data_fixtures import SENSOR, make_episode, write_log

#: "paper": the paper's train log, where shared/ is there; "written": a small log in the same shape written by
#: the test (sensors with the extra row, both image lists, both feature files, no image files)
LOG_SOURCES = (["paper"] if have_paper_logs() else []) + ["written"]


@pytest.fixture(params=LOG_SOURCES)
def real_format_log(request, tmp_path) -> tuple[Path, int]:
    """(folder, image rows T) of a log in the real-log format as the paper's are: no images, only features."""
    if request.param == "paper":
        return REAL_LOGS / "train_normal_4_1", 529
    write_log(tmp_path / "written_log", T=11, images=False)
    return tmp_path / "written_log", 11


@pytest.mark.parametrize("name,sensor_rows,T", [("train_normal_4_1", 530, 529), ("test_normal_4_1", 491, 490)])
def test_real_logs_load(paper_logs, name, sensor_rows, T):
    td, meta, notes = read_real_log(paper_logs / name)
    assert td.batch_size == torch.Size([T])
    assert td["observation", "joint_angle"].shape == (T, 7) and td["observation", "joint_angle"].dtype == torch.float32
    assert td["observation", "joint_torque"].shape == (T, 7)
    assert td["observation", "tactile"].shape == (T, 4)
    assert td["observation", "feature", "whole"].shape == (T, 20)
    assert td["observation", "feature", "trimmed"].shape == (T, 30)
    assert td["action"].shape == (T, 7) and td["episode"].dtype == torch.int64
    for k in ("done", "terminated", "truncated"):
        assert td["next", k].shape == (T, 1) and td["next", k].dtype == torch.bool
    assert td["next", "done"][-1].item() and not td["next", "done"][:-1].any()
    assert ("observation", "image", "whole") not in td.keys(include_nested=True)
    f = td["observation", "feature", "trimmed"]
    assert 0 <= f.min() and f.max() <= 1
    # first sensor row is all zeros but its joint angles; action = next step's angles, incl. the extra row
    raw = np.loadtxt(paper_logs / name / SENSOR)
    assert raw.shape == (sensor_rows, 18)
    assert torch.equal(td["observation", "joint_angle"], torch.from_numpy(raw[:T, :7].astype(np.float32)))
    assert torch.equal(td["action"], torch.from_numpy(raw[1:T + 1, :7].astype(np.float32)))
    assert meta["sensor_rows"] == sensor_rows and meta["length"] == T and meta["dropped_sensor_rows"] == 1
    text = "\n".join(notes)
    assert f"{sensor_rows} sensor rows vs {T} image rows" in text
    assert "images missing" in text and "serving sensors and features" in text


def test_real_logs_build_dataset_and_cache(tmp_path, real_format_log):
    log, T = real_format_log
    ds = build_dataset([str(log)], tmp_path / "ds")
    assert len(ds) == 1 and ds.lengths == [T]
    assert ds.modalities == ["image_whole", "image_trimmed", "torque", "tactile", "motor"]
    assert ds.modality_info["image_whole"] == {"images": False, "features": True, "dim": 20}
    assert ds.feature_dims == {"whole": 20, "trimmed": 30}
    assert any("images missing" in n for n in ds.notes)
    mtime = (tmp_path / "ds" / "meta.json").stat().st_mtime_ns
    ds2 = build_dataset([str(log)], tmp_path / "ds")  # cached: not rebuilt
    assert (tmp_path / "ds" / "meta.json").stat().st_mtime_ns == mtime and ds2.notes == ds.notes


def test_real_log_export_import_exact(tmp_path, real_format_log):
    log, T = real_format_log
    ds = build_dataset([str(log)], tmp_path / "ds")
    out = export_real_log_format(ds, 0, tmp_path / "exported")
    assert len((out / SENSOR).read_text().splitlines()) == T + 1  # the +1 sensor row convention
    assert all(line.endswith(" ") for line in (out / SENSOR).read_text().splitlines())
    back, meta, notes = read_real_log(out)
    orig = ds.load_episode(0)
    for key in orig.keys(include_nested=True, leaves_only=True):
        if key in ("is_init", "episode"):
            continue
        assert torch.equal(back.get(key), orig.get(key)), key
    # the exported files equal the original files numerically
    np.testing.assert_array_equal(np.loadtxt(out / SENSOR).astype(np.float32),
                                  np.loadtxt(log / SENSOR).astype(np.float32))


def test_synthetic_log_with_images(tmp_path):
    arr = write_log(tmp_path / "log", T=6, hw=(24, 32))
    td, meta, notes = read_real_log(tmp_path / "log", image_size=16)
    assert td.batch_size == torch.Size([6])
    for v in ("whole", "trimmed"):
        im = td["observation", "image", v]
        assert im.dtype == torch.uint8 and im.shape == (6, 3, 16, 16)
    assert meta["images"] == {"whole": True, "trimmed": True}
    assert not any("images missing" in n for n in notes)
    # at native size the pixels come back exactly, RGB channel order, CHW
    write_log(tmp_path / "sq", T=4, hw=(16, 16), seed=1)
    arr = write_log(tmp_path / "sq", T=4, hw=(16, 16), seed=1)
    td, _, _ = read_real_log(tmp_path / "sq", image_size=16)
    assert torch.equal(td["observation", "image", "whole"], torch.from_numpy(arr["images"]["whole"]).permute(0, 3, 1, 2))


def test_synthetic_export_import_with_images(tmp_path):
    write_log(tmp_path / "log", T=5, hw=(20, 20))
    ds = build_dataset([str(tmp_path / "log")], tmp_path / "ds", image_size=12)
    assert ds.modality_info["image_whole"]["images"] and ds.image_size == (12, 12)
    out = export_real_log_format(ds, 0, tmp_path / "exp")
    assert (out / "camera_pickup" / "pickup_0004.png").is_file() and (out / "camera_trim" / "trim_0005.png").is_file()
    assert (out / "mot_features_whole.dat").is_file()
    back, _, notes = read_real_log(out, image_size=12)
    orig = ds.load_episode(0)
    for key in orig.keys(include_nested=True, leaves_only=True):
        if key not in ("is_init", "episode"):
            assert torch.equal(back.get(key), orig.get(key)), key


def test_sensor_only_and_repeated_features(tmp_path):
    write_log(tmp_path / "a", T=5, images=False, features=False, lists=False, extra_row=False)
    td, meta, notes = read_real_log(tmp_path / "a")
    assert td.batch_size == torch.Size([5]) and "sensors only" in notes[0]
    assert torch.equal(td["action"][-1], td["observation", "joint_angle"][-1])  # last step: repeat
    arr = write_log(tmp_path / "b", T=7, images=False, feature_copies=3)
    td, meta, notes = read_real_log(tmp_path / "b")
    assert td.batch_size == torch.Size([7])
    assert any("3 times" in n for n in notes)
    assert torch.equal(td["observation", "feature", "whole"], torch.from_numpy(arr["features"]["whole"].astype(np.float32)))


def _bad(tmp_path, edit) -> Path:
    folder = tmp_path / "bad"
    write_log(folder, T=6, hw=(8, 8))
    edit(folder)
    return folder


def _replace_line(path: Path, n: int, fn):
    lines = path.read_text().splitlines(keepends=True)
    lines[n - 1] = fn(lines[n - 1])
    path.write_text("".join(lines))


BAD = {
    "columns": (lambda f: _replace_line(f / SENSOR, 3, lambda s: " ".join(s.split()[:17]) + " \n"),
                SENSOR, 3, "expected 18 numbers, found 17"),
    "nan": (lambda f: _replace_line(f / SENSOR, 2, lambda s: "nan " + " ".join(s.split()[1:]) + " \n"),
            SENSOR, 2, "non-finite"),
    "inf": (lambda f: _replace_line(f / "mot_features_whole.dat", 5, lambda s: " ".join(s.split()[:-1]) + " inf\n"),
            "mot_features_whole.dat", 5, "non-finite"),
    "text": (lambda f: _replace_line(f / SENSOR, 4, lambda s: " ".join(s.split()[:5] + ["abc"] + s.split()[6:]) + " \n"),
             SENSOR, 4, "not a number: 'abc'"),
    "length": (lambda f: (f / SENSOR).write_text((f / SENSOR).read_text() + (f / SENSOR).read_text().splitlines(True)[0] * 2),
               SENSOR, 8, "9 sensor rows but 6 rows"),
    "short_sensor": (lambda f: (f / SENSOR).write_text("".join((f / SENSOR).read_text().splitlines(True)[:4])),
                     "imglist_entire_2_5Hz.dat", 5, "only 4 rows"),
    "lists": (lambda f: (f / "imglist_part_2_5Hz.dat").write_text("".join((f / "imglist_part_2_5Hz.dat").read_text().splitlines(True)[:5])),
              "imglist_entire_2_5Hz.dat", 6, "image lists differ"),
    "missing_image": (lambda f: (f / "camera_trim" / "trim_0009.png").unlink(),
                      "imglist_part_2_5Hz.dat", 3, "image file not found: camera_trim/trim_0009.png"),
    "corrupt_image": (lambda f: (f / "camera_pickup" / "pickup_0004.png").write_bytes(b"not a png"),
                      "imglist_entire_2_5Hz.dat", 2, "cannot read image"),
    "feature_cols": (lambda f: _replace_line(f / "mot_features_trimmed.dat", 1, lambda s: s.rstrip() + " 0.5\n"),
                     "mot_features_trimmed.dat", 1, "expected 48 numbers, found 49"),
    "feature_mismatch": (lambda f: _replace_line(f / "mot_features_whole.dat", 2, lambda s: "9 " + " ".join(s.split()[1:]) + "\n"),
                         "mot_features_whole.dat", 2, "sensor columns differ"),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_logs_one_line_no_partial_output(tmp_path, case):
    edit, fname, line, what = BAD[case]
    folder = _bad(tmp_path, edit)
    with pytest.raises(DataError) as ei:
        read_real_log(folder, image_size=8)
    msg = str(ei.value)
    assert "\n" not in msg
    assert msg.startswith(f"{folder / fname}:{line}: "), msg
    assert what in msg, msg
    out = tmp_path / "out"
    with pytest.raises(DataError):
        build_dataset([str(folder)], out, image_size=8)
    assert not out.exists() and not [p for p in tmp_path.iterdir() if p.name.startswith(".out")]


def test_empty_folder_and_no_sensor_file(tmp_path):
    (tmp_path / "empty").mkdir()
    with pytest.raises(DataError, match=r"empty folder") as ei:
        build_dataset([str(tmp_path / "empty")], tmp_path / "out")
    assert str(tmp_path / "empty") in str(ei.value) and "\n" not in str(ei.value)
    with pytest.raises(DataError, match=r"empty folder"):
        read_real_log(tmp_path / "empty")
    (tmp_path / "nosensor").mkdir()
    (tmp_path / "nosensor" / "imglist_entire_2_5Hz.dat").write_text("camera_pickup/pickup_0000.png\n")
    with pytest.raises(DataError, match=re.escape(f"{tmp_path / 'nosensor' / SENSOR}: missing")):
        read_real_log(tmp_path / "nosensor")
    with pytest.raises(DataError, match=re.escape(f"{tmp_path / 'nosensor' / SENSOR}: missing")):
        build_dataset([str(tmp_path / "nosensor")], tmp_path / "out")
    (tmp_path / "log").mkdir()
    (tmp_path / "log" / SENSOR).write_text("\n\n")
    with pytest.raises(DataError, match=re.escape(f"{tmp_path / 'log' / SENSOR}:1: empty file")):
        read_real_log(tmp_path / "log")
    with pytest.raises(DataError, match="no such folder"):
        build_dataset([str(tmp_path / "nope")], tmp_path / "out")
    assert not (tmp_path / "out").exists()


def test_failed_rebuild_keeps_previous_build(tmp_path):
    write_log(tmp_path / "p" / "log1", T=4, images=False)
    ds = build_dataset([str(tmp_path / "p")], tmp_path / "ds")
    assert len(ds) == 1
    write_log(tmp_path / "p" / "log2", T=4, images=False)
    (tmp_path / "p" / "log2" / SENSOR).write_text("1 2 3\n")
    with pytest.raises(DataError, match="log2"):
        build_dataset([str(tmp_path / "p")], tmp_path / "ds")
    assert len(EggDataset(tmp_path / "ds")) == 1  # the earlier build is intact
    (tmp_path / "p" / "log2" / SENSOR).unlink()
    write_log(tmp_path / "p" / "log2", T=4, images=False, seed=3)
    assert len(build_dataset([str(tmp_path / "p")], tmp_path / "ds")) == 2  # sources changed -> rebuilt


def test_sim_episode_export_import(tmp_path):
    """A sim episode exports too; sensors, images and features come back exactly; the action (not part
    of the real-log format) comes back as the next step's joint angles, the last one as exported."""
    from egg_agent.data import EpisodeWriter

    w = EpisodeWriter(tmp_path / "sim", image_size=8)
    w.append(make_episode(6, image_size=8, features=True), {"key": "a"})
    ds = EggDataset(tmp_path / "sim")
    out = export_real_log_format(ds, 0, tmp_path / "exp")
    back, meta, notes = read_real_log(out, image_size=8)
    orig = ds.load_episode(0)
    for key in [("observation", k) for k in ("joint_angle", "joint_torque", "tactile")] + [
            ("observation", m, v) for m in ("image", "feature") for v in ("whole", "trimmed")]:
        assert torch.equal(back.get(key), orig.get(key)), key
    ja = orig["observation", "joint_angle"]
    assert torch.equal(back["action"], torch.cat([ja[1:], orig["action"][-1:]]))


def test_features_without_image_lists(tmp_path):
    arr = write_log(tmp_path / "f", T=5, images=False, lists=False)
    td, meta, notes = read_real_log(tmp_path / "f")
    assert td.batch_size == torch.Size([5]) and meta["dropped_sensor_rows"] == 1
    assert any("6 sensor rows vs 5 feature rows" in n for n in notes)
    assert torch.equal(td["observation", "feature", "trimmed"], torch.from_numpy(arr["features"]["trimmed"].astype(np.float32)))

"""EpisodeWriter: on-disk layout, meta.json, crash safety (exception and SIGKILL mid-episode), resume."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
import torch

from egg_agent.data import EggDataset, EpisodeWriter, build_dataset
from egg_agent.errors import DataError
from tests.fixtures.data_fixtures import make_episode

ROOT = Path(__file__).resolve().parents[1]


def test_layout_and_meta(tmp_path):
    w = EpisodeWriter(tmp_path / "d", image_size=16, extra={"collect": {"trials": 1}})
    for i, T in enumerate((5, 9)):
        ep_id = w.append(make_episode(T, seed=i), {"key": f"plain@190#{i}", "ingredient": "plain", "heat": 190,
                                                    "seed": i, "outcome": {"success": True}})
        assert ep_id == i
    assert w.has("plain@190#1") and not w.has("plain@180#0") and w.done_keys() == {"plain@190#0", "plain@190#1"}
    with pytest.raises(ValueError):
        w.append(make_episode(3), {"key": "plain@190#0"})
    assert (tmp_path / "d" / "episodes" / "000001" / "episode.json").is_file()
    meta = json.loads((tmp_path / "d" / "meta.json").read_text())
    assert meta["format"] == "egg_agent.dataset" and meta["version"] == 1 and meta["collect"] == {"trials": 1}
    assert meta["num_episodes"] == 2 and meta["num_steps"] == 14 and meta["image_size"] == [16, 16]
    e = meta["episodes"][1]
    assert e["id"] == 1 and e["length"] == 9 and e["path"] == "episodes/000001" and e["source"] == "sim"
    assert e["heat"] == 190 and "observation/image/whole" in e["keys"] and "expert_phase" in e["keys"]
    assert list(meta["modalities"]) == ["image_whole", "image_trimmed", "torque", "tactile", "motor"]
    ds = EggDataset(tmp_path / "d")
    td = ds.load_episode(1)
    src = make_episode(9, seed=1)
    assert torch.equal(td["observation", "image", "trimmed"], src["observation", "image", "trimmed"])
    assert torch.equal(td["expert_phase"], src["expert_phase"]) and td["episode"].unique().tolist() == [1]
    assert td["next", "done"][:, 0].tolist() == [False] * 8 + [True] and td["is_init"][0].item()
    # wrong image size / missing action are refused
    with pytest.raises(DataError, match="16x16"):
        w.append(make_episode(3, image_size=8))
    bad = make_episode(3).exclude("action")
    with pytest.raises(DataError, match="action"):
        w.append(bad)
    assert len(EggDataset(tmp_path / "d")) == 2


def test_exception_mid_episode_leaves_nothing(tmp_path, monkeypatch):
    w = EpisodeWriter(tmp_path / "d")
    w.append(make_episode(4), {"key": "a"})
    from tensordict import TensorDict

    def boom(self, *a, **k):
        raise RuntimeError("disk full")

    monkeypatch.setattr(TensorDict, "memmap", boom)
    with pytest.raises(RuntimeError):
        w.append(make_episode(4), {"key": "b"})
    monkeypatch.undo()
    assert sorted(p.name for p in (tmp_path / "d" / "episodes").iterdir()) == ["000000"]
    w2 = EpisodeWriter(tmp_path / "d")
    assert w2.done_keys() == {"a"} and w2.append(make_episode(4), {"key": "b"}) == 1


def test_unlisted_episode_folder_is_recovered(tmp_path):
    """Killed after an episode folder was renamed in but before meta.json was rewritten."""
    w = EpisodeWriter(tmp_path / "d")
    w.append(make_episode(4), {"key": "a"})
    w.append(make_episode(5), {"key": "b"})
    meta = json.loads((tmp_path / "d" / "meta.json").read_text())
    meta["episodes"] = meta["episodes"][:1]
    (tmp_path / "d" / "meta.json").write_text(json.dumps(meta))
    assert len(EggDataset(tmp_path / "d")) == 1  # readers see a consistent, shorter dataset
    w2 = EpisodeWriter(tmp_path / "d")
    assert w2.done_keys() == {"a", "b"} and len(EggDataset(tmp_path / "d")) == 2


KILLED_WRITER = textwrap.dedent("""
    import time
    from tests.fixtures.data_fixtures import make_episode  # the repo root is on PYTHONPATH
    from tensordict import TensorDict
    from egg_agent.data import EpisodeWriter
    w = EpisodeWriter({root!r}, image_size=16)
    original = TensorDict.memmap
    def slow_memmap(self, *a, **k):
        out = original(self, *a, **k)       # files written into the temp folder ...
        if len(w) == 2:
            print("writing episode 2", flush=True)
            time.sleep(120)                 # ... and killed here, before the rename
        return out
    TensorDict.memmap = slow_memmap
    for i in range(3):
        if not w.has(f"k{{i}}"):
            w.append(make_episode(6 + i, seed=i), {{"key": f"k{{i}}"}})
            print("done", i, flush=True)
""")


@pytest.mark.slow
def test_sigkill_mid_episode_then_resume(tmp_path):
    root = tmp_path / "d"
    script = KILLED_WRITER.format(root=str(root))
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    proc = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True, env=env, cwd=ROOT)
    try:
        lines = []
        for line in proc.stdout:
            lines.append(line.strip())
            if line.startswith("writing episode 2"):
                break
        assert lines[-1] == "writing episode 2", lines
        assert any(p.name.startswith(".000002") for p in (root / "episodes").iterdir())
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    ds = EggDataset(root)
    assert len(ds) == 2 and ds.lengths == [6, 7]
    assert torch.equal(ds.load_episode(1)["action"], make_episode(7, seed=1)["action"])
    w = EpisodeWriter(root)  # resume: stale temp folder gone, continues with id 2
    assert not any(p.name.startswith(".") for p in (root / "episodes").iterdir())
    assert w.done_keys() == {"k0", "k1"}
    assert w.append(make_episode(8, seed=2), {"key": "k2"}) == 2
    assert EggDataset(root).lengths == [6, 7, 8]


def test_build_dataset_references_sim_datasets(tmp_path):
    for name, n in (("a", 2), ("b", 1)):
        w = EpisodeWriter(tmp_path / name, image_size=16)
        for i in range(n):
            w.append(make_episode(4 + i, seed=i), {"key": f"{name}{i}", "ingredient": "corn"})
    ds = build_dataset([str(tmp_path / "a"), str(tmp_path / "b")], tmp_path / "all", image_size=16)
    assert ds.lengths == [4, 5, 4] and [e["key"] for e in ds.episodes] == ["a0", "a1", "b0"]
    assert ds.episodes[2]["external"] and ds.episodes[2]["ingredient"] == "corn"
    assert torch.equal(ds.load_episode(1)["action"], make_episode(5, seed=1)["action"])
    assert not (tmp_path / "all" / "episodes" / "000000").exists()  # read in place, not copied
    assert ds.load_episode(2)["episode"].unique().tolist() == [2]
    with pytest.raises(DataError, match="16x16"):
        build_dataset([str(tmp_path / "a")], tmp_path / "other", image_size=32)
    assert not (tmp_path / "other").exists()


def test_end_flags_filled(tmp_path):
    w = EpisodeWriter(tmp_path / "d")
    td = make_episode(4, image_size=None)
    td["next", "done"] = torch.zeros(4, 1, dtype=torch.bool)  # e.g. a trajectory cut by the collector
    w.append(td)
    ep = EggDataset(tmp_path / "d").load_episode(0)
    assert ep["next", "done"][:, 0].tolist() == [False, False, False, True]
    assert ep["next", "truncated"][:, 0].tolist() == [False, False, False, True]
    assert not ep["next", "terminated"].any()

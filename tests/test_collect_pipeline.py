"""Collection through TorchRL collectors: 1 vs 2 workers, the written dataset, export round trip, kill/resume,
a broken episode ends with a recorded reason (tiny episodes: few particles, fast cooking, small images)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import torch

from egg_agent.data import EggDataset
from egg_agent.data.real_log import export_real_log_format, read_real_log
from egg_agent.rollout.collect import collect_plan, replay_plan
from egg_agent.rollout.env import ScheduledEggEnv, actor_policy
from egg_agent.rollout.episodes import decode_outcome, make_schedule
from envs.expert import PHASES
from tests.conftest import ROOT

TINY = dict(n_particles=24, cook_speed=4.0, time_limit_steps=14, image_size=32, home_hold_steps=2)
TINY_ARGS = ["env.n_particles=24", "env.cook_speed=4.0", "env.time_limit_steps=14", "env.image_size=32",
             "env.home_hold_steps=2"]


@pytest.fixture(scope="module")
def datasets(tmp_path_factory):
    """The same 3-episode plan collected with 1 and with 2 workers."""
    root = tmp_path_factory.mktemp("collect")
    plan = make_schedule(["plain", "corn"], [190], 2)[:3]
    out = {}
    for w in (1, 2):
        s = collect_plan(plan, root / f"w{w}", workers=w, env_overrides=TINY, show_progress=False,
                         frames_per_worker=8)
        out[w] = (root / f"w{w}", s)
    return out


def _by_key(ds: EggDataset) -> dict:
    return {e["key"]: i for i, e in enumerate(ds.episodes)}


@pytest.mark.slow
def test_two_workers_give_the_same_episodes_as_one(datasets):
    d1, d2 = EggDataset(datasets[1][0]), EggDataset(datasets[2][0])
    k1, k2 = _by_key(d1), _by_key(d2)
    assert set(k1) == set(k2) == {"plain@190#0", "corn@190#0", "plain@190#1"}
    for key in k1:
        a, b = d1.load_episode(k1[key]), d2.load_episode(k2[key])
        assert a.batch_size == b.batch_size
        for name in a.keys(include_nested=True, leaves_only=True):
            if name == "episode":
                continue
            assert torch.equal(a.get(name), b.get(name)), (key, name)
        ea, eb = d1.episodes[k1[key]], d2.episodes[k2[key]]
        assert ea["outcome"] == eb["outcome"] and ea["seed"] == eb["seed"]
    assert datasets[2][1]["workers"] == 2 and datasets[1][1]["episodes"] == 3


@pytest.mark.slow
def test_written_dataset_reloads_with_schema(datasets):
    root, summary = datasets[1]
    ds = EggDataset(root)
    assert len(ds) == 3 and summary["episodes"] == 3 and set(summary["by_condition"]) == {"plain@190", "corn@190"}
    for i, e in enumerate(ds.episodes):
        td = ds.load_episode(i)
        T = td.batch_size[0]
        assert T == e["length"] and 1 < T <= TINY["time_limit_steps"]
        assert td.get(("observation", "image", "whole")).dtype == torch.uint8
        assert td.get(("observation", "image", "whole")).shape == (T, 3, 32, 32)
        assert td.get(("observation", "image", "trimmed")).shape == (T, 3, 32, 32)
        for key, w in ((("observation", "joint_angle"), 7), (("observation", "joint_torque"), 7),
                       (("observation", "tactile"), 4), ("action", 7)):
            v = td.get(key)
            assert v.dtype == torch.float32 and v.shape == (T, w) and torch.isfinite(v).all()
        ph = td.get("expert_phase")
        assert ph.dtype == torch.int64 and ph.shape == (T,) and int(ph.max()) < len(PHASES)
        done = td.get(("next", "done")).reshape(-1)
        assert done[-1] and not done[:-1].any()
        assert td.get(("next", "done")).dtype == torch.bool
        assert e["source"] == "sim" and e["ingredient"] in ("plain", "corn") and e["heat"] == 190.0
        assert isinstance(e["seed"], int) and set(e["outcome"]) >= {"success", "reasons", "max_block_cm", "steps"}
        assert e["outcome"]["steps"] == T
    # episodes are contiguous in the concatenated storage, with the right boundaries
    cat = ds.concatenated()
    ends = torch.nonzero(cat.get(("next", "done")).reshape(-1)).reshape(-1).tolist()
    assert ends == list(np.cumsum(ds.lengths) - 1)


@pytest.mark.slow
def test_export_import_round_trip_exact(datasets, tmp_path):
    ds = EggDataset(datasets[1][0])
    td = ds.load_episode(0)
    folder = export_real_log_format(ds, 0, tmp_path / "log")
    back, meta, _ = read_real_log(folder, image_size=32)
    T = td.batch_size[0]
    assert back.batch_size[0] == T
    for key in (("observation", "joint_angle"), ("observation", "joint_torque"), ("observation", "tactile"),
                ("observation", "image", "whole"), ("observation", "image", "trimmed")):
        assert torch.equal(back.get(key), td.get(key)), key
    # the real-log format keeps angles only: action[t] reads back as the next step's angles; the last
    # step's action travels in the extra row
    assert torch.equal(back.get("action")[-1], td.get("action")[-1])
    assert torch.equal(back.get("action")[:-1], td.get(("observation", "joint_angle"))[1:])


class _NaNEnv(ScheduledEggEnv):
    """Torque sensor turns NaN after 3 steps."""

    def _env_for(self, ingredient, heat):
        env = super()._env_for(ingredient, heat)
        if getattr(env, "_nan_patched", False):
            return env
        env._nan_patched = True
        orig, count = env.physics.joint_torques, {"n": 0}

        def torques():
            count["n"] += 1
            return orig() * (np.nan if count["n"] > 4 else 1.0)

        env.physics.joint_torques = torques
        return env


def test_nonfinite_observation_ends_episode_with_reason():
    env = _NaNEnv(make_schedule(["plain"], [190], 1), dict(TINY, time_limit_steps=40), end_on_nonfinite=True)
    td = env.reset()
    for _ in range(40):
        td = env.step(actor_policy(td))
        nxt = td.get("next")
        assert torch.isfinite(nxt.get(("observation", "joint_torque"))).all()
        if nxt.get("done").item():
            break
        td = nxt
    assert nxt.get("done").item()
    out = decode_outcome(nxt.get("outcome"))
    assert "nonfinite" in out["reasons"] and not out["success"]
    env.close()


@pytest.mark.slow
def test_killed_collection_resumes(tmp_path):
    out = tmp_path / "ds"
    args = [sys.executable, "-m", "egg_agent", "collect", "collect.ingredients=[plain]", "collect.heats=[190]",
            "collect.trials=3", f"collect.out={out}", "collect.progress=false", *TINY_ARGS]
    env = dict(os.environ, PYTHONPATH=str(ROOT), MUJOCO_GL="egl")
    proc = subprocess.Popen(args, cwd=tmp_path, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    t0 = time.time()
    try:
        while time.time() - t0 < 120:
            meta = out / "meta.json"
            if meta.exists() and json.loads(meta.read_text()).get("num_episodes", 0) >= 1:
                break
            if proc.poll() is not None:
                break
            time.sleep(0.2)
        proc.send_signal(signal.SIGKILL)
    finally:
        proc.wait(timeout=30)
    n_listed = json.loads((out / "meta.json").read_text())["num_episodes"]
    # a kill between an episode folder's rename and the meta.json update leaves one complete episode on disk
    # that meta.json does not list yet; the writer recovers it from its folder when the collection resumes
    n_before = sum(1 for p in (out / "episodes").iterdir() if p.name.isdigit() and (p / "episode.json").is_file())
    assert 1 <= n_listed <= n_before <= min(n_listed + 1, 3)
    assert len(EggDataset(out)) == n_listed  # what was written is readable
    r = subprocess.run(args, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    run_dir = r.stdout.strip().splitlines()[-1].split("run dir: ")[1]
    summary = json.loads(open(os.path.join(run_dir, "summary.json")).read())
    assert summary["episodes"] == 3 and summary["resumed"] == n_before
    ds = EggDataset(out)
    assert sorted(e["key"] for e in ds.episodes) == ["plain@190#0", "plain@190#1", "plain@190#2"]


@pytest.mark.slow
def test_baselines_replay_and_random(datasets, tmp_path):
    src = EggDataset(datasets[1][0])
    plan = replay_plan(src, ["plain"], [190], 1)
    assert len(plan) == 1 and plan[0].key == "replay:plain@190#0" and plan[0].replay_of == "plain@190#1"
    rec = src.episodes[_by_key(src)["plain@190#1"]]
    assert plan[0].seed != rec["seed"]
    plan += make_schedule(["corn"], [180], 1, mode="random")
    s = collect_plan(plan, tmp_path / "b", workers=1, env_overrides=TINY, show_progress=False, images=False)
    assert s["episodes"] == 2
    ds = EggDataset(tmp_path / "b")
    k = _by_key(ds)
    rep = ds.load_episode(k["replay:plain@190#0"])
    T = min(rep.batch_size[0], len(plan[0].replay_actions))
    assert torch.equal(rep.get("action")[:T], torch.as_tensor(plan[0].replay_actions[:T], dtype=torch.float32))
    assert ("observation", "image", "whole") not in rep.keys(include_nested=True)
    assert ds.episodes[k["random:corn@180#0"]]["mode"] == "random"
    for e in ds.episodes:
        assert "error" not in e["outcome"]["reasons"], e


def _run_expert(noise=0.0, corr=0.9, steps=8):
    """(recorded actions, executed commands, joint angles) of the first steps of plain@190#0."""
    env = ScheduledEggEnv(make_schedule(["plain"], [190], 1), dict(TINY, time_limit_steps=40),
                          command_noise=noise, command_noise_corr=corr)
    td = env.reset()
    rec, ctrl, q = [], [], []
    for _ in range(steps):
        td = actor_policy(td)
        rec.append(td.get("action").numpy().astype(np.float64))
        td = env.step(td)
        ctrl.append(env.inner.physics.data.ctrl.copy())
        q.append(td.get(("next", "observation", "joint_angle")).numpy())
        td = td.get("next")
    env.close()
    return np.array(rec), np.array(ctrl), np.array(q)


def test_command_noise_perturbs_the_executed_command_not_the_recorded_one():
    rec0, ctrl0, q0 = _run_expert()
    np.testing.assert_allclose(ctrl0, rec0, atol=1e-6)  # off: the arm executes what the demo records
    noisy = dict(noise=0.03, corr=0.9)
    rec1, ctrl1, q1 = _run_expert(**noisy)
    dev = ctrl1 - rec1
    assert 0.005 < np.abs(dev).mean() < 0.06  # the executed command is the recorded one plus ~0.03 rad noise
    assert np.corrcoef(dev[1:].ravel(), dev[:-1].ravel())[0, 1] > 0.5  # correlated from step to step
    np.testing.assert_allclose(rec1[0], rec0[0], atol=1e-6)  # the first command is the clean expert's
    assert np.abs(q1 - q0).max() > 1e-3  # the arm (and so every observation) follows the perturbed command
    rec2, ctrl2, q2 = _run_expert(**noisy)  # seeded from the episode: the same demo again
    np.testing.assert_array_equal(ctrl2, ctrl1)
    np.testing.assert_array_equal(q2, q1)

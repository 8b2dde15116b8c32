"""Linear probes from the policy's inputs to the scene (egg_agent/analysis/probes.py): the ridge and its
cross-validation on known data; demos collected with their scene per step; the ``probe`` command on real
demos and real rollouts (subprocess), and its one-line errors."""

from __future__ import annotations

import json

import numpy as np
import pytest

from egg_agent.analysis.probes import cross_validated, r2, ridge_fit, ridge_predict, run_probe
from egg_agent.data import EggDataset
from egg_agent.errors import ConfigError, DataError
from egg_agent.rollout.collect import collect_plan
from egg_agent.rollout.episodes import make_schedule
from tests.helpers import TINY_ENV, compose_command, tiny_checkpoint

#: a tiny sim whose egg cooks within a short episode (the tiny checkpoint's CAEs take 32 px)
SCENE_ENV = dict(n_particles=24, cook_speed=40.0, time_limit_steps=24, image_size=32, home_hold_steps=2)


def test_ridge_recovers_a_linear_map_and_a_constant_scores_no_better_than_the_mean():
    rng = np.random.default_rng(0)
    Xs = [rng.normal(size=(50, 6)) * [1, 10, 0.1, 1, 1, 0] for _ in range(6)]  # a constant column too
    w = np.array([[0.5], [-0.02], [3.0], [0.0], [1.0], [0.0]])
    Ys = [x @ w + 0.01 * rng.normal(size=(50, 1)) for x in Xs]
    cv = np.concatenate(cross_validated(Xs, Ys, folds=3, alpha=1e-3))
    Y = np.concatenate(Ys)
    assert r2(Y, cv) > 0.999
    fit = ridge_fit(np.concatenate(Xs), Y, alpha=1e-3)
    assert np.allclose(ridge_predict(fit, Xs[0]), Ys[0], atol=0.05)
    assert r2(Y, np.full_like(Y, Y.mean())) == pytest.approx(0.0)
    assert r2(Y, np.full_like(Y, Y.mean() + 1.0)) < 0.0
    assert np.isnan(r2(np.ones((5, 1)), np.zeros((5, 1))))


@pytest.fixture(scope="module")
def scene_demos(tmp_path_factory):
    """Four tiny expert demos collected with their scene per step, and the same plan without."""
    root = tmp_path_factory.mktemp("scene")
    plan = make_schedule(["plain", "corn"], [190], 2)
    collect_plan(plan, root / "scene", env_overrides=SCENE_ENV, show_progress=False, frames_per_worker=8,
                 scene_measures=True)
    collect_plan(plan[:2], root / "plain", env_overrides=SCENE_ENV, show_progress=False, frames_per_worker=8)
    return root


def test_collect_scene_measures_stores_the_scene_of_every_step(scene_demos):
    ds, plain = EggDataset(scene_demos / "scene"), EggDataset(scene_demos / "plain")
    assert len(ds) == 4 and not plain.has_key(("scene", "doneness"))
    for i in range(len(ds)):
        td = ds.load_episode(i, with_features=False)
        T = td.batch_size[0]
        done = td.get(("scene", "doneness"))[:, 0].numpy()
        assert td.get(("scene", "turner_tip")).shape == (T, 3) and td.get(("scene", "pan_occlusion")).shape == (T, 1)
        assert done[0] == 0.0 and done[-1] > 0.05 and np.all(np.diff(done) >= 0)  # a raw egg that cooks
        # the last step's doneness is the episode's outcome
        assert done[-1] == pytest.approx(ds.episodes[i]["outcome"]["mean_doneness"], abs=1e-3)
    # the recorded episode itself is the one collected without scene measures
    a, b = ds.load_episode(0, with_features=False), plain.load_episode(0, with_features=False)
    assert np.array_equal(a.get("action").numpy(), b.get("action").numpy())
    assert np.array_equal(a.get(("observation", "image", "whole")).numpy(), b.get(("observation", "image", "whole")).numpy())


def test_probe_cli_on_demos_and_the_policys_rollouts(cli, scene_demos, tmp_path):
    ck = tiny_checkpoint(tmp_path / "ck.pt")
    env = [a for a in TINY_ENV if not a.startswith("env.time_limit_steps")] + ["env.time_limit_steps=12", "env.cook_speed=40.0"]
    ev = cli("evaluate", f"eval.checkpoint={ck}", *env, "eval.ingredients=[plain]", "eval.heats=[190]", "eval.trials=2",
             "eval.progress=false", "eval.scene_measures=true", "eval.arrays_per_condition=2", "eval.figures=false")
    assert ev.returncode == 0, ev.stderr[-3000:]
    r = cli("probe", f"probe.checkpoint={ck}", f"probe.demos=[{scene_demos / 'scene'}]", f"probe.rollouts=[{ev.run_dir}]",
            "probe.folds=2")
    assert r.returncode == 0, r.stderr[-3000:]
    s = r.summary
    ds = EggDataset(scene_demos / "scene")
    assert s["demos"]["episodes"] == 4 and s["demos"]["steps"] == ds.num_steps
    recs = [json.loads(x) for x in (ev.run_dir / "episodes.jsonl").read_text().splitlines()]
    assert s["rollouts"]["episodes"] == 2 and s["rollouts"]["steps"] == sum(x["steps"] for x in recs)
    assert s["views"] == ["whole", "trimmed"]
    don, tip = s["probe"]["doneness"], s["probe"]["turner_tip"]
    assert set(don) == set(tip) == {"image", "torque_tactile", "motor"}
    assert {"demo_r2", "rollout_r2", "rollout_bias", "mtrnn_input_r2", "demo_done_read"} <= set(don["image"])
    assert "mtrnn_input_r2" not in don["motor"] and "demo_done_read" not in tip["motor"]
    # the blade tip is a smooth function of the joint angles: the motor probe reads it on held-out demos
    assert tip["motor"]["demo_r2"] > 0.9
    assert (r.run_dir / "probe.md").read_text().count("| image |") == 2
    # by how the episodes ended: the records' ends, the demos' outcomes; the true doneness of their last steps
    ends = {}
    for x in recs:
        ends[x["end"]] = ends.get(x["end"], 0) + 1
    assert {k: v["episodes"] for k, v in don["image"]["rollout_end"].items()} == ends
    assert sum(v["episodes"] for v in don["motor"]["demo_end"].values()) == 4
    last = {}
    for i in range(4):
        d = ds.load_episode(i, with_features=False).get(("scene", "doneness"))[-20:, 0].mean().item()
        last.setdefault(ds.episodes[i]["outcome"]["end"], []).append(d)
    assert {k: v["doneness"] for k, v in don["image"]["demo_end"].items()} == pytest.approx(
        {k: float(np.mean(v)) for k, v in last.items()}, abs=1e-3)
    # what the MTRNN reads mixes its own prediction in (Eq. 10, image alpha 0.6 here); with alpha 0 it is the frame's
    assert don["image"]["mtrnn_input_r2"] != pytest.approx(don["image"]["rollout_r2"], abs=1e-3)
    ev0 = cli("evaluate", f"eval.checkpoint={ck}", *env, "eval.ingredients=[plain]", "eval.heats=[190]", "eval.trials=2",
              "eval.progress=false", "eval.scene_measures=true", "eval.arrays_per_condition=2", "eval.figures=false",
              "eval.feedback.image=0.0")
    assert ev0.returncode == 0, ev0.stderr[-3000:]
    r0 = cli("probe", f"probe.checkpoint={ck}", f"probe.demos=[{scene_demos / 'scene'}]", f"probe.rollouts=[{ev0.run_dir}]",
             "probe.folds=2", "probe.targets=[doneness]")
    assert r0.returncode == 0, r0.stderr[-3000:]
    d0 = r0.summary["probe"]["doneness"]["image"]
    assert set(r0.summary["probe"]) == {"doneness"}
    assert d0["mtrnn_input_r2"] == pytest.approx(d0["rollout_r2"], abs=1e-4)

    def err(exc, *args):  # the command's own checks, in process (the CLI's one-line form: the bad target below)
        with pytest.raises(exc) as info:
            run_probe(compose_command("probe", f"probe.checkpoint={ck}", *args), tmp_path / "bad")
        assert "\n" not in str(info.value)
        return str(info.value)

    assert "collect.scene_measures=true" in err(DataError, f"probe.demos=[{scene_demos / 'plain'}]")
    ev2 = cli("evaluate", f"eval.checkpoint={ck}", *env, "eval.ingredients=[plain]", "eval.heats=[190]", "eval.trials=1",
              "eval.progress=false", "eval.figures=false")
    assert ev2.returncode == 0, ev2.stderr[-3000:]
    assert "eval.scene_measures=true" in err(DataError, f"probe.demos=[{scene_demos / 'scene'}]", f"probe.rollouts=[{ev2.run_dir}]")
    assert "probe.demos" in err(ConfigError)
    bad = cli("probe", f"probe.checkpoint={ck}", f"probe.demos=[{scene_demos / 'scene'}]", "probe.targets=[colour]")
    assert bad.returncode == 2 and len(bad.stderr.strip().splitlines()) == 1, bad.stderr[-2000:]
    assert "probe.targets" in bad.stderr

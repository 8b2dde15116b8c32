"""Closed-loop evaluation: the CLI end to end on a tiny checkpoint (table == episode records, arrays,
figures), the no-attention gate in rollouts, two collector workers, and the rollout safety guard."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from tests.helpers import TINY_ENV, TINY_EVAL, tiny_checkpoint

TINY_ENV_CFG = {"n_particles": 12, "time_limit_steps": 6, "render_height": 48, "render_width": 48, "image_size": 32,
                "min_steps_before_home_end": 2}


def _records(run_dir: Path) -> list[dict]:
    return [json.loads(x) for x in (run_dir / "episodes.jsonl").read_text().splitlines()]


@pytest.fixture(scope="module")
def ckpts(tmp_path_factory):
    d = tmp_path_factory.mktemp("ckpt")
    return {"att": tiny_checkpoint(d / "att.pt", attention=True, name="tiny"),
            "noatt": tiny_checkpoint(d / "noatt.pt", attention=False, name="tiny_noatt")}


def test_evaluate_cli_end_to_end(cli, ckpts):
    r = cli("evaluate", f"eval.checkpoint={ckpts['att']}", *TINY_ENV, *TINY_EVAL, "eval.video=true")
    assert r.returncode == 0, r.stderr[-3000:]
    s, run_dir = r.summary, r.run_dir
    recs = _records(run_dir)
    assert s["episodes"] == len(recs) == 8
    # the table matches the records
    for cond, c in s["by_condition"].items():
        mine = [x for x in recs if x["condition"] == cond]
        assert c["trials"] == len(mine) == 2
        assert c["success"] == sum(x["success"] for x in mine)
        fails = {}
        for x in mine:
            if not x["success"]:
                for reason in x["reasons"]:
                    fails[reason] = fails.get(reason, 0) + 1
        assert c["failures"] == fails
    assert s["success_rate"] == pytest.approx(sum(x["success"] for x in recs) / len(recs))
    # how far the episodes got, beyond success
    assert s["egg"]["mean_doneness"] == pytest.approx(np.mean([x["mean_doneness"] for x in recs]), abs=1e-3)
    assert s["egg"]["raw"] == pytest.approx(np.mean([x["raw"] for x in recs]), abs=1e-3)
    assert sum(s["egg"]["ends"].values()) == len(recs)
    # how near home the arm came after leaving it: per episode (the sim's outcome), and its mean over the
    # episodes that did not end at home
    from envs.config import EnvConfig

    not_home = [x["home_gap_rad"] for x in recs if x["end"] != "home" and x["home_gap_rad"] is not None]
    assert all(x["home_gap_rad"] is None or x["home_gap_rad"] >= 0 for x in recs)
    assert all(x["home_gap_rad"] < EnvConfig.home_tolerance_rad for x in recs if x["end"] == "home")
    assert s["egg"]["home_gap_rad_not_home"] == (pytest.approx(np.mean(not_home), abs=1e-3) if not_home else None)
    table = json.loads((run_dir / "table.json").read_text())
    total = table["rows"][-1]["cells"]["total"]
    assert (total["success"], total["trials"]) == (sum(x["success"] for x in recs), 8)
    md = Path(s["table_md"]).read_text()
    assert "| 180 °C |" in md and "| total |" in md and "plain" in md and "corn" in md
    # seeds: distinct per trial, far from the demo seeds, the same across conditions
    assert sorted({x["seed"] for x in recs}) == [1_000_000, 1_000_001]
    assert s["experiment"] == "tiny" and s["attention"] is True and s["commands_finite"]
    # per-episode arrays for figures
    arr = np.load(run_dir / recs[0]["arrays"])
    T = recs[0]["steps"]
    assert arr["attention"].shape == (T, 68) and arr["u_cs"].shape == (T, 3) and arr["turner_tip"].shape == (T, 3)
    assert arr["action"].shape == (T, 7) and np.isfinite(arr["command"]).all()
    assert not np.allclose(arr["attention"], 1.0)
    assert "frames_whole" in arr.files
    # figures + video written and non-empty
    for name in ("attention_all", "attention_modality", "attention_motor", "pca_cs", "tip_trajectories", "cae_reconstructions"):
        p = Path(s["figures"][name])
        assert p.is_file() and p.stat().st_size > 1000, name
    assert Path(s["figures"]["video"]).stat().st_size > 1000
    assert (run_dir / "figures" / "index.md").is_file()


def test_no_attention_gate_is_all_ones_with_two_workers(cli, ckpts):
    r = cli("evaluate", f"eval.checkpoint={ckpts['noatt']}", *TINY_ENV, "eval.ingredients=[plain]", "eval.heats=[190]",
            "eval.trials=3", "eval.workers=2", "eval.figures=false", "eval.progress=false", "eval.arrays_per_condition=3")
    assert r.returncode == 0, r.stderr[-3000:]
    recs = _records(r.run_dir)
    assert len(recs) == 3 and sorted(x["episode"] for x in recs) == [0, 1, 2]
    for x in recs:
        assert x["attention_min"] == 1.0 and x["attention_max"] == 1.0
        assert np.all(np.load(r.run_dir / x["arrays"])["attention"] == 1.0)
    assert r.summary["attention"] is False and r.summary["workers"] == 2


def test_constant_gate_checkpoint_runs_with_its_constant(cli, tmp_path):
    """model.fixed_attention: a gate-off checkpoint with A = 0.5037 rolls out with exactly that A, and the
    summary records it."""
    ck = tiny_checkpoint(tmp_path / "const.pt", attention=False, name="tiny_const", fixed_attention=0.5037)
    r = cli("evaluate", f"eval.checkpoint={ck}", *TINY_ENV, "eval.ingredients=[plain]", "eval.heats=[190]",
            "eval.trials=1", "eval.workers=1", "eval.figures=false", "eval.progress=false", "eval.arrays_per_condition=1")
    assert r.returncode == 0, r.stderr[-3000:]
    (x,) = _records(r.run_dir)
    assert np.all(np.load(r.run_dir / x["arrays"])["attention"] == np.float32(0.5037))
    assert r.summary["attention"] is False and r.summary["fixed_attention"] == 0.5037


def test_evaluate_bad_checkpoint_is_a_config_error(tmp_path):
    from egg_agent.errors import ConfigError
    from egg_agent.rollout.evaluate import load_for_eval

    with pytest.raises(ConfigError, match="checkpoint"):
        load_for_eval(str(tmp_path / "nope"))
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(ConfigError, match="bad.pt"):
        load_for_eval(str(bad))


def test_evaluate_refuses_a_checkpoint_whose_mtrnn_was_never_trained(tmp_path):
    """A ``train.stages=[cae,features]`` run's checkpoint holds an MTRNN at its random initialisation:
    evaluating it is a one-line config error; a checkpoint written during the MTRNN stage evaluates."""
    from egg_agent.errors import ConfigError
    from egg_agent.rollout.evaluate import load_for_eval

    cae_only = tiny_checkpoint(tmp_path / "cae" / "final.pt", done_stages=("cae", "features"))
    with pytest.raises(ConfigError, match=r"cae/final.pt: its MTRNN was never trained \(stages done: cae, features\)"):
        load_for_eval(str(cae_only))
    at_start = tiny_checkpoint(tmp_path / "start.pt", stage="mtrnn", epoch=0, done_stages=("cae", "features"))
    with pytest.raises(ConfigError, match="never trained"):
        load_for_eval(str(at_start))
    during = tiny_checkpoint(tmp_path / "last.pt", stage="mtrnn", epoch=5, done_stages=("cae", "features"))
    ck, model_cfg, sizes = load_for_eval(str(during))
    assert ck["epoch"] == 5 and sizes["y_io"] == 68


# ------------------------------------------------------------------------------------------- safety


def _env():
    from egg_agent.rollout.episodes import EpisodeSpec
    from egg_agent.rollout.runner import make_rollout_env

    return make_rollout_env([EpisodeSpec(0, "plain", 190.0, 0, 1_000_000, "policy")], TINY_ENV_CFG,
                            safety={"out_of_range": "hold"})


def _step(env, td, action):
    td = td.clone()
    td["action"] = action
    out = env.step(td)
    return out, out["next"]


def test_safety_guard_holds_last_safe_command():
    env = _env()
    td = env.reset()
    q0 = td["observation", "joint_angle"].clone()
    lo, hi = env.base_env.action_spec.space.low, env.base_env.action_spec.space.high
    good = torch.clamp(q0 + 0.05, lo, hi)
    out, nxt = _step(env, td, good)
    assert torch.allclose(nxt["safety", "command"], good) and not nxt["safety", "event"].any()
    # NaN prediction -> the last safe command, event recorded
    out, nxt2 = _step(env, nxt, torch.full((7,), float("nan")))
    assert torch.allclose(nxt2["safety", "command"], good) and bool(nxt2["safety", "event"][1])
    # out of the joint limits -> held
    out, nxt3 = _step(env, nxt2, hi + 1.0)
    assert torch.allclose(nxt3["safety", "command"], good) and bool(nxt3["safety", "event"][2])
    assert env.base_env.inner.task.nonfinite_actions == 0  # nothing non-finite reached the sim
    ctrl = env.base_env.inner.physics.data.ctrl[:7]
    assert np.allclose(ctrl, good.numpy(), atol=1e-6)
    env.close()


def test_safety_guard_rate_limit():
    from egg_agent.rollout.episodes import EpisodeSpec
    from egg_agent.rollout.runner import make_rollout_env
    from egg_agent.rollout.safety import SAFETY_EVENTS

    env = make_rollout_env([EpisodeSpec(0, "plain", 190.0, 0, 1_000_000, "policy")], TINY_ENV_CFG,
                           safety={"out_of_range": "hold", "max_step_rad": 0.1})
    td = env.reset()
    q0 = td["observation", "joint_angle"].clone()
    target = q0.clone()
    target[1] += 0.35  # one joint asked to jump 0.35 rad in one step
    target[3] -= 0.05  # another within the limit
    out, nxt = _step(env, td, target)
    expect = q0.clone()
    expect[1] += 0.1
    expect[3] -= 0.05
    torch.testing.assert_close(nxt["safety", "command"], expect)
    assert bool(nxt["safety", "event"][SAFETY_EVENTS.index("rate-limit")])
    assert np.allclose(env.base_env.inner.physics.data.ctrl[:7], expect.numpy(), atol=1e-6)
    # the next step moves on from the command actually sent
    out, nxt2 = _step(env, nxt, target)
    expect[1] += 0.1
    torch.testing.assert_close(nxt2["safety", "command"], expect)
    env.close()


def test_safety_guard_nonfinite_observation_and_torque_stop():
    env = _env()
    td = env.reset()
    inner = env.base_env.inner
    orig = inner._step
    calls = {"n": 0}

    def bad_step(t):
        out = orig(t)
        calls["n"] += 1
        if calls["n"] == 1:
            out.set(("observation", "joint_torque"), torch.full((7,), float("nan")))
        if calls["n"] == 3:
            out.set(("observation", "joint_torque"), torch.full((7,), 1e3))
        return out

    inner._step = bad_step
    q = td["observation", "joint_angle"].clone()
    out, n1 = _step(env, td, q)
    assert torch.isfinite(n1["observation", "joint_torque"]).all()  # the policy never sees NaN
    assert bool(n1["safety", "event"][0]) is False  # the event is reported on the step that holds
    out, n2 = _step(env, n1, q + 0.1)
    assert bool(n2["safety", "event"][0]) and torch.allclose(n2["safety", "command"], q)  # held
    out, n3 = _step(env, n2, q + 0.1)
    out, n4 = _step(env, n3, q + 0.2)
    assert bool(n4["safety", "event"][3]) and torch.allclose(n4["safety", "command"], n3["safety", "command"])
    env.close()


# ------------------------------------------------------------------------------ test-time feedback rates


def test_feedback_override_replaces_alpha(ckpts):
    """``load_policy_checkpoint(feedback=...)`` (``eval.feedback``): the named rates replace the trained
    ones in the config and in the cell's Eq. 10 alpha, the others stay, and the rollout changes."""
    from egg_agent.policy.io import feedback_vector, io_layout
    from egg_agent.policy.model import load_policy_checkpoint
    from egg_agent.policy.mtrnn import plain_sequence

    _, base, base_cfg, _ = load_policy_checkpoint(str(ckpts["att"]), image_input="image")
    _, model, cfg, _ = load_policy_checkpoint(str(ckpts["att"]), image_input="image", feedback={"image": 0.25})
    assert cfg.feedback.image == 0.25 and cfg.feedback.motor == base_cfg.feedback.motor == 0.8
    alpha = model.mtrnn.cell.alpha
    assert torch.equal(alpha, feedback_vector(io_layout(cfg), cfg.feedback))
    for m, a, b in io_layout(cfg):
        want = 0.25 if m.startswith("image_") else getattr(base_cfg.feedback, m)
        assert torch.allclose(alpha[a:b], torch.full((b - a,), want)), m
    # the same inputs give another closed-loop prediction from step 1 on (step 0 takes T itself)
    torch.manual_seed(0)
    t_seq = torch.rand(1, 4, base.mtrnn.cell.io_dim)
    with torch.no_grad():
        y0, y1 = plain_sequence(base.mtrnn.cell, t_seq), plain_sequence(model.mtrnn.cell, t_seq)
    assert torch.equal(y0[:, 0], y1[:, 0]) and not torch.allclose(y0[:, 1:], y1[:, 1:])
    with pytest.raises(ValueError, match="unknown modality 'vision'"):
        load_policy_checkpoint(str(ckpts["att"]), feedback={"vision": 0.5})


def test_evaluate_feedback_override_cli(cli, ckpts):
    """``eval.feedback.*`` reaches the rollouts and the summary; the run is labelled apart from the trained
    policy; an out-of-range rate is a one-line error."""
    args = (f"eval.checkpoint={ckpts['att']}", *TINY_ENV, "eval.ingredients=[plain]", "eval.heats=[190]",
            "eval.trials=1", "eval.figures=false", "eval.progress=false")
    r = cli("evaluate", *args, "eval.feedback.image=0.25", "eval.feedback.motor=0.5")
    assert r.returncode == 0, r.stderr[-3000:]
    s = r.summary
    assert s["feedback"] == {"motor": 0.5, "torque": 0.6, "tactile": 0.6, "image": 0.25}
    assert s["feedback_override"] == {"motor": 0.5, "image": 0.25}
    assert s["experiment"] == "tiny@eval.feedback(image=0.25,motor=0.5)"
    base = cli("evaluate", *args)
    assert base.returncode == 0, base.stderr[-3000:]
    assert base.summary["feedback_override"] == {} and base.summary["experiment"] == "tiny"
    assert base.summary["feedback"]["image"] == 0.6
    # the same episode seed, another policy: the predictions differ after the first step
    y_over = np.load(r.run_dir / _records(r.run_dir)[0]["arrays"])["y_io"]
    y_base = np.load(base.run_dir / _records(base.run_dir)[0]["arrays"])["y_io"]
    assert not np.allclose(y_over[1:], y_base[1:])
    bad = cli("evaluate", *args, "eval.feedback.image=1.5")
    assert bad.returncode == 2 and "Traceback" not in bad.stderr
    lines = [ln for ln in bad.stderr.strip().splitlines() if ln.strip()]
    assert len(lines) == 1 and "eval.feedback.image" in lines[0] and "1.5" in lines[0], bad.stderr


def test_evaluate_out_of_range_override(cli, ckpts):
    """``eval.out_of_range=clip`` deploys a policy trained with ``keep`` with its sensors clamped to the
    training range (the deployed normaliser clamps a torque far beyond it); the run is labelled apart, the
    summary says which range the policy read, and a bad value is a one-line error."""
    from egg_agent.policy.model import NormalizeSensors, load_policy_checkpoint

    for choice, clip in ((None, False), ("keep", False), ("clip", True)):
        policy, _, _, norm = load_policy_checkpoint(str(ckpts["att"]), image_input="image", out_of_range=choice)
        (ns,) = [m for m in policy.modules() if isinstance(m, NormalizeSensors)]
        assert ns.clip is clip
        td = TensorDict({k: torch.zeros(7 if m != "tactile" else 4) for m, k in
                         zip(ns.modalities, ns.in_keys)}, [])
        td.set(ns.in_keys[ns.modalities.index("torque")], torch.full((7,), 1e3))
        y = ns(td).get(ns.out_keys[ns.modalities.index("torque")])
        lo, hi = norm.ranges["torque"]
        assert bool((y <= hi + 1e-6).all()) is clip
    args = (f"eval.checkpoint={ckpts['att']}", *TINY_ENV, "eval.ingredients=[plain]", "eval.heats=[190]",
            "eval.trials=1", "eval.figures=false", "eval.progress=false")
    r = cli("evaluate", *args, "eval.out_of_range=clip")
    assert r.returncode == 0, r.stderr[-3000:]
    assert r.summary["out_of_range"] == "clip" and r.summary["experiment"] == "tiny@eval.out_of_range(clip)"
    same = cli("evaluate", *args, "eval.out_of_range=keep")  # as trained: no label of its own
    assert same.returncode == 0 and same.summary["experiment"] == "tiny" and same.summary["out_of_range"] == "keep"
    bad = cli("evaluate", *args, "eval.out_of_range=wrap")
    assert bad.returncode == 2 and "Traceback" not in bad.stderr
    lines = [ln for ln in bad.stderr.strip().splitlines() if ln.strip()]
    assert len(lines) == 1 and "eval.out_of_range" in lines[0] and "wrap" in lines[0], bad.stderr


def test_rollouts_with_two_workers_leave_the_callers_thread_count():
    """torchrl's MultiSyncCollector sets the calling process's torch threads and raises them again at
    shutdown; run_schedule restores the caller's count, so a trainer that rolls out its policy mid-training
    (train.select, DAgger) keeps training its MTRNN on one thread."""
    from egg_agent.rollout.episodes import make_schedule
    from egg_agent.rollout.evaluate import run_episodes

    before = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        schedule = make_schedule(["plain"], [190.0], 2, seed=0, base=1_000_000, mode="expert", trial_major=False)
        acc = run_episodes(schedule, dict(TINY_ENV_CFG, render_images=False), {}, 2, 8, None, {})
        assert sorted(acc.outcome) == [0, 1]
        assert torch.get_num_threads() == 1
    finally:
        torch.set_num_threads(before)


@pytest.mark.parametrize("mode,members", [("mean", 2), ("medoid", 3)])
def test_ensemble_sends_the_combined_command_of_members_that_keep_their_own_state(tmp_path, mode, members):
    """eval.ensemble: tiny checkpoints (other weights) roll out in a real sim as one policy; replayed on
    the same observations one by one (each carrying its own recurrent state), the members' commands
    combine to the ensemble's at every step (their mean; the medoid's: one member's own command), and the
    primer's member axis holds each member's state."""
    from egg_agent.policy.ensemble import combine, ensemble_state_sizes
    from egg_agent.policy.registry import state_keys
    from egg_agent.rollout.episodes import make_schedule
    from egg_agent.rollout.evaluate import EvalPolicy
    from egg_agent.rollout.runner import make_rollout_env

    paths = [str(tiny_checkpoint(tmp_path / f"s{s}.pt", seed=s)) for s in range(members)]
    ens = EvalPolicy(paths, ensemble_mode=mode)
    sizes = ensemble_state_sizes({"u_cf": 8, "u_cs": 3, "y_io": 68}, members)
    env = make_rollout_env(make_schedule(["plain"], [190], 1, seed=0, mode="policy"), TINY_ENV_CFG, state_sizes=sizes)
    torch.manual_seed(0)
    roll = env.rollout(5, ens)
    assert roll.get(("mtrnn", "state", "u_cs")).shape == (5, members, 3)
    keys = state_keys()
    singles = []
    for k, path in enumerate(paths):
        member, state, acts = EvalPolicy(path), None, []
        for t in range(roll.shape[0]):
            td = roll[t].select("observation", "is_init").clone()
            if state is not None:
                td.update(state)
            out = member(td)
            acts.append(out.get("action"))
            state = TensorDict({keys[n]: out.get(("next", *keys[n])) for n in ("u_cf", "u_cs", "y_io")}, [])
            # the ensemble's next state, member k's slice, is this member's
            assert torch.allclose(roll.get(("next", "mtrnn", "state", "u_cs"))[t, k], state.get(keys["u_cs"]), atol=1e-6)
        singles.append(torch.stack(acts))
    assert not torch.allclose(singles[0], singles[1], atol=1e-4)  # the members do differ
    assert torch.allclose(roll.get("action"), combine(torch.stack(singles), mode), atol=1e-5)
    if mode == "mean":
        assert torch.allclose(roll.get("action"), torch.stack(singles).mean(0), atol=1e-5)
    else:  # each step one member's own command, the one nearest the others
        for t in range(roll.shape[0]):
            a = torch.stack([x[t] for x in singles])
            k = int(torch.cdist(a, a).sum(-1).argmin())
            assert torch.allclose(roll.get("action")[t], singles[k][t], atol=1e-5)


def test_evaluate_ensemble_cli_labels_its_row_and_refuses_a_foreign_member(cli, tmp_path):
    a, b = tiny_checkpoint(tmp_path / "a.pt", seed=0), tiny_checkpoint(tmp_path / "b.pt", seed=1)
    other = tiny_checkpoint(tmp_path / "o.pt", seed=2, name="tiny_other")
    other_seed = tiny_checkpoint(tmp_path / "c.pt", seed=2)
    args = (f"eval.checkpoint={a}", *TINY_ENV, "eval.ingredients=[plain]", "eval.heats=[190]", "eval.trials=1",
            "eval.figures=false", "eval.progress=false")
    r = cli("evaluate", *args, f"eval.ensemble=[{b}]")
    assert r.returncode == 0, r.stderr[-3000:]
    s = r.summary
    assert s["experiment"] == "tiny@ensemble(2)" and s["train_seed"] == "0+1" and s["commands_finite"]
    assert [Path(p).name for p in s["ensemble"]] == ["a.pt", "b.pt"] and s["episodes"] == 1
    m = cli("evaluate", *args, f"eval.ensemble=[{b},{other_seed}]", "eval.ensemble_mode=medoid")
    assert m.returncode == 0, m.stderr[-3000:]
    assert m.summary["experiment"] == "tiny@ensemble(3,medoid)" and m.summary["ensemble_mode"] == "medoid"
    bad_mode = cli("evaluate", *args, f"eval.ensemble=[{b}]", "eval.ensemble_mode=vote")
    assert bad_mode.returncode == 2 and "eval.ensemble_mode" in bad_mode.stderr and "Traceback" not in bad_mode.stderr
    for bad, what in ((other, "experiment"), (a, "already a member")):
        x = cli("evaluate", *args, f"eval.ensemble=[{bad}]")
        lines = [ln for ln in x.stderr.strip().splitlines() if ln.strip()]
        assert x.returncode == 2 and len(lines) == 1 and "eval.ensemble[0]" in lines[0] and what in lines[0], x.stderr

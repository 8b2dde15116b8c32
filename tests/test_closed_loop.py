"""Closed-loop training remedies: DAgger with the privileged expert: the shadow expert relabels the states a policy visits (synced to the
arm's actual state), beta mixes who acts, the rollouts are stored with the expert's command as the
action, and ``train.dagger`` trains on demos + rounds; ``eval.takeover_step`` hands an episode over."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from egg_agent.rollout.episodes import DAGGER_BASE, EpisodeSpec
from egg_agent.rollout.runner import make_rollout_env
from envs.expert import PHASE_ID
from envs.expert.scripted import ExpertConfig

TINY = dict(n_particles=24, cook_speed=4.0, time_limit_steps=40, image_size=32, home_hold_steps=2)


def _hold_rollout(beta: float, takeover=None, steps: int = 30):
    """A "policy" episode whose policy holds the current pose; returns (labels, executed ctrl, joint angles)."""
    env = make_rollout_env([EpisodeSpec(0, "plain", 190.0, 0, DAGGER_BASE, "policy")], TINY, label_expert=True,
                           beta=beta, takeover_step=takeover)
    td = env.reset()
    labels, ctrl, q = [], [], []
    for _ in range(steps):
        labels.append(td.get(("actor", "action")).numpy().copy())
        td.set("action", td.get(("observation", "joint_angle")).clone())  # the "hold" policy
        td = env.step(td)
        ctrl.append(env.base_env.inner.physics.data.ctrl[:7].copy())
        nxt = td.get("next")
        q.append(nxt.get(("observation", "joint_angle")).numpy().copy())
        if bool(nxt.get("done")):
            break
        td = nxt
    env.close()
    return np.array(labels), np.array(ctrl), np.array(q)


def test_beta_one_executes_the_experts_labels():
    labels, ctrl, q = _hold_rollout(beta=1.0)
    np.testing.assert_allclose(ctrl, labels[: len(ctrl)], atol=1e-5)
    assert np.abs(q[-1] - q[0]).max() > 0.05  # the expert moved the arm


def test_beta_zero_the_policy_acts_and_the_expert_only_labels():
    labels, ctrl, q = _hold_rollout(beta=0.0, steps=20)
    assert np.abs(q[-1] - q[0]).max() < 0.02  # the hold policy kept the arm still
    assert np.abs(labels[-1] - q[-1]).max() > 0.01  # while the expert, synced to the arm, wants to move it
    again, _, _ = _hold_rollout(beta=0.0, steps=20)
    np.testing.assert_array_equal(labels, again)  # the relabelling is a function of the episode


def test_takeover_hands_the_episode_to_the_expert():
    labels, ctrl, q = _hold_rollout(beta=0.0, takeover=10)
    assert np.abs(q[9] - q[0]).max() < 0.02  # held until the takeover step
    np.testing.assert_allclose(ctrl[10:], labels[10:len(ctrl)], atol=1e-5)  # then the expert's commands


@pytest.mark.slow
def test_train_dagger_round_stores_expert_labels_and_retrains(cli, tmp_path):
    from egg_agent.data import EggDataset

    args = ["train", "env=fast", "env.image_size=32", "env.time_limit_steps=40", "collect.trials=1",
            "collect.ingredients=[plain]", "collect.heats=[190]", "collect.progress=false", "train.cae_epochs=1",
            "train.mtrnn_epochs=3", "train.progress=false", "train.stages=[cae,features,mtrnn,dagger]",
            "train.dagger.rounds=2", "train.dagger.trials=1", "train.dagger.epochs=2", "train.dagger.workers=1",
            "train.dagger.beta=[0.5,0.0]", "train.checkpoint_every=1", "train.dagger.cae_epochs=1"]
    r = cli(*args)
    assert r.returncode == 0, r.stderr[-3000:]
    s = r.summary
    assert s["stages"] == ["cae", "features", "mtrnn", "dagger"] and s["epochs"]["dagger"] == 4
    # train.dagger.cae_epochs: the CAEs trained again after each round on demos + rounds, features re-encoded
    assert [set(c) for c in s["dagger"]["cae_loss"]] == [{"whole", "trimmed"}] * 2
    assert all(0 < x < 1 for c in s["dagger"]["cae_loss"] for x in c.values())
    assert s["dagger"]["beta"] == [0.5, 0.0] and len(s["dagger"]["rollout_success"]) == 2
    for k in range(2):
        ds = EggDataset(r.run_dir / "dagger" / f"round_{k}")
        assert len(ds) == 1
        e = ds.episodes[0]
        assert e["mode"] == "dagger" and e["seed"] == DAGGER_BASE + 1000 * k and e["beta"] == [0.5, 0.0][k]
        td = ds.load_episode(0)
        assert td.get(("observation", "image", "whole")).shape[-1] == 32  # what the policy saw
        assert torch.isfinite(td.get("action")).all()
    meta = json.loads((r.run_dir / "dagger" / "round_1" / "meta.json").read_text())
    assert meta["dagger"]["beta"] == 0.0
    ck = torch.load(r.run_dir / "checkpoints" / "final.pt", weights_only=True)
    assert "dagger" in ck["done_stages"]
    # checkpoints/round_<k>.pt: the policy that rolled out round k (round 0: the MTRNN stage's)
    rounds = [torch.load(r.run_dir / "checkpoints" / f"round_{k}.pt", weights_only=True) for k in range(2)]
    assert [c["epoch"] for c in rounds] == [0, 2] and all(c["done_stages"] == ["cae", "features", "mtrnn"] for c in rounds)
    w = "mtrnn.cell.cf_cf.weight"  # the fast context's recurrent weights (Eq. 2)
    assert not torch.equal(rounds[0]["model"][w], rounds[1]["model"][w])
    assert not torch.equal(rounds[1]["model"][w], ck["model"][w])
    ev = cli("evaluate", f"eval.checkpoint={r.run_dir / 'checkpoints' / 'round_1.pt'}", "env=fast", "env.image_size=32",
             "env.time_limit_steps=20", "eval.ingredients=[plain]", "eval.heats=[190]", "eval.trials=1",
             "eval.figures=false", "eval.progress=false")
    assert ev.returncode == 0, ev.stderr[-3000:]
    assert ev.summary["experiment"].endswith("@dagger_round(1)")  # a rung of its own in a report
    # the demos' cached features are the final CAE's encoding of their frames
    from egg_agent.policy.cae import CAE
    from egg_agent.policy.config import model_config_from_dict

    demo = EggDataset(Path(s["dataset"]), cache_dir=r.run_dir / "data_cache" / "train")
    conf = json.loads(ck["config"]) if isinstance(ck["config"], str) else ck["config"]
    mc = model_config_from_dict(conf["model"])
    cae = CAE(mc.cae, mc.cae.mid_whole)
    cae.load_state_dict({k[len("caes.whole."):]: v for k, v in ck["model"].items() if k.startswith("caes.whole.")})
    td = demo.load_episode(0)
    with torch.no_grad():
        enc = cae.eval().encode(td.get(("observation", "image", "whole")))
    torch.testing.assert_close(td.get(("observation", "feature", "whole")), enc, atol=1e-5, rtol=1e-4)


@pytest.mark.slow
def test_rollout_checkpoint_selection_keeps_the_best_and_evaluate_uses_it(cli, tmp_path):
    args = ["train", "env=fast", "env.image_size=32", "env.time_limit_steps=30", "collect.trials=1",
            "collect.ingredients=[plain]", "collect.heats=[190]", "collect.progress=false", "train.cae_epochs=1",
            "train.mtrnn_epochs=4", "train.progress=false", "train.select.every=2", "train.select.workers=1"]
    r = cli(*args)
    assert r.returncode == 0, r.stderr[-3000:]
    sel = r.summary["selection"]
    assert sel["curve"]["epoch"] == [2.0, 4.0] and len(sel["curve"]["success_rate"]) == 2
    assert set(sel["curve"]) >= {"egg_mean_doneness", "egg_raw", "bad_particles"}
    assert sel["chosen"]["epoch"] in (2, 4) and (r.run_dir / "checkpoints" / "best.pt").is_file()
    assert "select: mtrnn epoch 2: validation success" in r.stderr
    ev = cli("evaluate", f"eval.checkpoint={r.run_dir}", "env=fast", "env.time_limit_steps=30",
             "eval.ingredients=[plain]", "eval.heats=[190]", "eval.trials=1", "eval.figures=false",
             "eval.progress=false")
    assert ev.returncode == 0, ev.stderr[-3000:]
    assert ev.summary["checkpoint"].endswith("best.pt") and ev.summary["test_seeds"] == [1_000_000]
    final = cli("evaluate", f"eval.checkpoint={r.run_dir}", "eval.checkpoint_choice=final", "env=fast",
                "env.time_limit_steps=30", "eval.ingredients=[plain]", "eval.heats=[190]", "eval.trials=1",
                "eval.figures=false", "eval.progress=false")
    assert final.returncode == 0 and final.summary["checkpoint"].endswith("final.pt")
    # a run resumed from a checkpoint a check wrote (best.pt is a copy of one: the run's last.pt at that
    # epoch) keeps the checks so far in its curve
    best = torch.load(r.run_dir / "checkpoints" / "best.pt", weights_only=True)
    assert (best["stage"], best["epoch"]) == ("mtrnn", sel["chosen"]["epoch"])
    more = cli(*(a for a in args if not a.startswith("train.mtrnn_epochs")), "train.mtrnn_epochs=6",
               f"train.resume={r.run_dir / 'checkpoints' / 'best.pt'}", "hydra.run.dir=more")
    assert more.returncode == 0, more.stderr[-3000:]
    assert more.summary["selection"]["curve"]["epoch"] == [2.0, 4.0, 6.0]
    n = sel["curve"]["epoch"].index(sel["chosen"]["epoch"]) + 1  # the checks in best.pt's history
    assert more.summary["selection"]["curve"]["success_rate"][:n] == sel["curve"]["success_rate"][:n]


@pytest.mark.slow
def test_selection_over_dagger_rounds_checks_round_0_on_the_validation_seeds(cli, tmp_path):
    """``train.select`` in a DAgger stage resumed from the policy stage's ``round_0.pt``: round 0's policy is
    checked before any DAgger epoch (the candidates are rounds 0..R), and the checks are ``evaluate``'s
    episodes on the validation seeds (``eval.seed_base=2000000 eval.seed=<train seed>``), never the test ones."""
    base = ["train", "env=fast", "env.image_size=32", "env.time_limit_steps=30", "collect.trials=1",
            "collect.ingredients=[plain]", "collect.heats=[190]", "collect.progress=false", "train.cae_epochs=1",
            "train.mtrnn_epochs=2", "train.progress=false", "train.stages=[cae,features,mtrnn,dagger]",
            "train.dagger.trials=1", "train.dagger.epochs=2", "train.dagger.workers=1", "train.dagger.beta=[0.0]"]
    first = cli(*base, "train.dagger.rounds=1", "hydra.run.dir=first")
    assert first.returncode == 0, first.stderr[-3000:]
    assert "selection" not in first.summary
    r = cli(*base, "train.dagger.rounds=2", f"train.resume={first.run_dir / 'checkpoints' / 'round_0.pt'}",
            "train.select.every=2", "train.select.trials=1", "train.select.workers=1", "hydra.run.dir=second")
    assert r.returncode == 0, r.stderr[-3000:]
    curve = r.summary["selection"]["curve"]
    assert curve["epoch"] == [2.0, 4.0, 6.0]  # round 0's policy (MTRNN epoch 2), then the end of rounds 0 and 1
    assert "select: dagger epoch 0: validation success" in r.stderr
    ev = cli("evaluate", f"eval.checkpoint={first.run_dir / 'checkpoints' / 'round_0.pt'}", "env=fast",
             "env.image_size=32", "env.time_limit_steps=30", "eval.ingredients=[plain]", "eval.heats=[190]",
             "eval.trials=1", "eval.seed_base=2000000", "eval.figures=false", "eval.progress=false")
    assert ev.returncode == 0, ev.stderr[-3000:]
    assert ev.summary["test_seeds"] == [2_000_000]
    assert ev.summary["success_rate"] == curve["success_rate"][0]
    assert ev.summary["egg"]["steps"] == curve["egg_steps"][0]
    assert ev.summary["egg"]["mean_doneness"] == pytest.approx(curve["egg_mean_doneness"][0])


def _relabelled_policy_env(steps: int, sync_exit: bool = True, exit_from: str = "expert"):
    """The rollout env of one "policy" episode (plain egg at 190 degC, ``steps`` long) with the shadow
    relabelling expert (beta 0: the commands sent are the test's)."""
    cfg = dict(n_particles=40, cook_speed=2.0, time_limit_steps=steps, image_size=32, heat_transfer_jitter=0.0)
    expert = dict(stroke_pattern="rose", approach_angle_deg=[-130, -105], rim_direction=1, rim_circles=[1, 1],
                  sync_exit=sync_exit)
    return make_rollout_env([EpisodeSpec(0, "plain", 190.0, 0, DAGGER_BASE, "policy")], cfg, expert_cfg=expert,
                            label_expert=True, beta=0.0, exit_from=exit_from)


def _leave_for_home_rollout(sync_exit: bool, leave: int = 70, steps: int = 120):
    """A "policy" episode (egg at 190 degC) that executes the expert's labels until ``leave``, then lifts the arm out of
    the pan to 0.15 rad short of home (the wrist pitch) and stays there, as ``dagger_cpu``'s stalled exits
    did; the time limit's give-up point (``give_up_steps`` before it) comes while it waits. Returns the
    labels' and the arm's largest joint deviations from home per step."""
    env = _relabelled_policy_env(steps, sync_exit=sync_exit)
    td = env.reset()
    home = np.asarray(env.base_env.inner.physics.cfg.home_qpos, float)
    target = home + np.eye(7)[5] * -0.15
    label_gap, arm_gap = [], []
    for t in range(steps):
        label = td.get(("actor", "action")).numpy().astype(float)
        q = td.get(("observation", "joint_angle")).numpy().astype(float)
        label_gap.append(np.abs(label - home).max())
        arm_gap.append(np.abs(q - home).max())
        d = target - q
        cmd = label if t < leave else q + d * min(1.0, 0.09 / max(np.abs(d).max(), 1e-9))
        td.set("action", torch.as_tensor(cmd, dtype=torch.float32))
        td = env.step(td)
        if bool(td.get(("next", "done"))):
            break
        td = td.get("next")
    env.close()
    return np.array(label_gap), np.array(arm_gap)


def _flag_rollout(exit_from: str, flag_on: int | None, steps: int = 120):
    """A "policy" episode that executes the relabeller's labels, its policy's exit flag ``("exit", "flag")`` 0
    before step ``flag_on`` and 1 from it (None: never). Returns the relabeller's phase per step."""
    env = _relabelled_policy_env(steps, exit_from=exit_from)
    td = env.reset()
    phases = []
    for t in range(steps):
        phases.append(int(td.get(("actor", "phase"))))
        td.set("action", td.get(("actor", "action")).clone())
        td.set(("exit", "flag"), torch.tensor([float(flag_on is not None and t >= flag_on)]))
        td = env.step(td)
        if bool(td.get(("next", "done"))):
            break
        td = td.get("next")
    env.close()
    return np.array(phases)


def test_relabeller_follows_the_policys_exit_flag():
    """``exit_from="policy"`` (train.dagger.exit_from): the relabeller goes home the step after the policy's
    flag is set, from mid-stroke, and never before it, not even at the time limit's give-up point, where
    the egg-deciding relabeller goes home."""
    home = (PHASE_ID["return"], PHASE_ID["hold"])
    own = _flag_rollout("expert", None)
    assert np.isin(own[-10:], home).all()  # its own decision (the egg, or the give-up point): home before the limit
    never = _flag_rollout("policy", None)
    assert len(never) == 120 > len(own) and not np.isin(never, home).any()  # the flag never set: cooks to the end
    on = 60
    synced = _flag_rollout("policy", on)
    assert synced[on] in (PHASE_ID["stir"], PHASE_ID["flip"], PHASE_ID["cut"])  # mid-stroke when the flag comes
    assert not np.isin(synced[:on + 1], home).any() and np.isin(synced[on + 1:], home).all()
    np.testing.assert_array_equal(synced[:on + 1], never[:on + 1])  # the same episode until the flag
    with pytest.raises(ValueError, match="exit_from"):
        make_rollout_env([EpisodeSpec(0, "plain", 190.0, 0, DAGGER_BASE, "policy")], dict(image_size=32),
                         label_expert=True, exit_from="detector")


def test_relabeller_sends_a_lifted_arm_home_once_it_is_time():
    steps = 120
    give_up = steps - ExpertConfig().give_up_steps  # where the expert goes home at the latest
    label, arm = _leave_for_home_rollout(sync_exit=True, steps=steps)
    assert np.all(np.abs(arm[85:] - 0.15) < 0.01)  # the "policy" waits out there
    assert np.all(label[80:give_up - 2] > arm[80:give_up - 2] + 0.05)  # before give-up: back in to the stroke
    assert np.all(label[give_up + 2:] < 0.08)  # then: home, from where the arm is
    # off (the first dagger_cpu runs): the expert only decides the exit at the rose centre, so the waiting
    # arm is labelled "back into the pan" to the end, beside the demos' "home" at the same pose
    label_off, arm_off = _leave_for_home_rollout(sync_exit=False, steps=steps)
    np.testing.assert_allclose(arm_off[:give_up], arm[:give_up], atol=1e-6)
    assert np.all(label_off[give_up + 2:] > arm_off[give_up + 2:] + 0.05)

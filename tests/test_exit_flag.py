"""The exit flag (``model.exit_flag``, egg_agent/policy/exit_flag.py): the flag from the demos' phases, the
detector's training frames and fit, the gate's confirmation and latch, the IO layout and Eq. 10's rate of
the flag, and a training + evaluation on real sim demos whose expert goes home (subprocess)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from egg_agent.errors import ConfigError
from egg_agent.policy.config import validate
from egg_agent.policy.exit_flag import (
    ExitDetector,
    ExitGate,
    detector_inputs,
    detector_labels,
    fit_exit_detector,
    phase_flag,
    rollout_exit_frames,
)
from egg_agent.policy.io import feedback_vector, io_layout
from egg_agent.rollout.collect import collect_plan
from egg_agent.rollout.episodes import make_schedule
from envs.expert import PHASE_ID
from tests.helpers import tiny_model_config

#: a small sim whose expert stirs, flips and goes home in ~100 steps
HOME_ENV = dict(n_particles=24, cook_speed=8.0, time_limit_steps=200, image_size=32, home_hold_steps=2,
                heat_transfer_jitter=0.0)


def test_flag_from_phases_and_the_detectors_frames():
    P = PHASE_ID
    phases = torch.tensor([[P["rim"], P["stir"], P["stir"], P["flip"], P["stir"], P["return"], P["return"], P["hold"]],
                           [P["rim"], P["stir"], P["stir"], P["stir"], P["stir"], P["stir"], 0, 0]])
    mask = torch.tensor([[True] * 8, [True] * 6 + [False] * 2])
    assert phase_flag(phases)[..., 0].tolist() == [[0, 0, 0, 0, 0, 1, 1, 1], [0, 0, 0, 0, 0, 0, 0, 0]]
    label, use = detector_labels(phases, mask, lead=2)
    # the way home is left out; its last 2 frames before it are positive; a demo that never goes home is negative
    assert use.tolist() == [[True] * 5 + [False] * 3, [True] * 6 + [False] * 2]
    assert label.tolist() == [[0, 0, 0, 1, 1, 0, 0, 0], [0] * 8]


def test_the_relabelled_frames_and_their_rules():
    """train.exit_relabel's frames of one rollout: those before the flag, labelled by the mean doneness or by
    "no raw particle in the pan" (the outcome's raw test: a mean of 0.99 can leave a particle raw)."""
    a = {"input": np.array([[0.0], [0.0], [0.0], [0.0], [1.0]]), "feature_whole": np.arange(5.0)[:, None],
         "feature_trimmed": -np.arange(5.0)[:, None], "doneness": np.array([[0.5], [0.98], [0.991], [0.999], [1.0]]),
         "raw": np.array([[40.0], [3.0], [1.0], [0.0], [0.0]])}
    f, y = rollout_exit_frames(a, ["whole", "trimmed"])
    assert f.tolist() == [[0, 0], [1, -1], [2, -2], [3, -3]] and y.tolist() == [0, 0, 1, 1]
    assert rollout_exit_frames(a, ["whole", "trimmed"], "no_raw")[1].tolist() == [0, 0, 0, 1]
    with pytest.raises(ValueError, match="rule"):
        rollout_exit_frames(a, ["whole"], "mean")
    # model.exit_detector_time: each frame's step t (its row in the episode) is one more input column
    f, y = rollout_exit_frames(a, ["whole", "trimmed"], time=True)
    assert f.tolist() == [[0, 0, 0], [1, -1, 1], [2, -2, 2], [3, -3, 3]] and y.tolist() == [0, 0, 1, 1]


def test_detector_fit_and_the_gates_confirmation_and_latch():
    gen = torch.Generator().manual_seed(0)
    X = torch.randn(400, 5, generator=gen)
    y = (X[:, 0] + 0.5 * X[:, 2] > 0.3).float()
    det = ExitDetector(5)
    fit = fit_exit_detector(det, X * 3.0 + 1.0, y)  # scaled and shifted: the standardisation is folded back
    assert fit["frames"] == 400 and fit["positives"] == int(y.sum()) and fit["train_accuracy"] > 0.97
    with torch.no_grad():
        assert ((det(X * 3.0 + 1.0)[:, 0] > 0.5).float() == y).float().mean() > 0.97
    with pytest.raises(ValueError, match="positive and negative"):
        fit_exit_detector(ExitDetector(5), X, torch.zeros(400))

    # the gate on a hand-set detector: p[t] = sigmoid(10 (f - 0.5)) on one feature
    from tensordict import TensorDict

    det = ExitDetector(1)
    with torch.no_grad():
        det.linear.weight.fill_(10.0)
        det.linear.bias.fill_(-5.0)
    gate = ExitGate(det, ["whole"], threshold=0.5, confirm=2)
    f = [0.0, 1.0, 0.0, 1.0, 1.0, 0.0, 0.0, 1.0]  # one done frame, then two in a row (set), then raw frames
    count, flags = None, []
    for t, v in enumerate(f):
        td = TensorDict({("observation", "feature", "whole"): torch.tensor([[v]]),
                         "is_init": torch.tensor([[t == 0 or t == 7]])}, batch_size=[1])
        if count is not None:
            td.set(("exit", "count"), count)
        gate(td)
        count = td.get(("next", "exit", "count"))
        flags.append(float(td.get(("exit", "flag"))))
    # set on the second consecutive done frame, latched through raw-looking frames, reset by is_init
    assert flags == [0, 0, 0, 0, 1, 1, 1, 0]


def test_the_detectors_time_input():
    """model.exit_detector_time: the gate counts the steps since is_init (its own state) and the detector reads
    that count beside the features; a fit on frames that only time separates learns it."""

    # frames that look alike: done from step 30 on (cooking only advances with time)
    gen = torch.Generator().manual_seed(0)
    steps = torch.arange(60.0).repeat(4)
    feats = torch.randn(240, 3, generator=gen)
    y = (steps >= 30).float()
    assert fit_exit_detector(ExitDetector(3), feats, y)["train_accuracy"] < 0.7
    det = ExitDetector(3, time=True)
    assert det.linear.in_features == 4
    fit = fit_exit_detector(det, detector_inputs(feats, steps, True), y)
    assert fit["train_accuracy"] > 0.97
    gate = ExitGate(det, ["whole"], threshold=0.5, confirm=2)
    assert ("exit", "step") in gate.in_keys and ("next", "exit", "step") in gate.out_keys
    flags, seen = run_counting_gate(gate, 3, 70, (0, 50))
    assert seen[:3] == [1.0, 2.0, 3.0] and seen[50] == 1.0  # the count restarts at is_init
    on = flags.index(1.0)
    assert 29 <= on <= 33 and all(flags[on:50]) and not any(flags[50:])
    with pytest.raises(ConfigError, match="exit_detector_time"):
        c = tiny_model_config()
        c.exit_flag, c.exit_detector_time = True, "yes"
        validate(c)


def run_counting_gate(gate, n_features, steps, inits) -> tuple[list[float], list[float]]:
    """A step-counting gate (time input or deadline) run ``steps`` steps on zero features, ``is_init`` at the
    steps in ``inits``, its count and step carried between steps: the flag and the next step count of each."""
    from tensordict import TensorDict

    state, flags, seen = {}, [], []
    for t in range(steps):
        td = TensorDict({("observation", "feature", "whole"): torch.zeros(1, n_features),
                         "is_init": torch.tensor([[t in inits]])}, batch_size=[1])
        for key, v in state.items():
            td.set(key, v)
        gate(td)
        state = {k: td.get(("next", *k)) for k in (("exit", "count"), ("exit", "step"))}
        flags.append(float(td.get(("exit", "flag"))))
        seen.append(float(td.get(("next", "exit", "step"))))
    return flags, seen


def test_the_exit_deadline():
    """model.exit_deadline: the gate counts the steps since is_init and sets (and latches) the flag from the
    detector's deadline on whatever p says; unfitted (infinite) it never does; a non-boolean is refused."""

    det = ExitDetector(2, deadline=True)
    assert det.counts_steps and not det.time and det.linear.in_features == 2 and "deadline" in det.state_dict()
    with torch.no_grad():
        det.linear.bias.fill_(-20.0)  # p ~ 0: the detector alone never sets the flag
    gate = ExitGate(det, ["whole"], threshold=0.5, confirm=3)
    assert ("exit", "step") in gate.in_keys

    assert not any(run_counting_gate(gate, 2, 12, (0,))[0])  # not fitted: no deadline
    det.deadline.fill_(4.0)
    # set at step 4 (no confirmation frames), latched, and the clock restarts at is_init (step 8)
    assert run_counting_gate(gate, 2, 14, (0, 8))[0] == [0, 0, 0, 0, 1, 1, 1, 1, 0, 0, 0, 0, 1, 1]
    assert not ExitDetector(2).counts_steps and ExitDetector(2).deadline is None
    with pytest.raises(ConfigError, match="exit_deadline"):
        c = tiny_model_config()
        c.exit_flag, c.exit_deadline = True, 1
        validate(c)


def test_layout_feedback_and_model_with_the_flag():
    cfg = tiny_model_config()
    cfg.exit_flag = True
    layout = io_layout(cfg)
    assert layout[-1] == ("exit", 68, 69) and [m for m, _, _ in layout][-2] == "motor"
    alpha = feedback_vector(layout, cfg.feedback)
    assert alpha[-1] == 0.0 and alpha[-2] == cfg.feedback.motor
    from egg_agent.policy.model import build_model

    model = build_model(cfg)
    assert model.exit_detector.linear.in_features == 50
    assert "exit_detector.linear.weight" in model.state_dict()
    for bad, key in ((dict(exit_threshold=1.0), "exit_threshold"), (dict(exit_confirm_steps=0), "exit_confirm_steps"),
                     (dict(modalities=["torque", "motor"]), "exit_flag")):
        c = tiny_model_config()
        c.exit_flag = True
        for k, v in bad.items():
            setattr(c, k, v)
        with pytest.raises(ConfigError, match=key):
            validate(c)


@pytest.fixture(scope="module")
def home_demos(tmp_path_factory):
    root = tmp_path_factory.mktemp("home") / "demos"
    collect_plan(make_schedule(["plain", "corn"], [190], 1), root, env_overrides=HOME_ENV, show_progress=False,
                 frames_per_worker=8)
    return root


SIZES = ["model.cae.image_size=32", "data.image_size=32", "model.cae.fc_hidden=16", "model.mtrnn.cf_size=8",
         "model.mtrnn.cs_size=3", "train.cae_epochs=1", "train.mtrnn_epochs=3", "train.progress=false"]


def evaluate_one_episode(cli, run_dir, env, *extra) -> dict:
    """``evaluate`` (with the overrides ``extra``) of one plain 190-degree episode of the run, its arrays
    (``input``, ``exit_prob``, ...)."""
    ev = cli("evaluate", f"eval.checkpoint={run_dir}", *env, "eval.ingredients=[plain]", "eval.heats=[190]",
             "eval.trials=1", "eval.progress=false", "eval.arrays_per_condition=1", "eval.figures=false", *extra)
    assert ev.returncode == 0, ev.stderr[-3000:]
    rec = json.loads((ev.run_dir / "episodes.jsonl").read_text().splitlines()[0])
    return dict(np.load(ev.run_dir / rec["arrays"]))


@pytest.mark.slow
def test_train_and_evaluate_with_the_exit_flag(cli, home_demos):
    from egg_agent.data import EggDataset

    ds = EggDataset(home_demos)
    assert all(e["outcome"]["end"] == "home" for e in ds.episodes)
    r = cli("train", f"data.paths=[{home_demos}]", *SIZES, "model.exit_flag=true", "train.exit_lead_steps=5")
    assert r.returncode == 0, r.stderr[-3000:]
    s = r.summary
    assert s["io_dim"] == 69 and "exit detector:" in r.stderr
    d = s["exit_detector"]
    home_steps = [int(np.argmax(ds.load_episode(i, with_features=False).get("expert_phase").numpy() == PHASE_ID["return"]))
                  for i in range(len(ds))]  # each demo's first step of its way home
    assert d["frames"] == sum(home_steps) and d["positives"] == 5 * len(ds) and d["demos"] == len(ds)
    assert d["demos_flag_set"] == len(ds) and abs(d["flag_minus_home_step_mean"]) <= 5  # on the demos' own frames
    ck = torch.load(r.run_dir / "checkpoints" / "final.pt", weights_only=True)
    assert ck["model"]["exit_detector.linear.weight"].abs().sum() > 0  # fitted, not the zero init

    env = [f"env.{k}={v}" for k, v in HOME_ENV.items() if k != "time_limit_steps"] + ["env.time_limit_steps=60"]
    arr = evaluate_one_episode(cli, r.run_dir, env)
    flag, p = arr["input"][:, -1], arr["exit_prob"][:, 0]
    assert set(np.unique(flag)) <= {0.0, 1.0} and np.all(np.diff(flag) >= 0)  # set once, then latched
    # the gate's rule on the recorded probabilities: set after 3 consecutive frames above 0.5
    assert flag.tolist() == gate_rule(p) and flag[-1] == 1.0  # the egg cooks within the episode: the flag is set

    # the privileged diagnostic: the gate reads the sim's mean doneness (scene measures turned on) in place of p
    orc = cli("evaluate", f"eval.checkpoint={r.run_dir}", *env, "eval.ingredients=[plain]", "eval.heats=[190]",
              "eval.trials=1", "eval.progress=false", "eval.arrays_per_condition=1", "eval.figures=false",
              "eval.exit_oracle=0.2")
    assert orc.returncode == 0, orc.stderr[-3000:]
    assert orc.summary["experiment"].endswith("@exit_oracle(0.2)") and orc.summary["exit_override"] == {"exit_oracle": 0.2}
    rec = json.loads((orc.run_dir / "episodes.jsonl").read_text().splitlines()[0])
    arr = np.load(orc.run_dir / rec["arrays"])
    done, flag = arr["doneness"][:, 0], arr["input"][:, -1]
    first = next(t for t in range(2, len(done)) if (done[t - 2:t + 1] >= 0.2).all())
    assert flag[:first].max() == 0.0 and flag[first:].min() == 1.0
    thr = cli("evaluate", f"eval.checkpoint={r.run_dir}", *env, "eval.ingredients=[plain]", "eval.heats=[190]",
              "eval.trials=1", "eval.progress=false", "eval.figures=false", "eval.exit_threshold=0.3")
    assert thr.returncode == 0 and thr.summary["experiment"].endswith("@eval.exit_threshold(0.3)"), thr.stderr[-3000:]

    # train.exit_relabel on the finished run (resumed): the trained policy's own frames (validation seeds),
    # labelled by the sim's doneness, join the demos'; nothing else is trained again
    rl = cli("train", f"data.paths=[{home_demos}]", *SIZES, "model.exit_flag=true", "train.exit_lead_steps=5",
             f"train.resume={r.run_dir}", *env, "collect.ingredients=[plain]", "collect.heats=[190]",
             "train.exit_relabel.trials=1", "train.exit_relabel.workers=1", "train.exit_relabel.doneness=0.2",
             "train.exit_relabel.rounds=2")
    assert rl.returncode == 0, rl.stderr[-3000:]
    assert rl.summary["epochs"] == s["epochs"] and "exit relabel: round 2:" in rl.stderr
    x, by = rl.summary["exit_relabel"], rl.summary["exit_relabel"]["by_round"]
    assert x["episodes"] == 1 and by["round"] == [1, 2] and x["round"] == 2
    assert all(0 < p < f <= 60 for p, f in zip(by["rollout_positives"], by["rollout_frames"]))
    # each round's refit: the demos' frames and every round's rollout frames so far (DAgger's aggregation)
    assert by["refit_frames"] == [d["frames"] + sum(by["rollout_frames"][:k + 1]) for k in range(2)]
    assert x["refit_positives"] == d["positives"] + sum(by["rollout_positives"])
    assert "(2000101..2000101)" in rl.stderr  # round 2 on validation seeds of its own (trial 101)
    frames = torch.load(rl.run_dir / "checkpoints" / "final.pt", weights_only=True)["exit_frames"]
    assert frames["features"].shape[0] == frames["labels"].numel() == sum(by["rollout_frames"])
    refit = torch.load(rl.run_dir / "checkpoints" / "final.pt", weights_only=True)["model"]["exit_detector.linear.weight"]
    assert not torch.equal(refit, ck["model"]["exit_detector.linear.weight"])  # refitted
    old_mtrnn = {k: v for k, v in ck["model"].items() if k.startswith("mtrnn.")}
    new_model = torch.load(rl.run_dir / "checkpoints" / "final.pt", weights_only=True)["model"]
    assert all(torch.equal(v, new_model[k]) for k, v in old_mtrnn.items())  # the MTRNN as it was
    assert "exit_relabel.trials" in cli("train", "train.exit_relabel.trials=1").stderr.strip().splitlines()[-1]

    # model.exit_detector_time on the finished run (resumed): the detector, of another form than the checkpoint's,
    # is fitted on the demos with each frame's step, relabelled on the policy's frames, and deployed with its count
    tm = cli("train", f"data.paths=[{home_demos}]", *SIZES, "model.exit_flag=true", "train.exit_lead_steps=5",
             "model.exit_detector_time=true", f"train.resume={r.run_dir}", *env, "collect.ingredients=[plain]",
             "collect.heats=[190]", "train.exit_relabel.trials=1", "train.exit_relabel.workers=1",
             "train.exit_relabel.doneness=0.2")
    assert tm.returncode == 0, tm.stderr[-3000:]
    assert "fitted on the demos" in tm.stderr and tm.summary["exit_detector"]["frames"] == d["frames"]
    timed = torch.load(tm.run_dir / "checkpoints" / "final.pt", weights_only=True)
    assert timed["model"]["exit_detector.linear.weight"].shape == (1, 51)
    x = timed["exit_frames"]["features"]
    assert x.shape[1] == 51 and x[:, -1].tolist() == list(range(x.shape[0]))  # one episode's steps 0, 1, ...
    assert all(torch.equal(v, timed["model"][k]) for k, v in old_mtrnn.items())
    arr = evaluate_one_episode(cli, tm.run_dir, env)
    assert arr["input"][:, -1].tolist() == gate_rule(arr["exit_prob"][:, 0])
    # p[t] of the deployed gate is the detector on [features, t]: the step count carried between env steps
    gap = np.abs(timed_detector_p(arr, timed["model"]) - arr["exit_prob"][:, 0]).max()
    frozen = np.abs(timed_detector_p(arr, timed["model"], counting=False) - arr["exit_prob"][:, 0]).max()
    assert gap < 2e-3 < frozen  # a count stuck at 0 would not match (measured here: 3e-4 against 0.88)
    # model.exit_deadline on the finished run (resumed): the detector of another form is fitted on the demos again
    # (the same weights: deterministic) with the demos' latest way-home step as its deadline; deployed, the flag is
    # set from that step on whatever p says (here a threshold p never passes)
    dl = cli("train", f"data.paths=[{home_demos}]", *SIZES, "model.exit_flag=true", "train.exit_lead_steps=5",
             "model.exit_deadline=true", f"train.resume={r.run_dir}")
    assert dl.returncode == 0, dl.stderr[-3000:]
    assert "fitted on the demos" in dl.stderr and dl.summary["epochs"] == s["epochs"]
    late = torch.load(dl.run_dir / "checkpoints" / "final.pt", weights_only=True)["model"]
    deadline = max(home_steps)
    assert late["exit_detector.deadline"].tolist() == [deadline] == [dl.summary["exit_detector"]["deadline_step"]]
    assert torch.equal(late["exit_detector.linear.weight"], ck["model"]["exit_detector.linear.weight"])
    past = [e for e in env if not e.startswith("env.time_limit_steps=")] + [f"env.time_limit_steps={deadline + 20}"]
    arr = evaluate_one_episode(cli, dl.run_dir, past, "eval.exit_threshold=0.999999")
    flag, p = arr["input"][:, -1], arr["exit_prob"][:, 0]
    assert len(flag) > deadline and flag[deadline] == 1.0 and p.max() <= 0.999999
    assert flag.tolist() == [max(a, float(t >= deadline)) for t, a in enumerate(gate_rule(p, 0.999999))]

    # a run whose rounds were made with the other form cannot go on with this one
    bad = cli("train", f"data.paths=[{home_demos}]", *SIZES, "model.exit_flag=true", "model.exit_detector_time=true",
              f"train.resume={rl.run_dir}", "train.exit_relabel.trials=1")
    assert bad.returncode == 2 and "model.exit_detector_time" in bad.stderr.strip().splitlines()[-1], bad.stderr[-2000:]

    # DAgger on the trained run (resumed with the time input, a detector of another form than the checkpoint's):
    # the detector is fitted on the demos before the first round rolls the policy out, and again after the CAEs'
    # epochs; the relabelling expert's exit follows the policy's own flag (train.dagger.exit_from=policy), so the
    # rounds' flag in T[t] (its phase) is the deployed gate's, one step behind
    dg = cli("train", f"data.paths=[{home_demos}]", *SIZES, *env, "model.exit_flag=true", "train.exit_lead_steps=5",
             "model.exit_detector_time=true", f"train.resume={r.run_dir}", "collect.ingredients=[plain]",
             "collect.heats=[190]", "train.stages=[cae,features,mtrnn,dagger]", "train.dagger.rounds=1",
             "train.dagger.trials=1", "train.dagger.epochs=2", "train.dagger.workers=1", "train.dagger.cae_epochs=1",
             "train.dagger.exit_from=policy")
    assert dg.returncode == 0, dg.stderr[-3000:]
    assert dg.summary["epochs"]["dagger"] == 2 and dg.stderr.count("of another form") == 1
    assert dg.stderr.count("frames positive") == 2  # before the round, after the CAEs' epochs
    rolled = torch.load(dg.run_dir / "checkpoints" / "round_0.pt", weights_only=True)["model"]  # rolled out round 0
    assert rolled["exit_detector.linear.weight"].shape == (1, 51)
    assert rolled["exit_detector.linear.weight"][0, -1] != 0  # fitted with its time input, not the zero init
    rollout = EggDataset(dg.run_dir / "dagger" / "round_0")
    ep = rollout.load_episode(0, with_features=False)
    phase, policy_flag = ep.get("expert_phase"), ep.get("policy_exit_flag")
    assert len(rollout) == 1 and phase.numel() == rollout.episodes[0]["length"] and (phase != PHASE_ID["hold"]).any()
    assert rollout.meta["dagger"]["exit_from"] == "policy" and policy_flag.max() == 1.0  # the policy's gate set it
    assert phase_flag(phase)[0, 0] == 0 and torch.equal(phase_flag(phase)[1:, 0], policy_flag[:-1])
    bad = cli("train", "train.dagger.exit_from=policy")
    assert bad.returncode == 2 and "train.dagger.exit_from" in bad.stderr.strip().splitlines()[-1], bad.stderr[-2000:]

    bad = cli("train", "train.exit_relabel.rule=mean")
    assert bad.returncode == 2 and "train.exit_relabel.rule" in bad.stderr.strip().splitlines()[-1]
    real = cli("train", "+experiment=smoke", "model.exit_flag=true")
    assert real.returncode != 0 and "Traceback" not in real.stderr and "expert_phase" in real.stderr.strip().splitlines()[-1]


def timed_detector_p(arr, state, counting=True) -> np.ndarray:
    """p[t] of the timed exit detector in checkpoint ``state`` on an evaluated episode's CAE features and the
    steps 0, 1, ... (``counting``) or a count stuck at 0, computed here from the weights."""
    f = torch.as_tensor(np.concatenate([arr["feature_whole"], arr["feature_trimmed"]], -1))
    steps = torch.arange(f.shape[0]) if counting else torch.zeros(f.shape[0])
    w, b = state["exit_detector.linear.weight"], state["exit_detector.linear.bias"]
    return torch.sigmoid(detector_inputs(f, steps, True) @ w.T + b)[:, 0].numpy()


def gate_rule(p, threshold=0.5, confirm=3):
    """The flag the gate sets on recorded probabilities: after ``confirm`` consecutive frames above ``threshold``."""
    run, want = 0, []
    for v in p:
        run = run if run >= confirm else (run + 1 if v > threshold else 0)
        want.append(float(run >= confirm))
    return want


@pytest.mark.slow
@pytest.mark.parametrize("policy,extra", [("bc_rnn", ["policy.bc_rnn.epochs=2", "policy.bc_rnn.hidden_size=16",
                                                      "model.exit_detector_time=true"]),
                                         ("act", ["policy.act.epochs=1", "policy.act.hidden_dim=16",
                                                  "policy.act.dim_feedforward=32", "model.exit_detector_time=true"])])
def test_the_other_policies_read_the_exit_flag(cli, home_demos, policy, extra):
    """ACT and BC-RNN read T[t] too: with model.exit_flag their input gains the flag, the detector is fitted
    before their stage, and at deployment the gate sets it, its latch carried with their recurrent state
    (issue 19: the remedies applied alike), and with the detector's time input its step count too."""
    r = cli("train", f"data.paths=[{home_demos}]", *SIZES, f"policy={policy}", *extra, "model.exit_flag=true",
            "train.exit_lead_steps=5")
    assert r.returncode == 0, r.stderr[-3000:]
    assert r.summary["io_dim"] == 69 and r.summary["policy"] == policy and r.summary["exit_detector"]["demos"] > 0
    ck = torch.load(r.run_dir / "checkpoints" / "final.pt", weights_only=True)
    assert ck["model"]["exit_detector.linear.weight"].abs().sum() > 0 and any(k.startswith(f"{policy}.") for k in ck["model"])
    env = [f"env.{k}={v}" for k, v in HOME_ENV.items() if k != "time_limit_steps"] + ["env.time_limit_steps=60"]
    arr = evaluate_one_episode(cli, r.run_dir, env)
    assert arr["input"].shape[1] == 69 and arr["input"][:, -1].tolist() == gate_rule(arr["exit_prob"][:, 0])
    if "model.exit_detector_time=true" in extra:  # p[t] is the detector on [features, t]: the count carried
        p = timed_detector_p(arr, ck["model"])
        assert ck["model"]["exit_detector.linear.weight"].shape == (1, 51)
        assert np.abs(p - arr["exit_prob"][:, 0]).max() < 2e-3


def test_exit_overrides_need_a_model_with_the_flag(cli, tmp_path):
    from tests.helpers import TINY_ENV, tiny_checkpoint

    ck = tiny_checkpoint(tmp_path / "ck.pt")
    bad = cli("evaluate", f"eval.checkpoint={ck}", *TINY_ENV, "eval.ingredients=[plain]", "eval.heats=[190]",
              "eval.trials=1", "eval.progress=false", "eval.figures=false", "eval.exit_oracle=0.99")
    assert bad.returncode == 2 and len(bad.stderr.strip().splitlines()) == 1, bad.stderr[-2000:]
    assert "eval.exit_oracle" in bad.stderr and "no exit flag" in bad.stderr
    rng = cli("evaluate", f"eval.checkpoint={ck}", "eval.exit_threshold=1.5")
    assert rng.returncode == 2 and "eval.exit_threshold" in rng.stderr.strip().splitlines()[-1]

"""The ``policy`` group (docs/design.md, "Policies"): ACT and BC-RNN beside the MTRNN -- training on a real log,
checkpoints loaded with weights_only=True, ACT's temporal ensembling by hand, BC-RNN's state reset, the
experiments and config errors, a real CLI train -> evaluate -> report, and bench's ``by_policy``."""

from __future__ import annotations

import json
import math

import pytest
import torch
from omegaconf import OmegaConf
from tensordict import TensorDict

from egg_agent.config import validate
from egg_agent.errors import ConfigError
from egg_agent.policy.io import IO_KEY
from tests.helpers import TINY_ENV, compose_train


def _tiny_policy(name: str, **kw):
    from egg_agent.policy.config import ACTConfig, BCRNNConfig, PolicyConfig

    act = ACTConfig(chunk_size=3, hidden_dim=16, nheads=2, num_encoder_layers=1, dim_feedforward=32, dropout=0.0,
                    **(kw if name == "act" else {}))
    bc = BCRNNConfig(hidden_size=12, num_layers=2, **(kw if name == "bc_rnn" else {}))
    return PolicyConfig(name=name, act=act, bc_rnn=bc)


def _layout():
    return [("torque", 0, 7), ("tactile", 7, 11), ("motor", 11, 18)]


# -- configs ------------------------------------------------------------------------------------------


@pytest.mark.parametrize("name,policy", [("act_cpu", "act"), ("bc_rnn_cpu", "bc_rnn")])
def test_policy_experiments_differ_from_paper_cpu_only_in_the_policy(name, policy):
    a = OmegaConf.to_container(compose_train("+experiment=paper_cpu"))
    b = OmegaConf.to_container(compose_train(f"+experiment={name}"))
    assert a["policy"]["name"] == "mtrnn" and b["policy"]["name"] == policy
    assert (a.pop("name"), b.pop("name")) == ("paper_cpu", name)
    a["policy"].pop("name"), b["policy"].pop("name")
    assert a == b
    same = OmegaConf.to_container(compose_train("+experiment=paper_cpu", f"policy={policy}"))
    assert same["policy"]["name"] == policy


@pytest.mark.parametrize("override,needle", [
    ("policy.act.nheads=3", "policy.act.hidden_dim"),
    ("policy.bc_rnn.loss=gmm", "policy.bc_rnn.loss"),
    ("policy.bc_rnn.seq_len=0", "policy.bc_rnn.seq_len"),
    ("policy.act.ensemble_m=-1", "policy.act.ensemble_m"),
])
def test_bad_policy_settings_are_config_errors(override, needle):
    with pytest.raises(ConfigError, match=needle.replace(".", r"\.")):
        validate(compose_train("policy=act", override))


def test_feedback_rates_are_mtrnn_only():
    with pytest.raises(ConfigError, match=r"eval\.feedback: expected null with policy=bc_rnn"):
        validate(compose_train("policy=bc_rnn", "eval.feedback.image=0.8"))


def test_bad_policy_value_is_one_line(cli):
    r = cli("train", "policy=transformer")
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert r.stderr.strip().splitlines() == ["error: policy: expected one of ['act', 'bc_rnn', 'mtrnn'], got 'transformer'"]
    sweep = cli("train", "-m", "policy=mtrnn,act,transformer")  # every point of a sweep is checked first
    assert sweep.returncode == 2 and sweep.stderr.strip().splitlines()[-1].endswith("got 'transformer'")


# -- ACT: temporal ensembling -----------------------------------------------------------------------------


def _run_actor(actor, xs):
    """The actor step by step over inputs xs [T, D] (state carried as the env's primer does)."""
    from egg_agent.policy.act import CHUNK_KEY, MOTOR_KEY

    state, motors, chunks = {}, [], []
    for t, x in enumerate(xs):
        td = TensorDict({IO_KEY: x, "is_init": torch.tensor([t == 0])}, [])
        for k, v in state.items():
            td[k] = v
        out = actor(td)
        motors.append(out[MOTOR_KEY])
        if CHUNK_KEY in out.keys(True):
            chunks.append(out[CHUNK_KEY])
        state = {k: out[("next", *k)] for k in actor.net.state_keys.values()}
    return torch.stack(motors), chunks


@torch.no_grad()
def test_act_temporal_ensembling_matches_a_hand_computation():
    """ACT's rule (its code: weights exp(-m i) over the chunks that cover step t, i = 0 the oldest, normalised),
    computed here from the chunks the model predicted, against the actor's constant-memory buffers."""
    from egg_agent.policy.act import ACTPolicy

    torch.manual_seed(0)
    m, k = 0.7, 3
    net = ACTPolicy(_tiny_policy("act", ensemble_m=m).act, _layout()).eval()
    xs = torch.randn(7, 18)
    got, chunks = _run_actor(net.actor(), xs)
    for t in range(7):
        makers = [s for s in range(7) if s <= t < s + k]  # oldest first
        w = [math.exp(-m * i) for i in range(len(makers))]
        want = sum(wi * chunks[s][t - s] for wi, s in zip(w, makers)) / sum(w)
        torch.testing.assert_close(got[t], want, rtol=1e-5, atol=1e-6)
    # with 3 chunks covering a step the oldest weighs most: the blend is not the newest chunk's first step
    assert not torch.allclose(got[4], chunks[4][0])
    torch.testing.assert_close(net.predict_motor(xs[None], torch.ones(1, 7, dtype=torch.bool))[0], got, rtol=1e-5, atol=1e-6)
    # open loop: each chunk executed whole, a new one every k steps
    net.cfg.temporal_ensemble = False
    got, chunks = _run_actor(net.actor(), xs)
    for t in range(7):
        torch.testing.assert_close(got[t], chunks[t - t % k][t % k])


# -- BC-RNN: state reset ----------------------------------------------------------------------------------


@torch.no_grad()
def test_bc_rnn_resets_its_state_every_seq_len_steps():
    from egg_agent.policy.bc_rnn import BCRNNPolicy

    torch.manual_seed(0)
    net = BCRNNPolicy(_tiny_policy("bc_rnn", seq_len=3).bc_rnn, _layout()).eval()
    xs = torch.randn(8, 18)
    got, _ = _run_actor(net.actor(), xs)
    fresh = lambda t: _run_actor(net.actor(), xs[t:t + 1])[0][0]  # noqa: E731 - the output from a zero state
    for t in (0, 3, 6):  # reset: the same as a fresh start on that input
        torch.testing.assert_close(got[t], fresh(t))
    for t in (1, 2, 4, 7):  # carried state: not a fresh start
        assert not torch.allclose(got[t], fresh(t), atol=1e-4)
    # the steps 3..5 are the window [3, 6) from a zero state
    window = net._sequence(xs[None, 3:6])[0]
    torch.testing.assert_close(got[3:6], window, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(net.predict_motor(xs[None], torch.ones(1, 8, dtype=torch.bool))[0], got, rtol=1e-5, atol=1e-6)


# -- training on a real log, checkpoints --------------------------------------------------------------------


@pytest.mark.parametrize("policy,extra", [
    ("mtrnn", ["train.mtrnn_epochs=8"]),
    ("act", ["policy.act.epochs=8", "policy.act.lr=1e-3", "policy.act.hidden_dim=32", "policy.act.dim_feedforward=64"]),
    ("bc_rnn", ["policy.bc_rnn.epochs=8", "policy.bc_rnn.lr=1e-3", "policy.bc_rnn.hidden_size=64"]),
])
def test_each_policy_learns_on_a_real_log_and_round_trips(policy, extra, paper_logs, tmp_path, one_torch_thread):
    from egg_agent.policy.model import load_policy_checkpoint
    from egg_agent.training.trainer import train

    cfg = compose_train("+experiment=smoke", f"policy={policy}", "train.log_every=1", "train.checkpoint_every=100",
                   f"data.paths=[{paper_logs / 'train_normal_4_1'}]", *extra)
    validate(cfg)
    summary = train(cfg, tmp_path)
    assert summary["policy"] == policy and summary["epochs"][policy] == 8
    ck = torch.load(tmp_path / "checkpoints" / "final.pt", weights_only=True)
    loss = json.loads(ck["history"])[policy]["total"]
    assert len(loss) == 8 and loss[-1] < 0.8 * loss[0], loss
    assert policy in ck["done_stages"] and any(k.startswith(f"{policy}.") for k in ck["model"])
    _, model, _, _ = load_policy_checkpoint(str(tmp_path / "checkpoints" / "final.pt"), image_input="feature",
                                            inference=False)
    assert model.policy_name == policy
    for k, v in model.state_dict().items():
        torch.testing.assert_close(v, ck["model"][k])
    assert summary["next_step_mse"]["train"]["model"]["motor"] is not None


# -- the CLI: train -> evaluate -> report ----------------------------------------------------------------------

TRAIN = ["train", "env=fast", "collect.trials=1", "collect.ingredients=[plain]", "collect.heats=[190]",
         "collect.progress=false", "train.cae_epochs=1", "train.progress=false", "env.image_size=32",
         "data.image_size=32", "model.cae.image_size=32"]
EVAL = ["env=fast", *TINY_ENV, "eval.ingredients=[plain]", "eval.heats=[190]", "eval.trials=1", "eval.progress=false",
        "eval.chunk_steps=8"]


@pytest.mark.slow
def test_cli_train_evaluate_report_with_act_and_bc_rnn(cli, tmp_path):
    act = cli(*TRAIN, "policy=act", "policy.act.epochs=2", "policy.act.hidden_dim=32", "policy.act.dim_feedforward=64")
    assert act.returncode == 0, act.stderr[-3000:]
    assert act.summary["policy"] == "act" and act.summary["epochs"] == {"cae": 1, "act": 2}
    bc = cli(*TRAIN, "policy=bc_rnn", "policy.bc_rnn.epochs=2", "policy.bc_rnn.hidden_size=32",
             f"train.cae_from={act.run_dir}")
    assert bc.returncode == 0, bc.stderr[-3000:]
    assert "stage cae skipped" in bc.stderr and bc.summary["epochs"] == {"cae": 1, "bc_rnn": 2}
    ev = cli("evaluate", f"eval.checkpoint={act.run_dir}", *EVAL)
    assert ev.returncode == 0, ev.stderr[-3000:]
    s = ev.summary
    assert s["policy_name"] == "act" and s["experiment"] == "default@policy(act)" and s["episodes"] == 1
    assert s["commands_finite"] and "rate-limit" in s["safety_events"]
    rep = cli("report", f"report.path={tmp_path / 'outputs'}", "report.figures=false", *EVAL)
    assert rep.returncode == 0, rep.stderr[-3000:]
    exps = rep.summary["experiments"]
    assert set(exps) == {"default@policy(act)", "default@policy(bc_rnn)"}, exps


# -- bench -------------------------------------------------------------------------------------------------------


@pytest.mark.slow
def test_bench_by_policy_measures_every_policy():
    from dataclasses import asdict

    from egg_agent.analysis.bench_policies import bench_by_policy, by_policy_markdown
    from egg_agent.policy.config import CAEConfig, ModelConfig

    model = asdict(ModelConfig(cae=CAEConfig(image_size=32, fc_hidden=64)))
    policy = asdict(_tiny_policy("mtrnn"))
    b = bench_by_policy(model, policy, episodes=2, steps=24, epochs=2, policy_steps=5, warmup=1)
    assert list(b) == ["mtrnn", "act", "bc_rnn"]
    for r in b.values():
        assert {"params", "params_total", "train_peak_rss_mb", "epoch_s", "policy_step_ms", "net_step_ms"} <= set(r)
        assert 0 < r["params"] < r["params_total"] and r["train_peak_rss_mb"] > 50
        assert r["epoch_s"]["median"] > 0 and r["epoch_s"]["epochs"] == 2
        assert 0 < r["policy_step_ms"]["median"] <= r["policy_step_ms"]["p90"]
    assert b["bc_rnn"]["params"] != b["act"]["params"]
    assert "| act |" in by_policy_markdown(b)


@pytest.mark.slow
def test_checkpoint_selection_works_for_another_policy(cli):
    """``train.select`` goes through the same actor interface: BC-RNN's checkpoints run closed loop on the
    validation seeds and the best one is ``best.pt`` (loadable with weights_only=True)."""
    from egg_agent.policy.model import load_policy_checkpoint

    r = cli(*TRAIN, "env.n_particles=12", "env.time_limit_steps=20", "policy=bc_rnn", "policy.bc_rnn.epochs=2",
            "policy.bc_rnn.hidden_size=32", "train.select.every=1", "train.select.trials=1", "train.select.workers=1")
    assert r.returncode == 0, r.stderr[-3000:]
    sel = r.summary["selection"]
    assert sel["curve"]["epoch"] == [1.0, 2.0] and sel["chosen"]["checkpoint"].endswith("best.pt")
    ck = torch.load(sel["chosen"]["checkpoint"], weights_only=True)
    _, model, _, _ = load_policy_checkpoint(ck, image_input="image")
    assert model.policy_name == "bc_rnn"


@pytest.mark.slow
def test_dagger_works_for_another_policy(cli):
    """``train.dagger`` with ACT: a round of its rollouts relabelled by the synced expert, then ACT trains on
    demos + the round with its own loss."""
    r = cli(*TRAIN, "env.n_particles=12", "env.time_limit_steps=20", "policy=act", "policy.act.epochs=1",
            "policy.act.hidden_dim=32", "policy.act.dim_feedforward=64", "train.stages=[cae,features,mtrnn,dagger]",
            "train.dagger.rounds=1", "train.dagger.trials=1", "train.dagger.epochs=2", "train.dagger.workers=1")
    assert r.returncode == 0, r.stderr[-3000:]
    s = r.summary
    assert s["epochs"] == {"cae": 1, "act": 1, "dagger": 2} and s["dagger"]["beta"] == [0.5]
    assert (r.run_dir / "dagger" / "round_0" / "meta.json").is_file()
    assert set(s["final_loss"]["dagger"]) == {"total", "l1", "kl"}


@pytest.mark.parametrize("override", ["+train.modality_dropout={torque:0.5}", "train.val_fraction=0.2",
                                      "train.weight_decay=0.01", "+train.loss_weights={motor:2.0}"])
def test_mtrnn_only_training_options_are_a_one_line_error_with_another_policy(cli, override):
    r = cli("train", "+experiment=smoke", "policy=act", override)
    key = override.lstrip("+").split("=")[0]
    assert r.returncode == 2 and r.stderr.strip().count("\n") == 0 and key in r.stderr, r.stderr[-500:]

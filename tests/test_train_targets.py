"""``train.motor_target``: what the MTRNN learns to predict as the next motor values (the command sent at
step t, or the measured angles at t+1), on a real dataset on disk."""

from __future__ import annotations

import pytest
import torch

from egg_agent.data import EggDataset, EpisodeWriter  # noqa: E402
from egg_agent.policy.io import io_layout  # noqa: E402
from egg_agent.policy.model import build_model  # noqa: E402
from egg_agent.training.trainer import Trainer, make_model_config  # noqa: E402
from tests.fixtures.data_fixtures import make_episode  # noqa: E402
from tests.helpers import compose_train  # noqa: E402


@pytest.fixture(scope="module")
def ds(tmp_path_factory):
    root = tmp_path_factory.mktemp("targets") / "d"
    w = EpisodeWriter(root, image_size=None)
    for i, T in enumerate((9, 6)):
        w.append(make_episode(T, seed=i, image_size=None, features=True), {"key": str(i)})
    return EggDataset(root)


def _sequences(ds, tmp_path, target):
    cfg = compose_train("+experiment=smoke", f"train.motor_target={target}")
    model_cfg = make_model_config(cfg, ds)
    norm = ds.fit_normalizer(cfg.data.norm)
    trainer = Trainer(cfg, tmp_path, ds, build_model(model_cfg), model_cfg, norm, torch.Generator(), None)
    (_, a, b), = [m for m in io_layout(model_cfg) if m[0] == "motor"]
    return trainer.io_sequences(ds), norm, (a, b)


def test_motor_target_is_the_command(ds, tmp_path):
    (T, target, mask), norm, (a, b) = _sequences(ds, tmp_path, "action")
    assert mask.sum(1).tolist() == [9, 6]
    for i, n in enumerate((9, 6)):
        ep = ds.load_episode(i)
        # inputs: the measured angles; targets at t+1: the command sent at t (same normalisation)
        assert torch.allclose(T[i, :n, a:b], norm.normalize("motor", ep["observation", "joint_angle"]), atol=1e-6)
        assert torch.allclose(target[i, 1:n, a:b], norm.normalize("motor", ep["action"][:-1]), atol=1e-6)
    other = torch.ones(T.shape[-1], dtype=torch.bool)
    other[a:b] = False
    assert torch.equal(target[..., other], T[..., other])  # every other modality: T[t+1] as it is
    assert not torch.allclose(target[:, 1:, a:b], T[:, 1:, a:b])


def test_motor_target_joint_angle_is_eq11_literally(ds, tmp_path):
    (T, target, _), _, _ = _sequences(ds, tmp_path, "joint_angle")
    assert torch.equal(target, T)


@pytest.mark.parametrize("mode", ["keep", "clip"])
def test_out_of_range_clip_clamps_the_training_sequences(ds, tmp_path, mode):
    """data.out_of_range=clip: sequences normalised with another set's ranges (a DAgger round's, read with
    the demos') are clamped to the target interval, inputs and motor targets alike; keep leaves them."""
    from egg_agent.data.normalize import DEFAULT_RANGES, Normalizer

    cfg = compose_train("+experiment=smoke", f"data.out_of_range={mode}")
    model_cfg = make_model_config(cfg, ds)
    ep = ds.load_episode(1)  # the "demos": episode 1's min-max; episode 0 then lies partly outside
    keys = {"motor": ("observation", "joint_angle"), "torque": ("observation", "joint_torque"),
            "tactile": ("observation", "tactile")}
    norm = Normalizer({m: (ep[k].amin(0), ep[k].amax(0)) for m, k in keys.items()}, DEFAULT_RANGES)
    trainer = Trainer(cfg, tmp_path, ds, build_model(model_cfg), model_cfg, norm, torch.Generator(), None)
    T, target, mask = trainer.io_sequences(ds)
    bound = {m: max(abs(x) for x in DEFAULT_RANGES[m]) for m in keys}
    for m, a, b in io_layout(model_cfg):
        if m in keys:
            worst = max(float(T[0, :9, a:b].abs().max()), float(target[0, 1:9, a:b].abs().max()))
            assert (worst <= bound[m] + 1e-6) == (mode == "clip"), (m, worst)


def test_end_hold_extends_every_demo_with_its_last_step(ds, tmp_path, monkeypatch):
    """train.end_hold_steps=3: the sequences the policy stage trains on are the demos' own, each followed by
    3 valid steps that repeat its last input and target; the next-step error's sequences are left as read."""
    cfg = compose_train("+experiment=smoke", "train.end_hold_steps=3", "train.mtrnn_epochs=2")
    model_cfg = make_model_config(cfg, ds)
    norm = ds.fit_normalizer(cfg.data.norm)
    trainer = Trainer(cfg, tmp_path, ds, build_model(model_cfg), model_cfg, norm, torch.Generator(), None)
    T0, target0, mask0 = trainer.io_sequences(ds)
    T, target, mask = trainer.demo_sequences()
    assert mask0.sum(1).tolist() == [9, 6] and mask.sum(1).tolist() == [12, 9] and T.shape[1] == 12
    for i, n in enumerate((9, 6)):
        assert torch.equal(T[i, :n], T0[i, :n]) and torch.equal(target[i, :n], target0[i, :n])
        for t in range(n, n + 3):
            assert torch.equal(T[i, t], T0[i, n - 1]) and torch.equal(target[i, t], target0[i, n - 1])
        assert not mask[i, n + 3:].any()
    seen = {}
    monkeypatch.setattr(Trainer, "fit_mtrnn", lambda self, stage, T, target, mask, *a, **k: seen.update(mask=mask))
    trainer.done.append("features")
    trainer.stage_mtrnn()
    assert seen["mask"].sum(1).tolist() == [12, 9]  # what the MTRNN stage fits
    assert trainer.io_sequences(ds)[2].sum(1).tolist() == [9, 6]  # next_step_mse reads io_sequences


def test_end_hold_reaches_the_bc_rnn_stage(ds, tmp_path, monkeypatch):
    """train.end_hold_steps with policy=bc_rnn (bc_rnn_exit_hold_cpu): the sequences BC-RNN's training windows
    are cut from are the held ones, each demo's last input repeated over the held steps."""
    from egg_agent.policy.bc_rnn import BCRNNPolicy
    from egg_agent.policy.config import policy_config_from_dict

    cfg = compose_train("+experiment=smoke", "policy=bc_rnn", "train.end_hold_steps=3", "policy.bc_rnn.epochs=1",
                        "policy.bc_rnn.hidden_size=8")
    model_cfg = make_model_config(cfg, ds)
    norm = ds.fit_normalizer(cfg.data.norm)
    model = build_model(model_cfg, policy_config_from_dict(cfg.policy))
    trainer = Trainer(cfg, tmp_path, ds, model, model_cfg, norm, torch.Generator(), None)
    T0 = trainer.io_sequences(ds)[0]
    seen = {}
    original = BCRNNPolicy.training_data

    def spy(self, T, target, mask):
        seen.update(T=T, mask=mask)
        return original(self, T, target, mask)

    monkeypatch.setattr(BCRNNPolicy, "training_data", spy)
    trainer.done.append("features")
    trainer.stage_mtrnn()
    assert seen["mask"].sum(1).tolist() == [12, 9]
    for i, n in enumerate((9, 6)):
        assert all(torch.equal(seen["T"][i, t], T0[i, n - 1]) for t in range(n, n + 3))


def test_bad_end_hold_steps_is_a_config_error():
    from egg_agent.config import validate
    from egg_agent.errors import ConfigError

    with pytest.raises(ConfigError, match=r"train\.end_hold_steps"):
        validate(compose_train("+experiment=smoke", "train.end_hold_steps=-1"))

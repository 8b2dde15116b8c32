"""Gate variants (``model.attention_kind``, egg_agent/policy/attention.py) and masked-modality training
(``train.modality_dropout``): output ranges, gradients against finite differences, the fused path routing
and the config errors (issue 20)."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from egg_agent.errors import ConfigError
from egg_agent.policy.attention import ATTENTION_KINDS, ModalityAttention
from egg_agent.policy.config import ModelConfig, MTRNNConfig, validate
from egg_agent.policy.io import DROPPED_VALUE, drop_modalities, io_layout
from egg_agent.policy.loss import mtrnn_loss
from egg_agent.policy.mtrnn import MTRNNCell, plain_sequence

CFG = ModelConfig(modalities=["torque", "tactile", "motor"], mtrnn=MTRNNConfig(cf_size=5, cs_size=3))
LAYOUT = io_layout(CFG)  # torque 0:7, tactile 7:11, motor 11:18
D = 18


def _att(kind, seed=0, dtype=torch.float32):
    torch.manual_seed(seed)
    a = ModalityAttention(D, 5, kind=kind, groups=[(lo, hi) for _, lo, hi in LAYOUT]).to(dtype)
    with torch.no_grad():
        for p in a.parameters():
            p.normal_(0.0, 2.0)  # large weights: the gates leave their uniform point
    return a


@pytest.mark.parametrize("kind", ATTENTION_KINDS)
def test_gate_ranges(kind):
    a = _att(kind)
    x, q = torch.randn(64, D) * 3, torch.randn(64, 5)
    A = a(x, q).detach()
    assert A.shape == (64, D) and torch.isfinite(A).all()
    if kind == "paper":  # Eq. 4: sigmoid of a softmax
        assert A.min() > 0.5 and A.max() < torch.sigmoid(torch.tensor(1.0))
    elif kind == "scaled_softmax":  # D * softmax: mean 1 over the IO dims, boosts and suppresses
        torch.testing.assert_close(A.mean(-1), torch.ones(64))
        assert A.max() > 1.5 and A.min() < 0.5
    elif kind == "sigmoid":  # independent gates in (0, 1)
        assert A.min() >= 0 and A.max() <= 1 and A.max() - A.min() > 0.5  # (0, 1) up to float32 saturation
    else:  # one value per modality, M * softmax over the M = 3 modalities
        for _, lo, hi in LAYOUT:
            assert torch.equal(A[:, lo:hi], A[:, lo:lo + 1].expand(-1, hi - lo))
        per_mod = torch.stack([A[:, lo] for _, lo, _ in LAYOUT], -1)
        torch.testing.assert_close(per_mod.mean(-1), torch.ones(64))
        assert per_mod.max() > 1.5 and per_mod.min() < 0.5 and A.max() <= 3  # (0, M) up to float32 saturation


@pytest.mark.parametrize("kind", ATTENTION_KINDS)
def test_gate_gradients_match_finite_differences(kind):
    """The readable cell's autograd gradients of each kind against finite differences (float64)."""
    a = _att(kind, dtype=torch.float64)
    x = torch.randn(4, D, dtype=torch.float64, requires_grad=True)
    q = torch.randn(4, 5, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda x, q, w, b: torch.func.functional_call(a, {"linear.weight": w, "linear.bias": b}, (x, q)),
                                    (x, q, a.linear.weight.detach().clone().requires_grad_(),
                                     a.linear.bias.detach().clone().requires_grad_()), fast_mode=True)


@pytest.mark.parametrize("kind", ATTENTION_KINDS)
def test_fast_impl_routes_variants_to_the_readable_cell(kind):
    """``impl="fast"`` gives the readable cell's loss and gradients for every kind (the fused kernels
    run only Eq. 4); the fused entry point refuses a variant instead of computing the wrong gate."""
    from egg_agent.policy.fast.bptt import fast_sequence, fused_supported

    cfg = dataclasses.replace(CFG, attention_kind=kind)
    torch.manual_seed(1)
    cell = MTRNNCell.from_config(LAYOUT, cfg)
    T = torch.rand(3, 12, D) * 1.8 - 0.9
    grads = {}
    for impl in ("fast", "plain"):
        cell.zero_grad()
        loss, _ = mtrnn_loss(cell, T, impl=impl)
        loss.backward()
        grads[impl] = (loss.detach(), [p.grad.clone() for p in cell.parameters()])
    torch.testing.assert_close(grads["fast"][0], grads["plain"][0], rtol=1e-5, atol=1e-6)
    for gf, gp in zip(grads["fast"][1], grads["plain"][1]):
        torch.testing.assert_close(gf, gp, rtol=1e-4, atol=1e-6)
    assert fused_supported(cell) == (kind == "paper")
    if kind != "paper":
        with pytest.raises(ValueError, match="attention_kind"):
            fast_sequence(cell, T)
    else:
        torch.testing.assert_close(fast_sequence(cell, T), plain_sequence(cell, T), rtol=1e-5, atol=1e-6)


def test_attention_kind_config_errors():
    validate(dataclasses.replace(CFG, attention_kind="sigmoid"))
    with pytest.raises(ConfigError, match=r"^model.attention_kind: expected one of \['paper', 'scaled_softmax', "):
        validate(dataclasses.replace(CFG, attention_kind="softmax"))
    with pytest.raises(ConfigError, match=r"^model.attention_kind: expected 'paper' with attention: false"):
        validate(dataclasses.replace(CFG, attention=False, attention_kind="modality"))
    validate(dataclasses.replace(CFG, attention=False, fixed_attention=0.5037))  # the default kind is fine


def test_modality_dropout_masks_whole_modalities_per_sequence():
    x = torch.rand(400, 6, D) + 0.5  # no zeros in the data
    g = torch.Generator().manual_seed(0)
    y, keep = drop_modalities(x, LAYOUT, {"torque": 0.5, "tactile": 1.0}, g)
    assert torch.equal(x, x.clone()) and not torch.equal(x, y)  # a new tensor
    assert keep.shape == (400, 3) and not keep[:, 1].any() and keep[:, 2].all()
    assert 0.4 < (~keep[:, 0]).float().mean() < 0.6
    for b in range(400):
        for j, (_, lo, hi) in enumerate(LAYOUT):
            block = y[b, :, lo:hi]
            if keep[b, j]:
                assert torch.equal(block, x[b, :, lo:hi])
            else:  # every step of the sequence, the value the `zero` fault writes
                assert torch.all(block == DROPPED_VALUE)
    again, keep2 = drop_modalities(x, LAYOUT, {"torque": 0.5, "tactile": 1.0}, torch.Generator().manual_seed(0))
    assert torch.equal(again, y) and torch.equal(keep, keep2)  # seeded
    same, k = drop_modalities(x, LAYOUT, {}, g)
    assert same is x and k.all()


def test_modality_dropout_config_errors(tmp_path):
    from hydra import compose, initialize_config_dir

    from egg_agent.cli import conf_dir
    from egg_agent.config import register
    from egg_agent.config import validate as validate_all

    register()
    with initialize_config_dir(config_dir=str(conf_dir()), version_base="1.3"):
        ok = compose(config_name="config", overrides=["+train.modality_dropout={torque:0.3,image_whole:1.0}"])
        validate_all(ok)
        for bad, msg in (("{torque:1.5}", r"^train.modality_dropout.torque: expected a probability in \[0, 1\], got 1.5"),
                         ("{force:0.5}", r"^train.modality_dropout: expected keys from \['image_whole'")):
            cfg = compose(config_name="config", overrides=[f"+train.modality_dropout={bad}"])
            with pytest.raises(ConfigError, match=msg):
                validate_all(cfg)
        cfg = compose(config_name="config", overrides=["+train.modality_dropout={tactile:0.5}", "model.modalities=[torque,motor]"])
        with pytest.raises(ConfigError, match=r"^train.modality_dropout.tactile: expected a modality of the model"):
            validate_all(cfg)


def test_modality_dropout_trains_the_same_on_the_fused_path():
    """Masked-modality training is an input transform: the fused kernels (Eq. 4's gate) give the readable
    cell's loss and gradients on dropped inputs."""
    torch.manual_seed(2)
    cell = MTRNNCell.from_config(LAYOUT, CFG)
    T = torch.rand(4, 10, D) * 1.8 - 0.9
    x, keep = drop_modalities(T, LAYOUT, {"torque": 0.5, "tactile": 0.5}, torch.Generator().manual_seed(3))
    assert not keep.all()
    res = {}
    for impl in ("fast", "plain"):
        cell.zero_grad()
        loss, _ = mtrnn_loss(cell, T, impl=impl, inputs=x)
        loss.backward()
        res[impl] = (loss.detach(), [p.grad.clone() for p in cell.parameters()])
    torch.testing.assert_close(res["fast"][0], res["plain"][0], rtol=1e-5, atol=1e-6)
    for gf, gp in zip(res["fast"][1], res["plain"][1]):
        torch.testing.assert_close(gf, gp, rtol=1e-4, atol=1e-6)


def test_a_gate_variant_is_a_row_of_its_own():
    """Tables label a run trained with a non-paper gate <name>@attention(<kind>), unless its name says it."""
    from egg_agent.policy.registry import policy_label

    assert policy_label("quickstart", "mtrnn", "paper") == "quickstart"
    assert policy_label("quickstart", "mtrnn", None) == "quickstart"
    assert policy_label("quickstart", "mtrnn", "sigmoid") == "quickstart@attention(sigmoid)"
    assert policy_label("best-sigmoid", "mtrnn", "sigmoid") == "best-sigmoid"
    assert policy_label("paper_cpu", "act", "modality") == "paper_cpu@policy(act)@attention(modality)"

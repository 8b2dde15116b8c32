"""Training maths: Eq. 11 loss with padding masks; the fast BPTT equals the plain per-step reference
(losses and gradients), with and without attention / biases."""

import pytest
import torch

from egg_agent.policy.config import FeedbackConfig, ModelConfig, MTRNNConfig
from egg_agent.policy.io import io_layout
from egg_agent.policy.loss import mtrnn_loss, mtrnn_predict
from egg_agent.policy.mtrnn import MTRNNCell


@pytest.fixture(autouse=True)
def _one_thread(one_torch_thread):
    """The fused kernel and the plain reference are compared at one torch thread."""


def _cell(attention=True, bias=True, modalities=None, seed=0, fixed=1.0):
    torch.manual_seed(seed)
    cfg = ModelConfig(mtrnn=MTRNNConfig(cf_size=10, cs_size=4, bias=bias), attention=attention,
                      feedback=FeedbackConfig(motor=0.9, torque=0.2, tactile=0.5, image=0.6), fixed_attention=fixed)
    if modalities:
        cfg.modalities = modalities
    return MTRNNCell(io_layout(cfg), cfg.mtrnn, cfg.feedback, attention=attention, fixed_attention=fixed)


def _grads(cell, T, mask, impl):
    cell.zero_grad()
    loss, per = mtrnn_loss(cell, T, mask, impl)
    loss.backward()
    return loss.detach(), per, {n: p.grad.clone() for n, p in cell.named_parameters()}


@pytest.mark.parametrize("backend", ["default", "torch"])
@pytest.mark.parametrize("attention,bias,fixed", [(True, True, 1.0), (False, True, 1.0), (True, False, 1.0),
                                                  (False, True, 0.5037)])
def test_fast_equals_plain(attention, bias, fixed, backend, monkeypatch):
    """``fixed`` < 1: the constant-gate ablation (A = fixed), which the fast path runs as scaled W_CfIO."""
    if backend == "torch":
        monkeypatch.setenv("EGG_AGENT_MTRNN_KERNEL", "python")
    cell = _cell(attention, bias, fixed=fixed)
    T = torch.rand(5, 40, cell.io_dim) * 1.8 - 0.9
    mask = torch.ones(5, 40, dtype=torch.bool)
    mask[1, 25:] = mask[3, 10:] = False
    lp, pp, gp = _grads(cell, T, mask, "plain")
    lf, pf, gf = _grads(cell, T, mask, "fast")
    assert abs(lp - lf) <= 1e-5
    for k in pp:
        assert abs(pp[k] - pf[k]) <= 1e-5, k
    for n in gp:
        torch.testing.assert_close(gf[n], gp[n], atol=1e-5, rtol=1e-4, msg=n)


def test_loss_is_eq11_over_valid_steps():
    cell = _cell(modalities=["torque", "tactile", "motor"])
    T = torch.rand(3, 9, 18)
    mask = torch.ones(3, 9, dtype=torch.bool)
    mask[2, 6:] = False
    loss, per = mtrnn_loss(cell, T, mask, "plain")
    with torch.no_grad():
        y = mtrnn_predict(cell, T, "plain")
    errs = [((y[b, t - 1] - T[b, t]) ** 2) for b in range(3) for t in range(1, 9) if mask[b, t]]
    e = torch.stack(errs)
    torch.testing.assert_close(loss.detach(), e.mean())
    torch.testing.assert_close(per["motor"], e[:, 11:].mean())
    torch.testing.assert_close(per["tactile"], e[:, 7:11].mean())
    assert "image" not in per
    # padding content does not matter
    T2 = T.clone()
    T2[2, 6:] = 5.0
    torch.testing.assert_close(mtrnn_loss(cell, T2, mask, "fast")[0].detach(), loss.detach(), atol=1e-6, rtol=0)


def test_loss_inputs_apart_from_targets():
    """``inputs`` (e.g. noisy T) drive the model, ``t_seq`` stays the target of Eq. 11."""
    cell = _cell(modalities=["torque", "tactile", "motor"])
    T = torch.rand(2, 7, 18)
    noisy = T + 0.1 * torch.randn(T.shape, generator=torch.Generator().manual_seed(0))
    same = mtrnn_loss(cell, T, None, "fast", inputs=T)[0].detach()
    torch.testing.assert_close(same, mtrnn_loss(cell, T, None, "fast")[0].detach())
    loss = mtrnn_loss(cell, T, None, "fast", inputs=noisy)[0].detach()
    with torch.no_grad():
        y = mtrnn_predict(cell, noisy, "plain")
    torch.testing.assert_close(loss, ((y[:, :-1] - T[:, 1:]) ** 2).mean(), atol=1e-6, rtol=1e-5)
    assert abs(float(loss - same)) > 1e-6


def test_image_group_in_per_modality():
    cell = _cell()
    _, per = mtrnn_loss(cell, torch.rand(2, 6, 68), None, "fast")
    assert set(per) == {"total", "image_whole", "image_trimmed", "image", "torque", "tactile", "motor"}
    torch.testing.assert_close(per["image"], (per["image_whole"] * 20 + per["image_trimmed"] * 30) / 50)


def test_loss_weights_scale_the_modalities_errors():
    """``train.loss_weights``: all-1 weights give Eq. 11's loss; weight 0 on the images takes their error
    out of the gradient (the reported errors stay unweighted)."""
    cell = _cell()
    torch.manual_seed(1)
    T = torch.rand(2, 6, cell.io_dim) * 1.6 - 0.8
    plain, per = mtrnn_loss(cell, T, None, "plain")
    ones, per1 = mtrnn_loss(cell, T, None, "plain", weights=torch.ones(cell.io_dim))
    torch.testing.assert_close(ones, plain)
    w = torch.ones(cell.io_dim)
    images = [(a, b) for m, a, b in cell.layout if m.startswith("image_")]
    for a, b in images:
        w[a:b] = 0.0
    loss, per0 = mtrnn_loss(cell, T, None, "plain", weights=w)
    assert torch.equal(per0["total"], per["total"])  # reported unweighted
    others = sum(per[m] * (b - a) for m, a, b in cell.layout if not m.startswith("image_")) / cell.io_dim
    torch.testing.assert_close(loss, others)
    fast, _ = mtrnn_loss(cell, T, None, "fast", weights=w)
    torch.testing.assert_close(fast, loss)


def test_step_weights_weigh_each_prediction_by_its_step():
    """``train.phase_weights``' per-step weights: all 1 give Eq. 11's loss; the loss is the weighted mean of
    the prediction errors, a step of weight 0 leaves it unchanged whatever its target; with dim weights too."""
    cell = _cell()
    torch.manual_seed(2)
    T = torch.rand(2, 7, cell.io_dim) * 1.6 - 0.8
    mask = torch.ones(2, 7, dtype=torch.bool)
    mask[1, 5:] = False
    plain, per = mtrnn_loss(cell, T, mask, "plain")
    ones, per1 = mtrnn_loss(cell, T, mask, "plain", step_weights=torch.ones(2, 7))
    torch.testing.assert_close(ones, plain)
    assert torch.equal(per1["total"], per["total"])
    w = torch.tensor([[1.0, 3.0, 0.0, 1.0, 2.0, 1.0, 9.0], [0.5, 1.0, 1.0, 4.0, 1.0, 7.0, 7.0]])
    loss, _ = mtrnn_loss(cell, T, mask, "plain", step_weights=w)
    with torch.no_grad():
        from egg_agent.policy.mtrnn import plain_sequence

        y = plain_sequence(cell, T)
    e = (y[:, :-1] - T[:, 1:]).pow(2).mean(-1)  # the error of the prediction made at step t-1, per step
    valid = (mask[:, 1:] & mask[:, :-1]).float()
    ww = w[:, :-1] * valid
    torch.testing.assert_close(loss, (e * ww).sum() / ww.sum())
    T2 = T.clone()
    T2[0, 3] += 0.5  # the target of the prediction made at step 2, whose weight is 0
    moved, _ = mtrnn_loss(cell, T2, mask, "plain", step_weights=w, inputs=T)
    torch.testing.assert_close(moved, loss)
    dims = torch.rand(cell.io_dim)
    both, _ = mtrnn_loss(cell, T, mask, "fast", step_weights=w, weights=dims)
    torch.testing.assert_close(both, ((y[:, :-1] - T[:, 1:]).pow(2) * dims).mean(-1).mul(ww).sum() / ww.sum())

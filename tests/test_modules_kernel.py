"""The optional C kernel of the fast MTRNN BPTT: it builds where a C compiler exists, agrees with the
torch fallback, and the fallback is used when the kernel is disabled."""

import shutil

import pytest
import torch

from egg_agent.policy.config import ModelConfig, MTRNNConfig
from egg_agent.policy.fast import bptt as mtrnn_fast
from egg_agent.policy.fast import ckernel as mtrnn_ckernel
from egg_agent.policy.io import io_layout
from egg_agent.policy.loss import mtrnn_loss
from egg_agent.policy.mtrnn import MTRNNCell


@pytest.fixture(autouse=True)
def _one_thread(one_torch_thread):
    """The fused kernel and the plain reference are compared at one torch thread."""


def _run(cell, T, mask):
    cell.zero_grad()
    loss, _ = mtrnn_loss(cell, T, mask, "fast")
    loss.backward()
    return loss.detach(), {n: p.grad.clone() for n, p in cell.named_parameters()}


@pytest.mark.skipif(not any(shutil.which(c) for c in ("cc", "gcc", "clang")), reason="no C compiler")
def test_kernel_builds_and_matches_torch_fallback(monkeypatch):
    assert mtrnn_fast.backend_name() == "c", mtrnn_ckernel.error()
    torch.manual_seed(0)
    cfg = ModelConfig(mtrnn=MTRNNConfig(cf_size=9, cs_size=3))
    cell = MTRNNCell(io_layout(cfg), cfg.mtrnn, cfg.feedback)
    T = torch.rand(19, 30, 68) * 1.8 - 0.9  # 19 rows: one full lane block and a partial one
    mask = torch.ones(19, 30, dtype=torch.bool)
    mask[3, 20:] = False
    lc, gc = _run(cell, T, mask)
    monkeypatch.setenv("EGG_AGENT_MTRNN_KERNEL", "python")
    assert mtrnn_fast.backend_name() == "torch"
    lt, gt = _run(cell, T, mask)
    assert abs(lc - lt) < 1e-6
    for n in gc:
        torch.testing.assert_close(gc[n], gt[n], atol=1e-5, rtol=1e-4, msg=n)


def test_input_gradient_matches_plain():
    torch.manual_seed(1)
    cfg = ModelConfig(modalities=["tactile", "motor"], mtrnn=MTRNNConfig(cf_size=5, cs_size=2))
    cell = MTRNNCell(io_layout(cfg), cfg.mtrnn, cfg.feedback)
    grads = {}
    data = torch.rand(3, 12, 11) * 1.8 - 0.9
    for impl in ("plain", "fast"):
        T = data.clone().requires_grad_()
        loss, _ = mtrnn_loss(cell, T, None, impl)
        loss.backward()
        grads[impl] = T.grad
    torch.testing.assert_close(grads["fast"], grads["plain"], atol=1e-6, rtol=1e-4)


@pytest.mark.skipif(not any(shutil.which(c) for c in ("cc", "gcc", "clang")), reason="no C compiler")
def test_kernel_reads_non_contiguous_inputs_and_targets():
    """Views (inputs and targets sliced from one tensor, as the trainer batches them) give exactly what
    their contiguous copies give: the kernel must not read a freed temporary copy."""
    assert mtrnn_fast.backend_name() == "c", mtrnn_ckernel.error()
    torch.manual_seed(0)
    cfg = ModelConfig(mtrnn=MTRNNConfig(cf_size=9, cs_size=3))
    cell = MTRNNCell(io_layout(cfg), cfg.mtrnn, cfg.feedback)
    both = torch.rand(19, 30, 136) * 1.8 - 0.9
    x, t = both[..., :68], both[..., 68:]
    assert not x.is_contiguous()
    mask = torch.ones(19, 30, dtype=torch.bool)
    results = []
    for _ in range(3):
        torch.rand(19, 30, 68)  # churn the allocator between calls
        cell.zero_grad()
        loss, _ = mtrnn_loss(cell, t, mask, "fast", inputs=x)
        loss.backward()
        results.append((loss.detach(), {n: p.grad.clone() for n, p in cell.named_parameters()}))
    cell.zero_grad()
    ref, _ = mtrnn_loss(cell, t.contiguous(), mask, "fast", inputs=x.contiguous())
    ref.backward()
    for loss, grads in results:
        assert torch.equal(loss, ref.detach())
        for n, p in cell.named_parameters():
            assert torch.equal(grads[n], p.grad), n


def _kernel_grads(lib, cell, T, g, threads):
    """Forward + backward straight through the kernel ``lib`` (any lane width)."""
    att = cell.attention.enabled
    params = [cell.attention.linear.weight, cell.attention.linear.bias, cell.cf_io.weight, cell.cf_io.bias,
              cell.cf_cf.weight, cell.cf_cf.bias, cell.cf_cs.weight, cell.cf_cs.bias, cell.cs_cf.weight,
              cell.cs_cf.bias, cell.cs_cs.weight, cell.cs_cs.bias, cell.io_cf.weight, cell.io_cf.bias]
    cf, cs = cell.cf_cf.weight.shape[0], cell.cs_cs.weight.shape[0]
    w = {k: v.detach() for k, v in mtrnn_fast._weights([p.detach() for p in params], T.shape[-1], cf, cs,
                                                        torch.float32, "cpu").items()}
    pw = mtrnn_ckernel.pack_weights(w, att)
    rates = (1 - 1 / cell.tau_cf, 1 / cell.tau_cf, 1 - 1 / cell.tau_cs, 1 / cell.tau_cs)
    alpha = cell.alpha.detach()
    y, blk = mtrnn_ckernel.forward(lib, T, alpha, *rates, pw, cf, cs, att, threads=threads)
    out = mtrnn_ckernel.backward(lib, g, alpha, *rates, pw, blk, cf, cs, att, want_gx=True, threads=threads)
    return y, out


@pytest.mark.skipif(not any(shutil.which(c) for c in ("cc", "gcc", "clang")), reason="no C compiler")
@pytest.mark.parametrize("lanes", [4, 8, 16])
def test_every_lane_width_matches_the_torch_fallback_and_ignores_threads(lanes, monkeypatch):
    """The kernel at 4, 8 and 16 lanes (SSE/NEON, AVX2, AVX-512 widths) computes the torch fallback's outputs
    and gradients, and 1 or 3 threads over its blocks give bitwise the same results (per-block accumulators)."""
    lib = mtrnn_ckernel.build(["-DLB=%d" % lanes])
    assert lib.lanes == lanes and f"-DLB={lanes}" in lib.build["flags"]
    torch.manual_seed(0)
    cfg = ModelConfig(mtrnn=MTRNNConfig(cf_size=9, cs_size=3))
    cell = MTRNNCell(io_layout(cfg), cfg.mtrnn, cfg.feedback)
    T = torch.rand(37, 25, 68) * 1.8 - 0.9  # several blocks at every width, the last one partial
    g = torch.randn(37, 25, 68)
    y1, o1 = _kernel_grads(lib, cell, T, g, threads=1)
    y3, o3 = _kernel_grads(lib, cell, T, g, threads=3)
    assert torch.equal(y1, y3)
    for k in o1:
        assert torch.equal(o1[k], o3[k]), k
    # the torch fallback on the same weights
    cell.zero_grad()
    Tg = T.clone().requires_grad_()
    monkeypatch.setenv("EGG_AGENT_MTRNN_KERNEL", "python")
    yt = mtrnn_fast.fast_sequence(cell, Tg)
    (yt * g).sum().backward()
    torch.testing.assert_close(y1, yt.detach(), atol=1e-6, rtol=1e-5)
    torch.testing.assert_close(o1["wio"], cell.io_cf.weight.grad, atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(o1["wa"], cell.attention.linear.weight.grad, atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(o1["wcf"][:, :68], cell.cf_io.weight.grad, atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(o1["wcs"][:, 9:], cell.cs_cs.weight.grad, atol=1e-4, rtol=1e-4)

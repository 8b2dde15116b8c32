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

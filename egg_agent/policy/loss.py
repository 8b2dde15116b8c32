"""Training loss of the MTRNN (paper, Eq. 11): E = sum_t (y_IO[t-1] - T[t])^2, by BPTT.

y_IO[t-1] (the prediction made at step t-1, :mod:`egg_agent.policy.mtrnn`) is compared with T[t] at
every step t >= 1 where both t-1 and t are valid (``mask``, padding excluded). We report the *mean*
over the valid elements instead of the sum (a constant factor: the same minimiser, and learning rates
independent of the sequence length and batch size), in total and per modality (+ "image" for both views).
"""

from __future__ import annotations

import torch

from egg_agent.policy.io import modality_means
from egg_agent.policy.mtrnn import MTRNN, MTRNNCell, plain_sequence


def _cell(mtrnn) -> MTRNNCell:
    if isinstance(mtrnn, MTRNNCell):
        return mtrnn
    if isinstance(mtrnn, MTRNN):
        return mtrnn.cell
    cell = getattr(mtrnn, "mtrnn", None)  # EggModel
    if cell is not None:
        return _cell(cell)
    raise TypeError(f"expected an MTRNN / MTRNNCell / EggModel, got {type(mtrnn).__name__}")


def mtrnn_predict(mtrnn, t_seq: torch.Tensor, impl: str = "fast") -> torch.Tensor:
    """y_IO [B, T, D] over T [B, T, D], each sequence starting at an episode start (zero state).

    ``impl="fast"`` uses the fused kernels where they implement the cell (:func:`~egg_agent.policy.fast.bptt.
    fused_supported`: the paper's gate or a constant A) and the readable cell otherwise (the gate variants
    of ``model.attention_kind``): the same outputs and autograd gradients either way, never a kernel's
    wrong ones."""
    cell = _cell(mtrnn)
    if impl == "fast":
        from egg_agent.policy.fast.bptt import fast_sequence, fused_supported

        if fused_supported(cell):
            return fast_sequence(cell, t_seq)
        return plain_sequence(cell, t_seq)
    if impl == "plain":
        return plain_sequence(cell, t_seq)
    raise ValueError(f"impl: expected 'fast' or 'plain', got {impl!r}")


def mtrnn_loss(mtrnn, t_seq: torch.Tensor, mask: torch.Tensor | None = None, impl: str = "fast",
               inputs: torch.Tensor | None = None, weights: torch.Tensor | None = None,
               step_weights: torch.Tensor | None = None):
    """Eq. 11 over a batch of sequences.

    Args:
        mtrnn: the :class:`~egg_agent.policy.mtrnn.MTRNN` module (or its cell, or an EggModel).
        t_seq: T [B, T, D] (normalised, layout :func:`~egg_agent.policy.io.io_layout`).
        mask: bool [B, T], True on valid (non-padding) steps; None = all valid.
        impl: "fast" (:mod:`~egg_agent.policy.fast.bptt`) or "plain" (per-step reference).
        inputs: what the model reads as T[t] when it differs from the target ``t_seq`` (e.g. ``t_seq``
            plus training noise, ``train.input_noise``); None = ``t_seq``.
        weights: per-IO-dimension weights [D] of the squared errors (``train.loss_weights``; eipl weighs
            image features 0.1 against joints 1.0); the loss is then sum_d w_d SSE_d / (n D). None = Eq. 11
            (all 1). The reported per-modality errors stay unweighted.
        step_weights: per-step weights [B, T] of the predictions (``train.phase_weights``): the error of
            y_IO[t-1] against T[t] is weighted by ``step_weights[:, t-1]``, and the loss is the weighted mean
            sum_t w_t sum_d w_d e^2 / (sum_t w_t D) over valid steps. None = all 1.

    Returns:
        ``(loss, per_modality)``: the differentiable mean squared error over valid elements, and a dict of
        detached 0-d tensors ``{"total", <modality>..., "image"?}``.
    """
    cell = _cell(mtrnn)
    valid = None
    if mask is not None:
        mask = mask.reshape(t_seq.shape[:2]).to(torch.bool)
        valid = mask[:, 1:] & mask[:, :-1]
        n_valid = valid.sum()
        if bool(valid.all()):
            valid = None
    if valid is None:
        n_valid = (t_seq.shape[1] - 1) * t_seq.shape[0]
    y = mtrnn_predict(cell, t_seq if inputs is None else inputs, impl)
    if step_weights is not None:  # plain autograd: one pass gives the weighted loss and the reported errors
        keep = torch.ones(y.shape[0], y.shape[1] - 1, dtype=y.dtype) if valid is None else valid.to(y.dtype)
        e2 = (y[:, :-1] - t_seq[:, 1:]).pow(2) * keep.unsqueeze(-1)
        per = modality_means(e2.detach().reshape(-1, e2.shape[-1]).sum(0), n_valid, cell.layout)
        w = step_weights.reshape(t_seq.shape[:2])[:, :-1].to(y.dtype) * keep
        if weights is not None:
            e2 = e2 * weights.to(y.dtype)
        return (e2.sum(-1) * w).sum() / (w.sum().clamp_min(1e-12) * y.shape[-1]), {k: v.detach() for k, v in per.items()}
    per_dim = _NextStepSSE.apply(y, t_seq, valid)
    per = modality_means(per_dim, n_valid, cell.layout)
    loss = per["total"]
    if weights is not None:
        n = torch.as_tensor(n_valid, dtype=per_dim.dtype).clamp_min(1.0)
        loss = (per_dim * weights.to(per_dim.dtype)).sum() / (n * per_dim.shape[-1])
    return loss, {k: v.detach() for k, v in per.items()}


class _NextStepSSE(torch.autograd.Function):
    """Per-IO-dimension sum over valid steps of (y_IO[t-1] - T[t])^2 (Eq. 11), with a one-pass backward."""

    @staticmethod
    def forward(ctx, y, t_seq, valid):
        diff = y[:, :-1] - t_seq[:, 1:]
        if valid is not None:
            diff.mul_(valid.unsqueeze(-1).to(diff.dtype))
        ctx.save_for_backward(diff)
        ctx.y_shape = y.shape
        return diff.reshape(-1, diff.shape[-1]).pow(2).sum(0)

    @staticmethod
    def backward(ctx, g):
        (diff,) = ctx.saved_tensors
        gy = diff.new_empty(ctx.y_shape)
        gy[:, -1].zero_()
        torch.mul(diff, 2.0 * g, out=gy[:, :-1])
        return gy, None, None

"""Inference-time weight compression for the deployed policy (``ModelConfig.inference_weights``).

At batch 1 a policy step is a matrix-vector product per layer, so its cost is the bytes of weights it
streams: the two CAE encoder FC layers (32*(S/8)^2 x 1000, 8,192 x 1,000 at 128x128) are ~65 MB of
fp32 and dominate. For deployment they are replaced by compressed copies; training and checkpoints
stay fp32 (nothing here touches a model's own parameters).

Modes (:data:`egg_agent.policy.config.INFERENCE_WEIGHTS`):

- ``"int8"`` (default): weight-only int8, symmetric per output channel: W ~= s[:, None] * Q with
  Q = round(W / s) in [-127, 127], s = max_k |W[n, k]| / 127 (fp32). The product runs in
  ``torch.ops.aten._weight_int8pack_mm`` (bf16 activations, int8 weights, bf16 output) with unit
  scales, and the per-channel scale and the bias are applied in fp32 afterwards (keeps the scales
  exact). 4x fewer bytes than fp32; measured on this project's CPU (torch 2.13, AVX-512/AMX): 0.8 ms
  per 8,192 x 1,000 layer vs 2-9 ms in fp32, max output error ~0.002-0.008 for outputs of magnitude
  0.4-1.25 (the int8 rounding of W; bf16 rounding adds ~10 %).
  Alternatives measured and not used: ``torch.ao`` dynamic quantization (fbgemm ``linear_dynamic``,
  0.5 ms) also quantizes the activations (error ~0.010-0.016 on the same layer) and relies on the
  quantized-tensor API that torch 2.13 marks deprecated; int8pack with fp32 or fp16 activations
  takes a slow path (20-40 ms).
- ``"bf16"``: bf16 weights and activations, fp32 bias/output (2x fewer bytes; on this CPU the bf16
  GEMV is not faster than fp32 -- kept for other machines).
- ``"fp32"``: unchanged weights (the reference).

Only ``nn.Linear`` layers with at least ``min_numel`` weight elements are compressed
(``ModelConfig.inference_min_numel``); the MTRNN matrices and the 1,000 x MID FC are tiny and stay fp32.
"""

from __future__ import annotations

import copy

import torch
from torch import nn

#: Largest magnitude of the symmetric int8 code (-127..127; -128 unused so that the grid is symmetric).
INT8_QMAX = 127
#: ``_weight_int8pack_mm`` (torch 2.13 CPU) returns garbage or crashes unless the reduction size K is a
#: multiple of 16 (probed: K = 1000, 1016, 8200 fail at some M, N; 16, 48, 96, 1008, 8192 pass); K is
#: zero-padded to a multiple of this (8,192 needs no padding).
INT8_K_MULTIPLE = 32


def _int8_kernel_works() -> bool:
    try:
        a = torch.ones(1, 32, dtype=torch.bfloat16)
        w = torch.ones(8, 32, dtype=torch.int8)
        y = torch.ops.aten._weight_int8pack_mm(a, w, torch.ones(8, dtype=torch.bfloat16))
        return bool(torch.allclose(y.float(), torch.full((1, 8), 32.0)))
    except (RuntimeError, AttributeError, NotImplementedError):  # pragma: no cover - build without the op
        return False


_INT8_KERNEL: bool | None = None


def int8_kernel_available() -> bool:
    """Whether ``aten._weight_int8pack_mm`` runs on this build (else :class:`Int8Linear` dequantizes)."""
    global _INT8_KERNEL
    if _INT8_KERNEL is None:
        _INT8_KERNEL = _int8_kernel_works()
    return _INT8_KERNEL


def quantize_int8_per_channel(weight: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``(Q int8 [N, K], s fp32 [N])`` with ``weight ~= s[:, None] * Q`` (symmetric, per output row)."""
    w = weight.detach().to(torch.float32)
    s = w.abs().amax(dim=1) / INT8_QMAX
    s = torch.where(s > 0, s, torch.ones_like(s))  # all-zero rows: any scale, Q = 0
    q = torch.round(w / s[:, None]).clamp_(-INT8_QMAX, INT8_QMAX).to(torch.int8)
    return q.contiguous(), s.contiguous()


class Int8Linear(nn.Module):
    """Weight-only int8 ``nn.Linear`` for inference (see the module docstring). Buffers are
    non-persistent: they are derived from the fp32 layer and never checkpointed."""

    def __init__(self, linear: nn.Linear):
        super().__init__()
        self.in_features, self.out_features = linear.in_features, linear.out_features
        q, s = quantize_int8_per_channel(linear.weight)
        self.k_padded = -(-self.in_features // INT8_K_MULTIPLE) * INT8_K_MULTIPLE
        if self.k_padded != self.in_features:  # zero columns: the padded inputs contribute nothing
            q = torch.nn.functional.pad(q, (0, self.k_padded - self.in_features)).contiguous()
        self.register_buffer("qweight", q, persistent=False)
        self.register_buffer("scale", s, persistent=False)
        self.register_buffer("_unit", torch.ones(self.out_features, dtype=torch.bfloat16), persistent=False)
        bias = None if linear.bias is None else linear.bias.detach().to(torch.float32).clone()
        self.register_buffer("bias", bias, persistent=False)
        self._kernel = int8_kernel_available()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        lead = x.shape[:-1]
        x2 = x.reshape(-1, self.in_features)
        if self.k_padded != self.in_features:
            x2 = torch.nn.functional.pad(x2, (0, self.k_padded - self.in_features))
        if self._kernel:
            xb = x2.to(torch.bfloat16).contiguous()
            y = torch.ops.aten._weight_int8pack_mm(xb, self.qweight, self._unit).to(torch.float32)
            y = y.mul_(self.scale)
        else:  # pragma: no cover - fallback where the kernel is missing (same maths, fp32, slower)
            y = torch.nn.functional.linear(x2.to(torch.float32), self.qweight.to(torch.float32)) * self.scale
        if self.bias is not None:
            y = y.add_(self.bias)
        return y.reshape(*lead, self.out_features).to(x.dtype if x.is_floating_point() else torch.float32)

    def extra_repr(self) -> str:
        return f"in_features={self.in_features}, out_features={self.out_features}, int8 per-channel"


class BF16Linear(nn.Module):
    """bf16-weight ``nn.Linear`` for inference (bf16 activations, fp32 bias and output)."""

    def __init__(self, linear: nn.Linear):
        super().__init__()
        self.in_features, self.out_features = linear.in_features, linear.out_features
        self.register_buffer("weight", linear.weight.detach().to(torch.bfloat16).contiguous(), persistent=False)
        bias = None if linear.bias is None else linear.bias.detach().to(torch.float32).clone()
        self.register_buffer("bias", bias, persistent=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = torch.nn.functional.linear(x.to(torch.bfloat16), self.weight).to(torch.float32)
        return y if self.bias is None else y.add_(self.bias)


def quantize_linear(linear: nn.Linear, mode: str, min_numel: int = 0) -> nn.Module:
    """The inference replacement of ``linear`` for ``mode`` ("fp32" / small layers: ``linear`` itself)."""
    from egg_agent.policy.config import INFERENCE_WEIGHTS

    if mode not in INFERENCE_WEIGHTS:
        raise ValueError(f"inference_weights: expected one of {INFERENCE_WEIGHTS}, got {mode!r}")
    if mode == "fp32" or linear.weight.numel() < int(min_numel):
        return linear
    return Int8Linear(linear) if mode == "int8" else BF16Linear(linear)


def quantize_for_inference(module: nn.Module, mode: str, min_numel: int = 0) -> nn.Module:
    """A copy of ``module`` for inference whose ``nn.Linear`` layers with >= ``min_numel`` weights are
    compressed per ``mode``. The copy shares every other tensor with ``module`` (no copies) and
    ``module`` itself is left untouched (so it can keep training / be checkpointed in fp32)."""
    memo = {id(t): t for t in [*module.parameters(), *module.buffers()]}
    out = copy.deepcopy(module, memo)
    if isinstance(out, nn.Linear):
        return quantize_linear(out, mode, min_numel)
    for sub in list(out.modules()):
        for child_name, child in list(sub.named_children()):
            if isinstance(child, nn.Linear):
                setattr(sub, child_name, quantize_linear(child, mode, min_numel))
    return out


def weights_bytes(module: nn.Module) -> int:
    """Bytes of the distinct tensors (parameters and buffers) ``module`` holds -- what one batch-1 step
    streams when the module is a deployed policy."""
    seen: set[tuple[int, int]] = set()
    total = 0
    for t in [*module.parameters(), *module.buffers()]:
        if t is None or t.device.type == "meta":
            continue
        key = (t.data_ptr(), t.numel())
        if key in seen:
            continue
        seen.add(key)
        total += t.numel() * t.element_size()
    return total

"""Sensor-modality attention (paper, Eqs. 2-4) and its variants (``model.attention_kind``, issue 20).

The IO input x_IO[t] is the "key" and the "value"; the previous fast-context output x_Cf[t] = y_Cf[t-1]
(the paper's x_Cf[t-1] in Eq. 2 -- the Cf value of the previous step) is the "query":

    u_A[t] = W_A [x_IO[t], x_Cf]                 (Eq. 2, one linear map on the concatenation)
    y_A[t] = tanh(u_A[t])                         (Eq. 3)
    A[t]   = sigmoid(softmax(y_A[t]))             (Eq. 4, softmax over all IO dimensions)

A[t] has one weight per IO dimension and multiplies x_IO[t] on its way into Cf (Eq. 7). With
``enabled=False`` (the ``no_attention`` ablation) W_A does not exist and A is the constant ``fixed``:
1 in the paper's ablation. Eq. 4 keeps A in (0.5, sigmoid(1)) and, over D dimensions, near its mean
sigmoid(1/D) (0.504 at D = 68), so ``fixed=0.504`` keeps the gate's scale and removes only its
modulation (``model.fixed_attention``).

Variants (:data:`ATTENTION_KINDS`; not in the paper, each replaces Eq. 4 / Eqs. 3-4, Eq. 2 stays):

* ``paper``          A = sigmoid(softmax(tanh(u_A)))       (Eq. 4; range (0.5, 0.731))
* ``scaled_softmax`` A = D * softmax(tanh(u_A))            (mean 1 over the D IO dims, so a dimension can be
                                                            boosted (up to D) and suppressed (towards 0))
* ``sigmoid``        A = sigmoid(u_A)                      (independent gates in (0, 1), no softmax, no tanh)
* ``modality``       a = M * softmax_m(u_A), u_A = W_A [x_IO, x_Cf] with M outputs (one per modality in
                     T[t]); A = a_m on every dim of modality m (Ichiwara et al., ICRA 2024: one weight per
                     modality; mean 1 over the M modalities, range (0, M)). The softmax is over modalities.
"""

from __future__ import annotations

import torch
from torch import nn

#: values of ``model.attention_kind``
ATTENTION_KINDS = ("paper", "scaled_softmax", "sigmoid", "modality")


class ModalityAttention(nn.Module):
    """A[t] of Eqs. 2-4 (``kind="paper"``) or a variant (module docstring). ``groups``: the (start, stop) IO
    dims of each modality in T[t] (needed by ``kind="modality"``)."""

    def __init__(self, io_dim: int, cf_size: int, enabled: bool = True, bias: bool = True, fixed: float = 1.0,
                 kind: str = "paper", groups: list[tuple[int, int]] | None = None):
        super().__init__()
        if kind not in ATTENTION_KINDS:
            raise ValueError(f"attention kind: expected one of {list(ATTENTION_KINDS)}, got {kind!r}")
        self.io_dim, self.cf_size, self.enabled, self.kind = io_dim, cf_size, enabled, kind
        self.fixed = float(fixed)  # A when disabled
        groups = [(0, io_dim)] if not groups else [(int(a), int(b)) for a, b in groups]
        if kind == "modality" and (groups[0][0] != 0 or groups[-1][1] != io_dim):
            raise ValueError(f"attention kind 'modality': groups {groups} do not cover the {io_dim} IO dims")
        # widths of the modalities (broadcast of the per-modality gate; plain ints, not a buffer, so a model
        # built on the meta device and loaded with assign=True has them)
        self.group_sizes = [b - a for a, b in groups]
        self.n_groups = len(groups)
        out = self.n_groups if kind == "modality" else io_dim
        # W_A of Eq. 2 over [x_IO, x_Cf]; absent in the ablation.
        self.linear = nn.Linear(io_dim + cf_size, out, bias=bias) if enabled else None

    def forward(self, x_io: torch.Tensor, x_cf: torch.Tensor) -> torch.Tensor:
        """A[t] for x_IO [..., D] and the query x_Cf = y_Cf[t-1] [..., Cf]; returns [..., D]."""
        if not self.enabled:
            return torch.full_like(x_io, self.fixed)
        u_a = self.linear(torch.cat([x_io, x_cf], -1))  # Eq. 2
        if self.kind == "paper":
            return torch.sigmoid(torch.softmax(torch.tanh(u_a), -1))  # Eqs. 3-4
        if self.kind == "scaled_softmax":
            return self.io_dim * torch.softmax(torch.tanh(u_a), -1)
        if self.kind == "sigmoid":
            return torch.sigmoid(u_a)
        per_modality = self.n_groups * torch.softmax(u_a, -1)  # "modality": [..., M]
        sizes = torch.tensor(self.group_sizes, device=per_modality.device)
        return torch.repeat_interleave(per_modality, sizes, dim=-1, output_size=self.io_dim)

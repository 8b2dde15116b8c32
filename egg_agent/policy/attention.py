"""Sensor-modality attention (paper, Eqs. 2-4).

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
"""

from __future__ import annotations

import torch
from torch import nn


class ModalityAttention(nn.Module):
    def __init__(self, io_dim: int, cf_size: int, enabled: bool = True, bias: bool = True, fixed: float = 1.0):
        super().__init__()
        self.io_dim, self.cf_size, self.enabled = io_dim, cf_size, enabled
        self.fixed = float(fixed)  # A when disabled
        # W_A of Eq. 2 over [x_IO, x_Cf]; absent in the ablation.
        self.linear = nn.Linear(io_dim + cf_size, io_dim, bias=bias) if enabled else None

    def forward(self, x_io: torch.Tensor, x_cf: torch.Tensor) -> torch.Tensor:
        """A[t] for x_IO [..., D] and the query x_Cf = y_Cf[t-1] [..., Cf]; returns [..., D]."""
        if not self.enabled:
            return torch.full_like(x_io, self.fixed)
        y_a = torch.tanh(self.linear(torch.cat([x_io, x_cf], -1)))  # Eqs. 2-3
        return torch.sigmoid(torch.softmax(y_a, -1))  # Eq. 4

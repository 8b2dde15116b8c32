"""Multiple-timescale RNN with sensor-modality attention (paper, Eqs. 5-10, Table II).

Notation: T[t] is the data (Eq. 5), u the internal values, y = tanh(u) the outputs (Eq. 9), and
x_i[t+1] the inputs of the next step (Eq. 10). One step t of :class:`MTRNNCell`:

    x_IO[t] = alpha * y_IO[t-1] + (1 - alpha) * T[t]       (Eq. 10, alpha per modality;
                                                            x_IO = T[t] at the first step / is_init)
    x_Cf[t] = y_Cf[t-1],  x_Cs[t] = y_Cs[t-1]              (Eq. 10)
    A[t]    = sigmoid(softmax(tanh(W_A [x_IO[t], x_Cf[t]])))   (Eqs. 2-4, query = y_Cf[t-1]; or a variant,
                                                               model.attention_kind, policy/attention.py)
    u_Cf[t] = (1 - 1/tau_f) u_Cf[t-1] + 1/tau_f (W_CfIO (A[t] * x_IO[t]) + W_CfCs x_Cs[t] + W_CfCf x_Cf[t])  (Eq. 7)
    u_Cs[t] = (1 - 1/tau_s) u_Cs[t-1] + 1/tau_s (W_CsCf x_Cf[t] + W_CsCs x_Cs[t])                          (Eq. 8)
    y_Cf[t] = tanh(u_Cf[t]),  y_Cs[t] = tanh(u_Cs[t])       (Eq. 9)
    y_IO[t] = tanh(W_IOCf y_Cf[t])                          (Eqs. 6, 9)

Interpretation of Eq. 6: read literally (u_IO[t] = W_IOCf x_Cf[t] with x_Cf[t] = y_Cf[t-1]) the
prediction y_IO[t] would not depend on T[t] at all. Like the reference MTRNN implementations (e.g. the
EIPL MTRNNCell), we compute y_IO[t] from the *updated* fast context y_Cf[t], so y_IO[t] is the
prediction of T[t+1] made after seeing T[t] -- which is what the loss of Eq. 11 trains. The attention
query is the previous-step Cf output y_Cf[t-1] (the paper's x_Cf[t-1] "value of Cf in the previous step").
Every linear map has a bias when ``MTRNNConfig.bias`` (as in the reference implementations).

The recurrent state lives in the tensordict (:data:`STATE_KEYS`: u_Cf[t-1], u_Cs[t-1], y_IO[t-1]),
is zeroed where ``is_init`` is set, and :meth:`MTRNN.make_tensordict_primer` registers it with the env.
Step mode (default) runs one step on any batch shape; sequence mode (``with
torchrl.modules.set_recurrent_mode(True)``) runs over [..., T] (time = last batch dim), reloading the
stored state at t=0 and at every ``is_init`` step (zeroed there, as in step mode), so slices that start
mid-episode are correct and both modes give identical outputs.
"""

from __future__ import annotations

import sys

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn

from egg_agent.policy.attention import ModalityAttention
from egg_agent.policy.config import FeedbackConfig, ModelConfig, MTRNNConfig
from egg_agent.policy.io import IO_KEY, Layout, feedback_vector, io_dim

#: Recurrent state carried in the tensordict (values at the previous step).
STATE_KEYS = {
    "u_cf": ("mtrnn", "state", "u_cf"),
    "u_cs": ("mtrnn", "state", "u_cs"),
    "y_io": ("mtrnn", "state", "y_io"),
}
#: Per-step outputs: y_IO[t] (prediction of T[t+1]), A[t], y_Cf[t], y_Cs[t], u_Cs[t] (the paper's PCA).
OUT_KEYS = {
    "y_io": ("mtrnn", "y_io"),
    "attention": ("mtrnn", "attention"),
    "cf": ("mtrnn", "cf"),
    "cs": ("mtrnn", "cs"),
    "u_cs": ("mtrnn", "u_cs"),
}


class MTRNNCell(nn.Module):
    """One MTRNN step (Eqs. 2-10), one ``nn.Linear`` per weight matrix of the paper.

    This is also the "plain" per-step reference implementation: :func:`plain_sequence` loops over it
    with eager autograd; :mod:`egg_agent.policy.fast.bptt` computes the same thing faster.
    """

    @classmethod
    def from_config(cls, layout: Layout, cfg: ModelConfig) -> MTRNNCell:
        """The cell a model config describes (sizes, feedback rates, the gate or its constant)."""
        return cls(layout, cfg.mtrnn, cfg.feedback, attention=cfg.attention, fixed_attention=cfg.fixed_attention,
                   attention_kind=getattr(cfg, "attention_kind", "paper"))

    def __init__(self, layout: Layout, mtrnn: MTRNNConfig, feedback: FeedbackConfig, attention: bool = True,
                 fixed_attention: float = 1.0, attention_kind: str = "paper"):
        super().__init__()
        self.layout = [tuple(x) for x in layout]
        d, cf, cs, bias = io_dim(layout), int(mtrnn.cf_size), int(mtrnn.cs_size), bool(mtrnn.bias)
        self.io_dim, self.cf_size, self.cs_size = d, cf, cs
        self.tau_cf, self.tau_cs = float(mtrnn.tau_cf), float(mtrnn.tau_cs)
        self.register_buffer("alpha", feedback_vector(layout, feedback))  # Eq. 10, per IO dim
        # W_A (Eq. 2); without attention A is the constant fixed_attention
        self.attention = ModalityAttention(d, cf, enabled=attention, bias=bias, fixed=fixed_attention, kind=attention_kind,
                                           groups=[(a, b) for _, a, b in self.layout])
        self.cf_io = nn.Linear(d, cf, bias=bias)  # W_CfIO
        self.cf_cf = nn.Linear(cf, cf, bias=bias)  # W_CfCf
        self.cf_cs = nn.Linear(cs, cf, bias=bias)  # W_CfCs
        self.cs_cf = nn.Linear(cf, cs, bias=bias)  # W_CsCf
        self.cs_cs = nn.Linear(cs, cs, bias=bias)  # W_CsCs
        self.io_cf = nn.Linear(cf, d, bias=bias)  # W_IOCf

    def zero_state(self, batch_shape, device=None, dtype=torch.float32):
        z = lambda n: torch.zeros(*batch_shape, n, device=device, dtype=dtype)  # noqa: E731
        return z(self.cf_size), z(self.cs_size), z(self.io_dim)

    def forward(self, t_in, u_cf, u_cs, y_io, first=None):
        """One step. ``t_in`` = T[t] [..., D]; state = (u_Cf[t-1], u_Cs[t-1], y_IO[t-1]).

        ``first`` (bool [..., 1] or None): where True, x_IO[t] = T[t] (no feedback at an episode start).
        Returns a dict with y_io, attention, cf, cs, u_cf, u_cs, x_io (all step-t values).
        """
        alpha = self.alpha.to(t_in.dtype)
        if first is not None:
            alpha = alpha * (~first).to(t_in.dtype)
        x_io = alpha * y_io + (1.0 - alpha) * t_in  # Eq. 10 (IO)
        x_cf, x_cs = torch.tanh(u_cf), torch.tanh(u_cs)  # Eq. 10 (Cf, Cs): x[t] = y[t-1]
        a = self.attention(x_io, x_cf)  # Eqs. 2-4
        u_cf_new = (1.0 - 1.0 / self.tau_cf) * u_cf + (1.0 / self.tau_cf) * (
            self.cf_io(a * x_io) + self.cf_cs(x_cs) + self.cf_cf(x_cf)
        )  # Eq. 7
        u_cs_new = (1.0 - 1.0 / self.tau_cs) * u_cs + (1.0 / self.tau_cs) * (self.cs_cf(x_cf) + self.cs_cs(x_cs))  # Eq. 8
        y_cf, y_cs = torch.tanh(u_cf_new), torch.tanh(u_cs_new)  # Eq. 9
        y_io_new = torch.tanh(self.io_cf(y_cf))  # Eqs. 6, 9 (from the updated Cf, see module doc)
        return {"y_io": y_io_new, "attention": a, "cf": y_cf, "cs": y_cs, "u_cf": u_cf_new, "u_cs": u_cs_new, "x_io": x_io}


def plain_sequence(cell: MTRNNCell, t_seq: torch.Tensor) -> torch.Tensor:
    """Reference BPTT forward over T [B, T, D] from a zero state (t=0 is an episode start): y_IO [B, T, D]."""
    b, steps, _ = t_seq.shape
    u_cf, u_cs, y_io = cell.zero_state((b,), t_seq.device, t_seq.dtype)
    first = torch.ones(b, 1, dtype=torch.bool, device=t_seq.device)
    ys = []
    for t in range(steps):
        out = cell(t_seq[:, t], u_cf, u_cs, y_io, first if t == 0 else None)
        u_cf, u_cs, y_io = out["u_cf"], out["u_cs"], out["y_io"]
        ys.append(y_io)
    return torch.stack(ys, 1)


def _recurrent_mode_default(default: bool | None) -> bool:
    """torchrl's ``set_recurrent_mode`` state if torchrl is loaded (nobody can have set it otherwise, so
    a deployed policy does not need to import torchrl), else ``default``."""
    rnn = sys.modules.get("torchrl.modules.tensordict_module.rnn")
    rm = rnn.recurrent_mode() if rnn is not None else None
    return bool(default) if rm is None else bool(rm)


class MTRNN(TensorDictModuleBase):
    """TensorDict wrapper of :class:`MTRNNCell` (step and sequence mode, state in the tensordict).

    in_keys: ``[("mtrnn","input"), "is_init", *STATE_KEYS]``;
    out_keys: ``[*OUT_KEYS, ("next", *STATE_KEYS)]``.
    """

    def __init__(self, cell: MTRNNCell, in_key=IO_KEY, default_recurrent_mode: bool | None = None):
        super().__init__()
        self.cell = cell
        self.in_key = in_key
        self.state_keys = dict(STATE_KEYS)
        self.in_keys = [in_key, "is_init", *self.state_keys.values()]
        self.out_keys = [*OUT_KEYS.values(), *[("next", *k) for k in self.state_keys.values()]]
        self._default_recurrent_mode = default_recurrent_mode

    @property
    def layout(self) -> Layout:
        return self.cell.layout

    @property
    def recurrent_mode(self) -> bool:
        return _recurrent_mode_default(self._default_recurrent_mode)

    def set_recurrent_mode(self, mode: bool = True):  # pragma: no cover - same contract as LSTMModule
        raise RuntimeError("use `with torchrl.modules.set_recurrent_mode(True):` instead")

    def make_tensordict_primer(self):
        """A ``TensorDictPrimer`` for the state keys (zeros at reset), to append to the env."""
        from torchrl.data import Unbounded
        from torchrl.envs.transforms import TensorDictPrimer

        c = self.cell
        sizes = {"u_cf": c.cf_size, "u_cs": c.cs_size, "y_io": c.io_dim}
        return TensorDictPrimer(
            {key: Unbounded(shape=(sizes[name],)) for name, key in self.state_keys.items()}, expand_specs=True
        )

    def _read_state(self, td: TensorDictBase, batch_shape, device, dtype):
        zeros = self.cell.zero_state(batch_shape, device, dtype)
        missing = False
        vals = []
        for (_, key), z in zip(self.state_keys.items(), zeros):
            v = td.get(key, None)
            if v is None:
                missing, v = True, z
            vals.append(v.to(dtype))
        return vals, missing

    def _is_init(self, td: TensorDictBase, batch_shape, device, state_missing: bool):
        is_init = td.get("is_init", None)
        if is_init is None:
            return torch.full((*batch_shape, 1), state_missing, dtype=torch.bool, device=device)
        return is_init.reshape(*batch_shape, 1).to(torch.bool)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if self.recurrent_mode:
            return self._forward_sequence(tensordict)
        return self._forward_step(tensordict)

    def _write(self, td, outs):
        for name, key in OUT_KEYS.items():
            td.set(key, outs[name])
        for name, key in self.state_keys.items():
            td.set(("next", *key), outs[name])
        return td

    def _forward_step(self, td: TensorDictBase) -> TensorDictBase:
        t_in = td.get(self.in_key)
        bshape = t_in.shape[:-1]
        (u_cf, u_cs, y_io), missing = self._read_state(td, bshape, t_in.device, t_in.dtype)
        init = self._is_init(td, bshape, t_in.device, missing)
        keep = (~init).to(t_in.dtype)
        out = self.cell(t_in, u_cf * keep, u_cs * keep, y_io * keep, init)
        return self._write(td, out)

    def _forward_sequence(self, td: TensorDictBase) -> TensorDictBase:
        if td.ndim == 0:
            raise ValueError("MTRNN in recurrent mode needs a tensordict with a time dim (last batch dim)")
        t_all = td.get(self.in_key)
        shape = t_all.shape[:-1]  # [..., T]
        steps = shape[-1]
        t_seq = t_all.reshape(-1, steps, t_all.shape[-1])
        b = t_seq.shape[0]
        (s_cf, s_cs, s_io), missing = self._read_state(td, shape, t_all.device, t_all.dtype)
        stored = [s.reshape(b, steps, -1) for s in (s_cf, s_cs, s_io)]
        if td.get("is_init", None) is None:  # no markers: only a missing state makes t=0 an episode start
            init = torch.zeros(b, steps, 1, dtype=torch.bool, device=t_all.device)
            init[:, 0] = missing
        else:
            init = td.get("is_init").reshape(b, steps, 1).to(torch.bool)
        outs = {k: [] for k in ("y_io", "attention", "cf", "cs", "u_cf", "u_cs")}
        u_cf = u_cs = y_io = None
        for t in range(steps):
            it = init[:, t]
            if t == 0:
                u_cf, u_cs, y_io = (s[:, 0] for s in stored)
            elif bool(it.any()):  # reload the stored state at episode starts
                u_cf, u_cs, y_io = (torch.where(it, s[:, t], cur) for s, cur in zip(stored, (u_cf, u_cs, y_io)))
            keep = (~it).to(t_seq.dtype)
            out = self.cell(t_seq[:, t], u_cf * keep, u_cs * keep, y_io * keep, it)
            u_cf, u_cs, y_io = out["u_cf"], out["u_cs"], out["y_io"]
            for k in outs:
                outs[k].append(out[k])
        full = {k: torch.stack(v, 1).reshape(*shape, -1) for k, v in outs.items()}
        return self._write(td, full)

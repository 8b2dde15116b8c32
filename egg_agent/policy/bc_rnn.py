"""BC-RNN (Mandlekar et al. 2021, "What Matters in Learning from Offline Human Demonstrations for Robot
Manipulation", robomimic's ``algo/bc.py`` BC_RNN): an alternative policy to the paper's MTRNN
(docs/design.md, "Policies").

An LSTM (torchrl's :class:`~torchrl.modules.LSTMModule`, robomimic's 2 layers x 400 units) reads T[t]
(Eq. 5, the MTRNN's per-step vector, normalised the same way) and a linear head gives the next joint
command (the motor part of the target T[t+1], ``train.motor_target``; normalised units). Training: random
windows of ``seq_len`` steps (robomimic: 10), the state zero at each window's start, loss ``l2`` (MSE) or
``l1`` over the window. robomimic's GMM head is not used: a deterministic head with a plain regression
loss (documented deviation; the other policies here are deterministic too).

Rollouts (:class:`BCRNNActor`): as robomimic's ``rnn_horizon``, the LSTM state is reset to zero every
``seq_len`` steps (steps 0, 10, 20, ... of an episode), so the policy never runs longer than it was
trained; a step counter is carried with the LSTM state in the tensordict.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn

from egg_agent.policy.act import MOTOR_KEY, motor_slice
from egg_agent.policy.config import BCRNNConfig
from egg_agent.policy.io import IO_KEY, Layout, io_dim

#: recurrent state (values before the step): the LSTM's h and c [num_layers, hidden] and the step count
STATE_KEYS = {"lstm_h": ("bc_rnn", "state", "h"), "lstm_c": ("bc_rnn", "state", "c"),
              "lstm_step": ("bc_rnn", "state", "step")}
FEATURE_KEY = ("bc_rnn", "features")


class BCRNNActor(TensorDictModuleBase):
    """One BC-RNN step: the LSTM state zeroed at ``is_init`` and every ``seq_len`` steps."""

    def __init__(self, net: BCRNNPolicy):
        super().__init__()
        self.net = net
        self.in_keys = [IO_KEY, "is_init", *STATE_KEYS.values()]
        self.out_keys = [MOTOR_KEY, *[("next", *k) for k in STATE_KEYS.values()]]

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        obs = td.get(IO_KEY)
        b = obs.shape[:-1]
        L, H = int(self.net.cfg.num_layers), int(self.net.cfg.hidden_size)
        h = td.get(STATE_KEYS["lstm_h"], None)
        c = td.get(STATE_KEYS["lstm_c"], None)
        step = td.get(STATE_KEYS["lstm_step"], None)
        h = obs.new_zeros(*b, L, H) if h is None else h.to(obs.dtype)
        c = obs.new_zeros(*b, L, H) if c is None else c.to(obs.dtype)
        step = obs.new_zeros(*b, 1) if step is None else step.to(obs.dtype)
        init = td.get("is_init", None)
        if init is not None:
            step = step * (~init.reshape(*b, 1).to(torch.bool)).to(obs.dtype)
        reset = torch.remainder(step, int(self.net.cfg.seq_len)) == 0  # [*b, 1]: episode start or every seq_len
        keep = (~reset).to(obs.dtype).unsqueeze(-1)
        sub = TensorDict({IO_KEY: obs, STATE_KEYS["lstm_h"]: h * keep, STATE_KEYS["lstm_c"]: c * keep,
                          "is_init": reset}, batch_size=b)  # LSTMModule zeroes its state at is_init too
        sub = self.net.lstm(sub)
        td.set(MOTOR_KEY, self.net.head(sub.get(FEATURE_KEY)))
        td.set(("next", *STATE_KEYS["lstm_h"]), sub.get(("next", *STATE_KEYS["lstm_h"])))
        td.set(("next", *STATE_KEYS["lstm_c"]), sub.get(("next", *STATE_KEYS["lstm_c"])))
        td.set(("next", *STATE_KEYS["lstm_step"]), step + 1)
        return td


class BCRNNPolicy(nn.Module):
    """The BC-RNN algorithm: ``lstm`` (torchrl's LSTMModule) + ``head`` (the checkpoint's ``bc_rnn.*``),
    its training windows and loss, the step-wise actor and the rollout-regime prediction."""

    name = "bc_rnn"
    state_keys = STATE_KEYS

    def __init__(self, cfg: BCRNNConfig, layout: Layout):
        super().__init__()
        from torchrl.modules import LSTMModule

        self.cfg = cfg
        self.motor = motor_slice(layout)
        self.action_dim = self.motor[1] - self.motor[0]
        self.lstm = LSTMModule(input_size=io_dim(layout), hidden_size=int(cfg.hidden_size),
                               num_layers=int(cfg.num_layers),
                               in_keys=[IO_KEY, STATE_KEYS["lstm_h"], STATE_KEYS["lstm_c"]],
                               out_keys=[FEATURE_KEY, ("next", *STATE_KEYS["lstm_h"]), ("next", *STATE_KEYS["lstm_c"])])
        self.head = nn.Linear(int(cfg.hidden_size), self.action_dim)

    def _sequence(self, x: torch.Tensor) -> torch.Tensor:
        """Motor predictions [B, S, A] over windows x [B, S, D], each from a zero state."""
        from torchrl.modules import set_recurrent_mode

        B, S, _ = x.shape
        is_init = torch.zeros(B, S, 1, dtype=torch.bool)
        is_init[:, 0] = True
        td = TensorDict({IO_KEY: x, "is_init": is_init}, batch_size=[B, S])
        with set_recurrent_mode(True):
            td = self.lstm(td)
        return self.head(td.get(FEATURE_KEY))

    # -- training ---------------------------------------------------------------------------------
    def training_data(self, T: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> dict:
        """The padded sequences and, per episode, the number of steps with a successor (window starts
        are drawn in :meth:`epoch_batches`)."""
        a, b = self.motor
        valid = mask[:, :-1] & mask[:, 1:]
        if int(valid.sum()) == 0:
            raise ValueError("BC-RNN: no episode has two steps")
        return {"T": T[:, :-1], "target": target[:, 1:, a:b], "valid": valid, "n": valid.sum(1)}

    def epoch_batches(self, data: dict, batch_size: int, generator: torch.Generator):
        """One epoch: as many random ``seq_len`` windows as cover the steps once (episodes drawn by
        length), in minibatches of ``batch_size`` windows; a window past an episode's end is masked."""
        S = int(self.cfg.seq_len)
        n = data["n"]
        count = max(1, int(n.sum()) // S)
        ep = torch.multinomial(n.float(), count, replacement=True, generator=generator)
        starts = (torch.rand(count, generator=generator) * (n[ep] - S + 1).clamp_min(1)).long()
        steps = torch.arange(S)
        Tmax = data["T"].shape[1]
        for i in range(0, count, batch_size):
            e, s = ep[i:i + batch_size], starts[i:i + batch_size]
            idx = s[:, None] + steps[None]
            inside = idx < Tmax
            idx = idx.clamp_max(Tmax - 1)
            yield {"obs": data["T"][e[:, None], idx], "target": data["target"][e[:, None], idx],
                   "mask": data["valid"][e[:, None], idx] & inside}

    def make_loss(self):
        """``loss_fn(batch) -> (loss, {"total"})``: the masked mean ``cfg.loss`` over the windows."""
        def loss_fn(batch):
            pred = self._sequence(batch["obs"])
            diff = pred - batch["target"]
            per = diff.pow(2) if self.cfg.loss == "l2" else diff.abs()
            m = batch["mask"].to(pred.dtype).unsqueeze(-1)
            loss = (per * m).sum() / (m.sum() * per.shape[-1]).clamp_min(1.0)
            return loss, {"total": float(loss.detach())}

        return loss_fn

    # -- test time --------------------------------------------------------------------------------
    def state_sizes(self) -> dict[str, list[int]]:
        L, H = int(self.cfg.num_layers), int(self.cfg.hidden_size)
        return {"lstm_h": [L, H], "lstm_c": [L, H], "lstm_step": [1]}

    def actor(self) -> BCRNNActor:
        return BCRNNActor(self)

    @torch.no_grad()
    def predict_motor(self, T: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """The motor command [B, T, A] of the actor at every step (state reset every ``seq_len`` steps)."""
        was = self.training
        self.eval()
        B, L, D = T.shape
        S = int(self.cfg.seq_len)
        n = -(-L // S)
        x = torch.cat([T, T.new_zeros(B, n * S - L, D)], 1).reshape(B * n, S, D)
        out = self._sequence(x).reshape(B, n * S, -1)[:, :L]
        self.train(was)
        return out

"""ACT (Zhao et al. 2023, "Learning Fine-Grained Bimanual Manipulation with Low-Cost Hardware"): action
chunking with transformers, as an alternative policy to the paper's MTRNN (docs/design.md, "Policies").

The network and its loss are torchrl's: :class:`torchrl.modules.models.ACTModel` (a CVAE: a transformer
encoder over [CLS, action chunk, observation] gives the style latent z; a DETR-style decoder with one
learned query per chunk step predicts the chunk from the observation and z; z = 0 at test time) and
:class:`torchrl.objectives.ACTLoss` (L1 reconstruction + ``kl_weight`` x KL(q(z|o,a) || N(0, I))).

Here the observation is T[t] (Eq. 5: the two CAE feature vectors, torque, tactile, joint angles,
normalised as for the MTRNN) and the chunk is the next ``chunk_size`` joint commands, in the normalised
units of T's motor block: the motor part of the targets T[t+1..t+k] (``train.motor_target``, the same
targets the MTRNN is trained on). A chunk running past the episode's end repeats its last command (the
arm holds its final pose), as torchrl's ACTLoss has no padding mask.

Test time (:class:`ACTActor`): ACT's temporal ensembling. Every step a new chunk is predicted; the
action for step t blends every chunk that covers t with the weights w_i = exp(-m i), i = 0 the oldest
prediction (ACT's code: ``exp_weights = exp(-k * arange(n)); exp_weights /= exp_weights.sum()``). The
actor keeps it in constant memory: a chunk made at step s adds w_j a_s[s+j] to ``num[j]`` and w_j to
``den[j]`` with w_j = exp(-m (k-1-j)) (for a target step, the older chunk -- larger j -- weighs more, and
the normalised weights equal ACT's), the action is num[0] / den[0], and both buffers shift by one step.
With ``temporal_ensemble: false`` each chunk is executed open loop and the next one asked for every
``chunk_size`` steps.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictModuleBase
from torch import nn

from egg_agent.policy.config import ACTConfig
from egg_agent.policy.io import IO_KEY, Layout, io_dim

#: recurrent state of the temporal ensembling (values before the step), carried in the tensordict
STATE_KEYS = {"act_num": ("act", "state", "num"), "act_den": ("act", "state", "den")}
#: the policy's normalised motor command (de-normalised to ``"action"`` by the composed policy)
MOTOR_KEY = ("policy", "motor")
CHUNK_KEY = ("act", "chunk")


def motor_slice(layout: Layout) -> tuple[int, int]:
    (a, b), = [(a, b) for m, a, b in layout if m == "motor"]
    return a, b


def ensemble_weights(k: int, m: float) -> torch.Tensor:
    """w_j = exp(-m (k-1-j)), j = 0..k-1: the weight of chunk element j (the step j ahead of the chunk's
    step). Normalised over the chunks covering one step they are ACT's exp(-m i), i = 0 the oldest."""
    return torch.exp(-float(m) * (k - 1 - torch.arange(k, dtype=torch.float32)))


class ACTActor(TensorDictModuleBase):
    """One ACT step with temporal ensembling (module docstring). in_keys: T[t], ``is_init``, the buffers;
    out_keys: the normalised motor command, the predicted chunk, ``("next", buffers)``."""

    def __init__(self, net: ACTPolicy):
        super().__init__()
        self.net = net
        self.in_keys = [IO_KEY, "is_init", *STATE_KEYS.values()]
        self.out_keys = [MOTOR_KEY, CHUNK_KEY, *[("next", *k) for k in STATE_KEYS.values()]]

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        obs = td.get(IO_KEY)
        b = obs.shape[:-1]
        k, A = self.net.cfg.chunk_size, self.net.action_dim
        num = td.get(STATE_KEYS["act_num"], None)
        den = td.get(STATE_KEYS["act_den"], None)
        num = obs.new_zeros(*b, k, A) if num is None else num.to(obs.dtype)
        den = obs.new_zeros(*b, k) if den is None else den.to(obs.dtype)
        init = td.get("is_init", None)
        if init is not None:
            keep = (~init.reshape(*b, 1).to(torch.bool)).to(obs.dtype)
            num, den = num * keep.unsqueeze(-1), den * keep
        chunk, _, _ = self.net.model(obs)  # z = 0: the prior's mean
        w = ensemble_weights(k, self.net.cfg.ensemble_m).to(obs)
        if self.net.cfg.temporal_ensemble:
            add = torch.ones_like(den[..., :1])
        else:  # open loop: a new chunk only when the last one is used up
            add = (den[..., :1] == 0).to(obs.dtype)
        num = num + add.unsqueeze(-1) * w.unsqueeze(-1) * chunk
        den = den + add * w
        td.set(MOTOR_KEY, num[..., 0, :] / den[..., :1])
        td.set(CHUNK_KEY, chunk)
        td.set(("next", *STATE_KEYS["act_num"]), torch.cat([num[..., 1:, :], torch.zeros_like(num[..., :1, :])], -2))
        td.set(("next", *STATE_KEYS["act_den"]), torch.cat([den[..., 1:], torch.zeros_like(den[..., :1])], -1))
        return td


class ACTPolicy(nn.Module):
    """The ACT algorithm: ``model`` (torchrl's ACTModel, the checkpoint's ``act.model.*``), its training
    data and loss (torchrl's ACTLoss), the step-wise actor and the rollout-regime prediction."""

    name = "act"
    state_keys = STATE_KEYS

    def __init__(self, cfg: ACTConfig, layout: Layout):
        super().__init__()
        from torchrl.modules.models import ACTModel

        self.cfg = cfg
        self.motor = motor_slice(layout)
        self.action_dim = self.motor[1] - self.motor[0]
        self.model = ACTModel(obs_dim=io_dim(layout), action_dim=self.action_dim, chunk_size=int(cfg.chunk_size),
                              hidden_dim=int(cfg.hidden_dim), nheads=int(cfg.nheads),
                              num_encoder_layers=int(cfg.num_encoder_layers),
                              num_decoder_layers=int(cfg.num_decoder_layers), latent_dim=int(cfg.latent_dim),
                              dropout=float(cfg.dropout), dim_feedforward=int(cfg.dim_feedforward))

    # -- training ---------------------------------------------------------------------------------
    def training_data(self, T: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> dict:
        """One sample per step t with a successor: ``obs`` T[t] [N, D] and ``chunk`` [N, k, A] = the motor
        targets of steps t+1..t+k (the episode's last one repeated past its end)."""
        a, b = self.motor
        k = int(self.cfg.chunk_size)
        lengths = mask.sum(1)
        obs, chunks = [], []
        for e in range(T.shape[0]):
            n = int(lengths[e])
            if n < 2:
                continue
            t = torch.arange(n - 1)
            idx = (t[:, None] + 1 + torch.arange(k)[None]).clamp_max(n - 1)
            obs.append(T[e, t])
            chunks.append(target[e, idx, a:b])
        if not obs:
            raise ValueError("ACT: no episode has two steps")
        return {"obs": torch.cat(obs), "chunk": torch.cat(chunks)}

    def epoch_batches(self, data: dict, batch_size: int, generator: torch.Generator):
        """One epoch: every sample once, shuffled, in minibatches of ``batch_size``."""
        n = data["obs"].shape[0]
        perm = torch.randperm(n, generator=generator)
        for i in range(0, n, batch_size):
            idx = perm[i:i + batch_size]
            yield {"obs": data["obs"][idx], "chunk": data["chunk"][idx]}

    def make_loss(self):
        """``loss_fn(batch) -> (loss, {"total", "l1", "kl"})`` through torchrl's ACTLoss (shares the
        model's parameters; not part of the checkpoint)."""
        from torchrl.objectives import ACTLoss

        actor = TensorDictModule(self.model, in_keys=["observation", "action_chunk"],
                                 out_keys=["action_pred", "mu", "log_var"])
        loss = ACTLoss(actor, kl_weight=float(self.cfg.kl_weight))

        def loss_fn(batch):
            td = TensorDict({"observation": batch["obs"], ("vla_action", "chunk"): batch["chunk"]},
                            batch_size=[batch["obs"].shape[0]])
            out = loss(td)
            return out["loss_act"], {"total": float(out["loss_act"].detach()),
                                     "l1": float(out["loss_reconstruction"]), "kl": float(out["loss_kl"])}

        return loss_fn

    # -- test time --------------------------------------------------------------------------------
    def state_sizes(self) -> dict[str, list[int]]:
        k = int(self.cfg.chunk_size)
        return {"act_num": [k, self.action_dim], "act_den": [k]}

    def actor(self) -> ACTActor:
        return ACTActor(self)

    @torch.no_grad()
    def predict_motor(self, T: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """The motor command [B, T, A] the actor sends at every step of each sequence (each starting at
        an episode start), computed from all steps' chunks at once."""
        was = self.training
        self.eval()
        B, L, _ = T.shape
        k = int(self.cfg.chunk_size)
        chunks, _, _ = self.model(T)  # [B, L, k, A]
        w = ensemble_weights(k, self.cfg.ensemble_m).to(T)
        out = torch.zeros(B, L, self.action_dim, dtype=T.dtype)
        for t in range(L):
            if self.cfg.temporal_ensemble:
                js = [j for j in range(k) if t - j >= 0]
                ws = w[js]
                out[:, t] = sum(ws[i] * chunks[:, t - j, j] for i, j in enumerate(js)) / ws.sum()
            else:
                out[:, t] = chunks[:, t - t % k, t % k]
        self.train(was)
        return out


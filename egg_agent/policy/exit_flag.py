"""The exit flag (``model.exit_flag``; not in the paper, issue 18; docs/design.md, "The exit flag").

The policy's failures are mostly its exit: it goes home with the egg half done, or stirs a done egg until the
time limit, while a linear probe reads the egg's doneness from the same CAE features (``probe``). The flag
takes the decision out of the per-step joint regression:

- T[t] (Eq. 5) gains one dimension after the motor angles, e[t] in {0, 1}: "the egg is done, go home". Its
  Eq. 10 feedback rate is 0 (the input is the flag given, never the model's own prediction of it).
- Training (:class:`PhaseFlag`): e[t] = 1 from the expert's way home on (``expert_phase`` in return, hold),
  so the MTRNN learns the way home as the consequence of the flag.
- Deployment (:class:`ExitGate`): the exit detector, a logistic regression p[t] = sigmoid(w . f[t] + b) on
  the frame's CAE features f[t] (both views), sets the flag after ``exit_confirm_steps`` consecutive frames
  with p[t] > ``exit_threshold``; set, it stays set for the episode (its count is recurrent state, reset at
  ``is_init`` like the MTRNN's).
- ``model.exit_detector_time``: the detector also reads t, the steps since the episode's start (its own
  count, recurrent state like the latch's): p[t] = sigmoid(w . f[t] + c t + b).
- ``model.exit_deadline``: the flag is set at step t >= the deadline whatever p[t] says, the deadline being the
  latest step at which a demo began its way home (fitted with the detector; the same step count).
- The detector (:func:`fit_exit_detector`) is fitted on the demos' frames *before* their way home: positive
  the last ``train.exit_lead_steps`` of them, negative the earlier ones. The way home itself is left out:
  its frames show the arm leaving the pan, a cue the detector would learn in place of the egg's look and
  that the policy's own frames never show before it has decided.
"""

from __future__ import annotations

import torch
from tensordict.nn import TensorDictModuleBase
from torch import nn

#: where the flag, the detector's probability and the latch's count live in the policy's tensordict
FLAG_KEY = ("exit", "flag")
PROB_KEY = ("exit", "prob")
COUNT_KEY = ("exit", "count")
#: the steps since the episode's start, the detector's time input (``model.exit_detector_time``) and its deadline's
#: clock (``model.exit_deadline``)
STEP_KEY = ("exit", "step")
#: the sim's mean doneness (``eval.scene_measures``), read by the privileged oracle gate only
DONENESS_KEY = ("info", "doneness")
#: the expert's phases (envs.expert.PHASES) in which the flag is set
FLAG_PHASES = ("return", "hold")


def phase_flag(phases: torch.Tensor) -> torch.Tensor:
    """e[t] of the demos: 1.0 where the expert's phase (``expert_phase`` ids, any shape) is return or hold,
    else 0.0; shape ``[..., 1]``."""
    from envs.expert import PHASE_ID

    on = torch.zeros_like(phases, dtype=torch.bool)
    for name in FLAG_PHASES:
        on |= phases == PHASE_ID[name]
    return on.to(torch.float32).unsqueeze(-1)


class PhaseFlag(TensorDictModuleBase):
    """Training: ``"expert_phase"`` -> ``("exit", "flag")`` (:func:`phase_flag`)."""

    def __init__(self):
        super().__init__()
        self.in_keys = ["expert_phase"]
        self.out_keys = [FLAG_KEY]

    def forward(self, td):
        td.set(FLAG_KEY, phase_flag(td.get("expert_phase")))
        return td


class ExitDetector(nn.Module):
    """p[t] = sigmoid(w . f[t] + b), f[t] the CAE features of the views in order, or with ``time``
    sigmoid(w . f[t] + c t + b), t the steps since the episode's start (fitted by :func:`fit_exit_detector` on
    :func:`detector_inputs`; the checkpoint holds ``weight`` [1, F (+1)] and ``bias`` [1]). With ``deadline``
    it also holds ``deadline`` [1], the step from which :class:`ExitGate` sets the flag whatever p says
    (infinite until fitted: the trainer sets it to the demos' latest way-home step)."""

    def __init__(self, n_features: int, time: bool = False, deadline: bool = False):
        super().__init__()
        self.time = bool(time)
        self.linear = nn.Linear(int(n_features) + int(self.time), 1)
        nn.init.zeros_(self.linear.weight)
        nn.init.zeros_(self.linear.bias)
        if deadline:
            self.register_buffer("deadline", torch.full((1,), float("inf")))
        else:
            self.deadline = None

    @property
    def counts_steps(self) -> bool:
        """Whether the gate carries the step count (the time input or the deadline reads it)."""
        return self.time or self.deadline is not None

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``x``: :func:`detector_inputs` [..., F (+1)]."""
        return torch.sigmoid(self.linear(x))


def detector_inputs(features: torch.Tensor, steps: torch.Tensor | None, time: bool) -> torch.Tensor:
    """The detector's input: the features [..., F], with ``time`` the step t [...] appended as one more
    column (float32)."""
    x = features.to(torch.float32)
    if not time:
        return x
    return torch.cat([x, steps.to(torch.float32).reshape(*x.shape[:-1], 1)], -1)


class ExitGate(TensorDictModuleBase):
    """Deployment: the features of ``views`` -> p[t] (``("exit", "prob")``), the count of consecutive frames
    with p > ``threshold`` (state ``("exit", "count")``, capped at ``confirm``: once there it stays) and the
    flag ``("exit", "flag")`` = count >= ``confirm``. A missing state or ``is_init`` starts the count at 0.
    ``oracle`` (a diagnostic, ``eval.exit_oracle``): a frame counts where the sim's mean doneness
    ``("info", "doneness")`` is >= it, in place of p > threshold (p is still written). A detector with
    ``time`` reads the step t from the state ``("exit", "step")`` (0 where missing or at ``is_init``) and
    writes t + 1 to ``("next", "exit", "step")``; so does one with a ``deadline``, whose flag is set (and
    latched) at every step t >= it."""

    def __init__(self, detector: ExitDetector, views: list[str], threshold: float, confirm: int,
                 oracle: float | None = None):
        super().__init__()
        self.detector = detector
        self.views = list(views)
        self.threshold, self.confirm = float(threshold), int(confirm)
        self.oracle = None if oracle is None else float(oracle)
        self.in_keys = [("observation", "feature", v) for v in self.views] + [COUNT_KEY, "is_init"]
        self.out_keys = [PROB_KEY, FLAG_KEY, ("next", *COUNT_KEY)]
        if detector.counts_steps:
            self.in_keys.append(STEP_KEY)
            self.out_keys.append(("next", *STEP_KEY))
        if self.oracle is not None:
            self.in_keys.append(DONENESS_KEY)

    @staticmethod
    def _state(td, key, shape, dtype) -> torch.Tensor:
        """A state entry (0 where missing; reset to 0 where ``is_init``)."""
        v = td.get(key, None)
        v = torch.zeros(shape, dtype=dtype) if v is None else v.to(dtype).reshape(shape)
        init = td.get("is_init", None)
        if init is not None:
            v = v * (~init.reshape(shape).to(torch.bool)).to(dtype)
        return v

    def forward(self, td):
        f = torch.cat([td.get(("observation", "feature", v)).to(torch.float32) for v in self.views], -1)
        shape = (*f.shape[:-1], 1)
        step = self._state(td, STEP_KEY, shape, torch.float32) if self.detector.counts_steps else None
        p = self.detector(detector_inputs(f, step, self.detector.time))
        count = self._state(td, COUNT_KEY, p.shape, p.dtype)
        latched = count >= self.confirm
        if self.oracle is None:
            done = p > self.threshold
        else:
            doneness = td.get(DONENESS_KEY, None)
            if doneness is None:
                raise KeyError(f"exit oracle: no {DONENESS_KEY} in the policy's input (evaluate with eval.scene_measures=true)")
            done = doneness.to(p.dtype).reshape(p.shape) >= self.oracle
        count = torch.where(latched, count, torch.where(done, count + 1.0, torch.zeros_like(count)))
        if self.detector.deadline is not None:  # model.exit_deadline: set (and latched) from the deadline on
            count = torch.where(step >= self.detector.deadline, torch.full_like(count, float(self.confirm)), count)
        td.set(PROB_KEY, p)
        td.set(FLAG_KEY, (count >= self.confirm).to(p.dtype))
        td.set(("next", *COUNT_KEY), count)
        if step is not None:
            td.set(("next", *STEP_KEY), step + 1.0)
        return td


def detector_labels(phases: torch.Tensor, mask: torch.Tensor, lead: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The detector's training frames of padded demos (``phases`` [B, L] ``expert_phase``, ``mask`` [B, L]):
    ``(label, use)``, both [B, L]. ``use``: the valid steps before the demo's way home (all its valid steps
    where it has none); ``label`` 1.0 on the last ``lead`` of them where the demo goes home, else 0.0."""
    flag = phase_flag(phases)[..., 0].bool() & mask
    L = phases.shape[1]
    steps = torch.arange(L).expand_as(phases)
    start = torch.where(flag.any(1), flag.float().argmax(1), torch.full((phases.shape[0],), L))  # first flag step
    use = mask & (steps < start[:, None])
    label = (use & (steps >= (start[:, None] - int(lead))) & flag.any(1)[:, None]).to(torch.float32)
    return label, use


def rollout_exit_frames(arrays: dict, views, rule: str = "doneness", doneness: float = 0.99, time: bool = False):
    """``train.exit_relabel``'s frames of one closed-loop episode (``evaluate``'s arrays with the scene
    measures): the detector's inputs [n, F (+1)] (the ``views``' CAE features concatenated, with ``time`` the
    step t of each frame appended: :func:`detector_inputs`) of the frames before the flag is set
    (``input[:, -1]``; after it, the way home) and their labels [n]: done where the egg's mean doneness >=
    ``doneness`` (``rule="doneness"``) or where no raw particle is left in the pan (``rule="no_raw"``)."""
    import numpy as np

    from egg_agent.config import EXIT_RELABEL_RULES

    if rule not in EXIT_RELABEL_RULES:
        raise ValueError(f"rule: expected one of {list(EXIT_RELABEL_RULES)}, got {rule!r}")
    before = arrays["input"][:, -1] == 0.0
    feats = np.concatenate([arrays[f"feature_{v}"] for v in views], -1)
    x = detector_inputs(torch.as_tensor(feats), torch.arange(feats.shape[0]), time)[torch.as_tensor(before)]
    if rule == "doneness":
        done = arrays["doneness"][before, 0] >= float(doneness)
    else:  # "no_raw"
        done = arrays["raw"][before, 0] == 0
    return x, torch.as_tensor(done, dtype=torch.float32)


def fit_exit_detector(detector: ExitDetector, features: torch.Tensor, labels: torch.Tensor, l2: float = 1e-3,
                      iters: int = 200) -> dict:
    """Fit ``detector`` (in place) by L2-regularised logistic regression on ``features`` [N, F (+1)]
    (:func:`detector_inputs`) / ``labels`` [N] (float64 L-BFGS on standardised inputs, folded back into the
    layer: deterministic). Returns the fit's summary: frames, positives, the training accuracy at p > 0.5,
    the loss."""
    X = features.to(torch.float64)
    y = labels.to(torch.float64)
    if X.shape[0] == 0 or y.sum() == 0 or y.sum() == y.numel():
        raise ValueError(f"exit detector: needs positive and negative frames, got {int(y.sum())} of {X.shape[0]} positive")
    mu, sd = X.mean(0), X.std(0).clamp_min(1e-6)
    Z = (X - mu) / sd
    w = torch.zeros(X.shape[1], dtype=torch.float64, requires_grad=True)
    b = torch.zeros((), dtype=torch.float64, requires_grad=True)
    opt = torch.optim.LBFGS([w, b], max_iter=int(iters), line_search_fn="strong_wolfe", tolerance_grad=1e-10)

    def closure():
        opt.zero_grad()
        loss = nn.functional.binary_cross_entropy_with_logits(Z @ w + b, y) + float(l2) * w.pow(2).sum()
        loss.backward()
        return loss

    opt.step(closure)
    with torch.no_grad():
        weight = w / sd
        bias = b - (weight * mu).sum()
        detector.linear.weight.copy_(weight.to(detector.linear.weight.dtype)[None])
        detector.linear.bias.copy_(bias.to(detector.linear.bias.dtype).reshape(1))
        logits = Z @ w + b
        acc = ((logits > 0).to(torch.float64) == y).to(torch.float64).mean()
        loss = nn.functional.binary_cross_entropy_with_logits(logits, y)
    return {"frames": int(X.shape[0]), "positives": int(y.sum()), "train_accuracy": round(float(acc), 4),
            "loss": round(float(loss), 5)}

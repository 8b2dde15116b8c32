"""The rollout safety guard.

Between the policy and the env sits :class:`SafetyGuard` (a TorchRL transform, paper item "safety"):

* a non-finite sensor observation is replaced by the last finite one before the policy sees it, and the
  command of that step is the last safe one (event ``nonfinite-observation``);
* a non-finite predicted command (event ``nonfinite-action``) or one outside the joint limits
  (``out-of-range``; ``eval.safety.out_of_range: hold | clip``) is replaced by the last safe command;
* a measured joint torque above ``eval.safety.torque_fraction`` x the env's safety limit (the sim also ends
  the episode there: reason ``torque-limit``) makes the arm hold its last safe command (``torque-stop``);
* a command that moves any joint by more than ``eval.safety.max_step_rad`` from the last one sent (a
  joint-velocity limit, as on a real arm; default 0.15 rad per 0.4 s step, 1.5x the largest step of the
  scripted expert) is cut to that step (``rate-limit``).

The command actually sent is ``("next", "safety", "command")``; the events are ``("next", "safety",
"event")`` (bool [E], :data:`SAFETY_EVENTS`). So NaN or an out-of-range target never reaches the arm.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torchrl.data import Bounded, Categorical, Composite
from torchrl.envs.transforms import Transform

#: safety-guard events (per step, ("next","safety","event"))
SAFETY_EVENTS = ("nonfinite-observation", "nonfinite-action", "out-of-range", "torque-stop", "rate-limit")
SENSOR_OBS = (("observation", "joint_angle"), ("observation", "joint_torque"), ("observation", "tactile"))


class SafetyGuard(Transform):
    """Sits between policy and env: only finite, in-limit joint targets reach the arm (module docstring).

    ``low``/``high``: joint limits (rad); ``margin``: shrink them by this much; ``torque_limit``: the env's
    safety limit (N m) times ``torque_fraction`` triggers a hold; ``out_of_range``: "hold" (keep the last
    safe command) or "clip" (clip to the limits); ``max_step_rad``: the joint-velocity limit, the largest
    change of any joint's command per control step (0: none) -- a larger step is cut to it (``rate-limit``).
    """

    def __init__(self, low, high, torque_limit=None, torque_fraction: float = 1.0, margin: float = 0.0,
                 out_of_range: str = "hold", max_step_rad: float = 0.0):
        super().__init__(in_keys=[], out_keys=[])
        if out_of_range not in ("hold", "clip"):
            raise ValueError(f"eval.safety.out_of_range: expected 'hold' or 'clip', got {out_of_range!r}")
        if not max_step_rad >= 0.0:
            raise ValueError(f"eval.safety.max_step_rad: expected a number >= 0, got {max_step_rad!r}")
        self.max_step = float(max_step_rad)
        low, high = torch.as_tensor(low, dtype=torch.float32), torch.as_tensor(high, dtype=torch.float32)
        self.register_buffer("low", low + margin)
        self.register_buffer("high", high - margin)
        tl = None if torque_limit is None else torch.as_tensor(torque_limit, dtype=torch.float32) * float(torque_fraction)
        self.torque_limit = tl
        self.mode = out_of_range
        self._last_safe: torch.Tensor | None = None
        self._last_obs: dict = {}
        self._hold = torch.zeros(len(SAFETY_EVENTS), dtype=torch.bool)
        self._events = torch.zeros(len(SAFETY_EVENTS), dtype=torch.bool)
        self._command: torch.Tensor | None = None

    # -- observation side
    def _check_obs(self, td: TensorDictBase) -> torch.Tensor:
        ev = torch.zeros(len(SAFETY_EVENTS), dtype=torch.bool)
        for key in SENSOR_OBS:
            x = td.get(key, None)
            if x is None:
                continue
            bad = ~torch.isfinite(x)
            if bool(bad.any()):
                ev[0] = True
                prev = self._last_obs.get(key)
                prev = torch.zeros_like(x) if prev is None else prev
                x = torch.where(bad, prev, x)
                td.set(key, x)
            self._last_obs[key] = x.clone()
        if self.torque_limit is not None:
            tq = td.get(("observation", "joint_torque"), None)
            if tq is not None and bool((tq.abs() > self.torque_limit).any()):
                ev[3] = True
        return ev

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        self._last_obs = {}
        ev = self._check_obs(tensordict_reset)
        q = tensordict_reset.get(("observation", "joint_angle"), None)
        self._last_safe = None if q is None else torch.minimum(torch.maximum(q.to(torch.float32), self.low), self.high)
        self._hold = ev.clone()
        tensordict_reset.set(("safety", "event"), ev)
        cmd = self._last_safe if self._last_safe is not None else 0.5 * (self.low + self.high)
        tensordict_reset.set(("safety", "command"), cmd.clone())
        return tensordict_reset

    # -- action side
    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        a = tensordict.get("action", None)
        ev = torch.zeros(len(SAFETY_EVENTS), dtype=torch.bool)
        if a is None:
            return tensordict
        a = a.to(torch.float32)
        last = self._last_safe if self._last_safe is not None else 0.5 * (self.low + self.high)
        cmd = a
        if not bool(torch.isfinite(a).all()):
            ev[1] = True
            cmd = last
        elif bool(((a < self.low) | (a > self.high)).any()):
            ev[2] = True
            cmd = torch.minimum(torch.maximum(a, self.low), self.high) if self.mode == "clip" else last
        if bool(self._hold[0]) or bool(self._hold[3]):  # last observation was unsafe: hold this step
            cmd = last
        elif self.max_step > 0 and bool(((cmd - last).abs() > self.max_step).any()):
            ev[4] = True  # joint-velocity limit: move at most max_step towards the prediction
            cmd = last + (cmd - last).clamp(-self.max_step, self.max_step)
        self._events = ev | self._hold
        self._last_safe = cmd.clone()
        self._command = cmd.clone()
        tensordict.set("action", cmd)
        return tensordict

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        ev_obs = self._check_obs(next_tensordict)
        next_tensordict.set(("safety", "event"), self._events.clone())
        cmd = self._command if self._command is not None else tensordict.get("action")
        next_tensordict.set(("safety", "command"), cmd.clone())
        self._hold = ev_obs
        return next_tensordict

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        observation_spec["safety"] = Composite(
            event=Categorical(2, shape=(len(SAFETY_EVENTS),), dtype=torch.bool),
            command=Bounded(low=self.low.clone(), high=self.high.clone(), shape=(7,), dtype=torch.float32),
            shape=(),
        )
        return observation_spec

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:  # not used outside an env
        return tensordict

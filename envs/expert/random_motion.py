"""The random-motion baseline: the scripted expert's motion machinery (Cartesian sweeps + IK, rate
limits) with random sweep targets and blade turns, blind to the egg; it goes home after a random
number of steps."""

from __future__ import annotations

import math

import numpy as np

from envs.expert.scripted import ExpertConfig, ScriptedExpert


class RandomMotion(ScriptedExpert):
    """Random smooth motion; ``duration``: (lo, hi) steps before it goes home (drawn per episode)."""

    def __init__(self, cfg: ExpertConfig | None = None, duration: tuple[int, int] = (180, 360)):
        super().__init__(cfg)
        self.duration_range = (int(duration[0]), int(duration[1]))

    def reset(self, physics, seed: int, home_qpos=None) -> None:
        super().reset(physics, seed, home_qpos)
        lo, hi = self.duration_range
        self.duration = int(self.rng.integers(lo, hi + 1))
        self.rim_left = 0

    def _next_plan(self, physics) -> None:
        if self.t >= self.duration:
            return self._start_return()
        r = self.radius - self.cfg.reach_margin
        pa = self.centre + r * math.sqrt(self.rng.uniform()) * np.array(self._unit())
        pb = self.centre + r * math.sqrt(self.rng.uniform()) * np.array(self._unit())
        lo, hi = self.window
        self._sweep(pa, pb, float(self.rng.uniform(lo, hi)), "stir",
                    lift_end=float(self.rng.uniform(0.0, self.cfg.flip_lift)) if self.rng.uniform() < 0.3 else None)

    def _unit(self):
        a = self.rng.uniform(0, 2 * math.pi)
        return math.cos(a), math.sin(a)

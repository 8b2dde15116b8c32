"""Who acts inside a rollout env (run in the env process, on the privileged physics): the scripted
expert (demos, the expert baseline, the relabeller), an open-loop replay of recorded commands, random
smooth motion. Each has ``reset(physics, seed)`` and ``act(physics) -> (joint command [7], phase id)``.
A trained policy is not an actor: it acts through the collector (mode ``"policy"``)."""

from __future__ import annotations

import numpy as np

from egg_agent.rollout.episodes import EpisodeSpec
from envs.expert import PHASE_ID, ExpertConfig, RandomMotion, ScriptedExpert


class ReplayActor:
    """Open-loop replay of recorded joint commands (then holds the last one)."""

    def __init__(self, actions: np.ndarray, phases: np.ndarray | None = None):
        self.actions = np.asarray(actions, np.float64)
        self.phases = None if phases is None else np.asarray(phases, np.int64)
        self.t = 0

    def reset(self, physics, seed: int) -> None:
        self.t = 0

    def act(self, physics):
        k = min(self.t, len(self.actions) - 1)
        self.t += 1
        ph = int(self.phases[k]) if self.phases is not None else PHASE_ID["stir"]
        return self.actions[k].copy(), ph


def make_actor(spec: EpisodeSpec, expert_cfg: ExpertConfig, random_duration=(180, 360)):
    """The actor of ``spec.mode`` (None for ``"policy"``)."""
    if spec.mode == "expert":
        return ScriptedExpert(expert_cfg)
    if spec.mode == "replay":
        if spec.replay_actions is None:
            raise ValueError(f"{spec.key}: replay without actions")
        return ReplayActor(spec.replay_actions, spec.replay_phases)
    if spec.mode == "random":
        return RandomMotion(expert_cfg, tuple(random_duration))
    if spec.mode == "policy":
        return None
    raise ValueError(f"unknown rollout mode {spec.mode!r}")

"""The privileged scripted expert of the egg task (reads the sim's state; the demonstrator and the
relabeller): :class:`ScriptedExpert` and its :class:`ExpertConfig` in :mod:`envs.expert.scripted`."""

from envs.expert.random_motion import RandomMotion
from envs.expert.scripted import (
    PHASE_ID,
    PHASES,
    STROKE_PATTERNS,
    ExpertConfig,
    ExpertTransform,
    ScriptedExpert,
    expert_config,
    expert_policy,
)

__all__ = ["PHASES", "PHASE_ID", "STROKE_PATTERNS", "ExpertConfig", "expert_config", "ScriptedExpert",
           "ExpertTransform", "expert_policy", "RandomMotion"]

"""The simulated egg-stirring task (dm_control Physics/Task, suite style, wrapped as a TorchRL env).

``from envs import make_egg_env``; see ``docs/sim.md`` for the design and the measured figures.
"""

import os

os.environ.setdefault("MUJOCO_GL", "egl")

from envs.config import ARM_JOINTS, TACTILE_NAMES, EnvConfig  # noqa: E402
from envs.env import EggStirEnv, make_config, make_egg_env  # noqa: E402
from envs.ingredients import INGREDIENTS, INGREDIENTS_TRAIN, INGREDIENTS_UNTRAINED, Ingredient, get_ingredient  # noqa: E402

HEATS = [180, 190]

__all__ = [
    "ARM_JOINTS",
    "TACTILE_NAMES",
    "EnvConfig",
    "EggStirEnv",
    "make_config",
    "make_egg_env",
    "INGREDIENTS",
    "INGREDIENTS_TRAIN",
    "INGREDIENTS_UNTRAINED",
    "Ingredient",
    "get_ingredient",
    "HEATS",
]

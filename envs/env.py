"""TorchRL wrapper of the egg-stirring task: :class:`EggStirEnv` (an ``EnvBase``) and :func:`make_egg_env`.

Keys (docs/design.md "Data schema"): ``("observation","image","whole"|"trimmed")`` uint8 [3, S, S],
``("observation","joint_angle"|"joint_torque")`` float32 [7], ``("observation","tactile")`` float32 [4],
``"action"`` float32 [7] (target joint angles), ``"reward"``, ``"done"/"terminated"/"truncated"`` and
``"success"`` (bool [1], true only on the final step of a successful episode).
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
import torch  # noqa: E402
from dm_control.rl.control import PhysicsError  # noqa: E402
from tensordict import TensorDict, TensorDictBase  # noqa: E402
from torchrl.data import Bounded, Categorical, Composite, Unbounded  # noqa: E402
from torchrl.envs import EnvBase  # noqa: E402

from envs.config import EnvConfig  # noqa: E402
from envs.ingredients import get_ingredient  # noqa: E402
from envs.physics import make_physics  # noqa: E402
from envs.task import EggTask, make_control_env  # noqa: E402


class EggStirEnv(EnvBase):
    """The egg-stirring task as a TorchRL environment (CPU, unbatched)."""

    def __init__(self, cfg: EnvConfig, seed: int = 0, device="cpu"):
        super().__init__(device=device, batch_size=torch.Size([]))
        self.config = cfg
        self.ingredient = cfg.ingredient
        self.heat = float(cfg.heat)
        self.ing = get_ingredient(cfg.ingredient, **(cfg.extra.get("ingredient_overrides", {}) or {}))
        self.physics = make_physics(cfg, self.ing)
        self.task = EggTask(cfg, self.ing, self.heat, random=np.random.RandomState(seed))
        self.dm_env = make_control_env(self.physics, self.task)
        self.home_qpos = np.asarray(cfg.home_qpos, dtype=np.float64)
        self.last_outcome: dict | None = None
        self.episode_seed = int(seed)
        self._seed = int(seed)
        self.episode_index = -1
        self._last_obs = None
        s = cfg.image_size
        rng = self.physics.joint_range()
        img = lambda: Bounded(0, 255, shape=(3, s, s), dtype=torch.uint8, device=device)  # noqa: E731
        self.observation_spec = Composite(
            observation=Composite(
                image=Composite(whole=img(), trimmed=img(), shape=()),
                joint_angle=Unbounded(shape=(7,), dtype=torch.float32, device=device),
                joint_torque=Unbounded(shape=(7,), dtype=torch.float32, device=device),
                tactile=Unbounded(shape=(4,), dtype=torch.float32, device=device),
                shape=(),
            ),
            success=Categorical(2, shape=(1,), dtype=torch.bool, device=device),
            shape=(),
        )
        self.action_spec = Bounded(
            low=torch.tensor(rng[:, 0], dtype=torch.float32), high=torch.tensor(rng[:, 1], dtype=torch.float32),
            shape=(7,), dtype=torch.float32, device=device,
        )
        self.reward_spec = Unbounded(shape=(1,), dtype=torch.float32, device=device)
        flag = lambda: Categorical(2, shape=(1,), dtype=torch.bool, device=device)  # noqa: E731
        self.done_spec = Composite(done=flag(), terminated=flag(), truncated=flag(), shape=())

    # ------------------------------------------------------------------ helpers
    def _obs_td(self, obs: dict, success: bool = False) -> TensorDict:
        return TensorDict(
            {
                "observation": {
                    "image": {
                        "whole": torch.from_numpy(obs["image_whole"]),
                        "trimmed": torch.from_numpy(obs["image_trimmed"]),
                    },
                    "joint_angle": torch.from_numpy(obs["joint_angle"]),
                    "joint_torque": torch.from_numpy(obs["joint_torque"]),
                    "tactile": torch.from_numpy(obs["tactile"]),
                },
                "success": torch.tensor([success]),
            },
            batch_size=[],
        )

    def _metadata(self) -> dict:
        return {"ingredient": self.ingredient, "heat": self.heat, "seed": self.episode_seed,
                "episode": self.episode_index}

    # ------------------------------------------------------------------ EnvBase API
    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        self.episode_index += 1
        self.last_outcome = None
        ts = self.dm_env.reset()
        self._last_obs = ts.observation
        td = self._obs_td(ts.observation)
        td["done"] = torch.zeros(1, dtype=torch.bool)
        td["terminated"] = torch.zeros(1, dtype=torch.bool)
        td["truncated"] = torch.zeros(1, dtype=torch.bool)
        return td

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get("action").detach().cpu().numpy().astype(np.float64)
        task = self.task
        if task.end_reason is not None:
            raise RuntimeError("EggStirEnv.step() after the episode ended; call reset() first")
        try:
            ts = self.dm_env.step(action)
            obs = ts.observation
            reward = float(ts.reward or 0.0)
        except PhysicsError:
            task.mark_instability(self.physics)
            obs, reward = self._last_obs, 0.0
            self.dm_env._reset_next_step = True
        self._last_obs = obs
        terminated, truncated = bool(task.terminated), bool(task.truncated)
        success = False
        if terminated or truncated:
            self.last_outcome = {**task.outcome, **self._metadata()}
            success = bool(self.last_outcome["success"])
        td = self._obs_td(obs, success)
        td["reward"] = torch.tensor([reward], dtype=torch.float32)
        td["done"] = torch.tensor([terminated or truncated])
        td["terminated"] = torch.tensor([terminated])
        td["truncated"] = torch.tensor([truncated])
        return td

    def _set_seed(self, seed: int | None):
        seed = 0 if seed is None else int(seed)
        self._seed = seed
        self.episode_seed = seed
        self.task._random = np.random.RandomState(seed)
        return seed

    # ------------------------------------------------------------------ conveniences
    def outcome_now(self) -> dict:
        """The outcome the episode would have if it ended now (for monitoring)."""
        return {**self.task.compute_outcome(self.physics), **self._metadata()}

    def close(self, *, raise_if_closed: bool = True):
        try:
            self.physics.free_renderers()
        except Exception:  # noqa: BLE001 - best effort at shutdown
            pass
        super().close(raise_if_closed=raise_if_closed) if _close_takes_kw() else super().close()


def _close_takes_kw() -> bool:
    import inspect

    return "raise_if_closed" in inspect.signature(EnvBase.close).parameters


def make_config(ingredient: str = "plain", heat: float = 190, **overrides) -> EnvConfig:
    """EnvConfig for ``ingredient`` at ``heat`` with field overrides (unknown names raise TypeError)."""
    get_ingredient(ingredient)  # validates the name
    return EnvConfig().replace(ingredient=ingredient, heat=float(heat), **overrides)


def make_egg_env(ingredient: str = "plain", heat: float = 190, seed: int = 0, **overrides) -> EggStirEnv:
    """The egg-stirring TorchRL env (docs/design.md "Python API").  ``overrides`` are :class:`EnvConfig` fields;
    a whole ``config=EnvConfig(...)`` may be passed instead."""
    cfg = overrides.pop("config", None)
    if cfg is None:
        cfg = make_config(ingredient, heat, **overrides)
    else:
        if not isinstance(cfg, EnvConfig):
            if hasattr(cfg, "_metadata"):  # an OmegaConf node (Hydra's ``env`` config)
                from omegaconf import OmegaConf

                cfg = OmegaConf.to_object(cfg) if OmegaConf.get_type(cfg) is EnvConfig else \
                    EnvConfig(**OmegaConf.to_container(cfg, resolve=True))
            else:
                cfg = EnvConfig(**dict(cfg))
        cfg = cfg.replace(ingredient=ingredient, heat=float(heat), **overrides)
    return EggStirEnv(cfg, seed=seed)

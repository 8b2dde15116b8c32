"""Configuration of the data part (Hydra node ``data``).

All hyper-parameters of loading, caching, slicing and normalisation live here; the code takes them
from this dataclass (or from explicit arguments) and holds no other magic numbers.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Optional

from egg_agent.errors import ConfigError


@dataclass
class NormConfig:
    """Target intervals of the min-max normalisation (paper, "Task setting": joint angles and torques
    to [-0.9, 0.9], tactile to [-0.85, 0.85]; images are scaled to [0, 1] elsewhere)."""

    motor: list[float] = field(default_factory=lambda: [-0.9, 0.9])
    torque: list[float] = field(default_factory=lambda: [-0.9, 0.9])
    tactile: list[float] = field(default_factory=lambda: [-0.85, 0.85])

    def as_dict(self) -> dict[str, tuple[float, float]]:
        return {k: (float(v[0]), float(v[1])) for k, v in
                (("motor", self.motor), ("torque", self.torque), ("tactile", self.tactile))}


@dataclass
class DataConfig:
    """Where the demonstrations come from and how they are served.

    - ``paths``: training data: sim dataset dirs (hold ``meta.json``), real-log folders (hold
      ``sensor_combine_2_5Hz.txt``) or parents of log folders.
    - ``eval_dirs``: held-out data of the same kinds (never used to fit anything).
    - ``image_size``: images are resized to ``image_size x image_size`` on import.
    - ``cache_dir``: where imported datasets, the concatenated storage and CAE features go
      (``None``: beside the data, ``<dataset>/cache``; the train command may point it to its run dir).
    - ``slice_len``: 0 = whole episodes (padded, masked), else slices of that many steps.
    - ``batch_episodes``: episodes (or slices) per batch.
    - ``interpolation``: OpenCV interpolation used to resize images ("area", "linear", "nearest", "cubic").
    - ``out_of_range``: what the held-out data (``eval_dirs``) does with sensor values outside the training
      data's min-max range (:mod:`egg_agent.data.normalize`): "keep" (default: normalised linearly, beyond
      the target interval) or "clip" (clamped to the training range, so normalised to the target interval;
      the held-out dataset's notes name each file and how many values were clipped). "clip" takes the
      range from ``paths`` (the data the normaliser is fitted on), so it needs ``paths``.
    """

    paths: list[str] = field(default_factory=list)
    eval_dirs: list[str] = field(default_factory=list)
    image_size: int = 128
    cache_dir: Optional[str] = None
    slice_len: int = 0
    batch_episodes: int = 8
    interpolation: str = "area"
    norm: NormConfig = field(default_factory=NormConfig)
    out_of_range: str = "keep"
    #: with ``paths`` empty, ``train`` uses the sim demo set of the ``collect`` and ``env`` config, collected
    #: once (with this seed) into ``outputs/datasets/demos-<hash>`` and shared by every run that asks for it
    demo_seed: int = 0


INTERPOLATIONS = ("area", "linear", "nearest", "cubic")
#: the values of ``data.out_of_range`` (held-out values outside the training range, see egg_agent.data.normalize)
OUT_OF_RANGE = ("keep", "clip")


def validate_data_config(cfg) -> None:
    """Raise :class:`ConfigError` (one line naming the key) for an out-of-range value.

    Accepts a :class:`DataConfig` or an OmegaConf node with the same fields.
    """
    if int(cfg.image_size) < 8:
        raise ConfigError(f"data.image_size: expected an integer >= 8, found {cfg.image_size}")
    if int(cfg.slice_len) < 0:
        raise ConfigError(f"data.slice_len: expected 0 (whole episodes) or a positive integer, found {cfg.slice_len}")
    if int(cfg.batch_episodes) < 1:
        raise ConfigError(f"data.batch_episodes: expected a positive integer, found {cfg.batch_episodes}")
    if str(cfg.interpolation) not in INTERPOLATIONS:
        raise ConfigError(f"data.interpolation: expected one of {list(INTERPOLATIONS)}, found {cfg.interpolation!r}")
    if str(getattr(cfg, "out_of_range", "keep")) not in OUT_OF_RANGE:
        raise ConfigError(f"data.out_of_range: expected one of {list(OUT_OF_RANGE)}, found {cfg.out_of_range!r}")
    for name in ("motor", "torque", "tactile"):
        r = list(getattr(cfg.norm, name))
        if len(r) != 2 or not float(r[0]) < float(r[1]):
            raise ConfigError(f"data.norm.{name}: expected [lo, hi] with lo < hi, found {r}")

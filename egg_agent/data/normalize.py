"""Min-max normalisation of each modality (paper, Sec. "Task setting": images to [0, 1], tactile to
[-0.85, 0.85], torque and motor angles to [-0.9, 0.9], by min-max over the training set).

The statistics travel with the dataset (``meta.json``) and with every checkpoint (as plain tensors /
JSON numbers, never pickled objects).

Values outside the training range (``data.out_of_range``). The statistics come from the training data only,
so a held-out log can hold values beyond them: the paper's real held-out log ``test_normal_4_1`` has torque
and tactile readings that normalise to about +-2 (47% of its tactile values, 99% of the middle finger's, lie
outside the training log's range), where the MTRNN's tanh outputs (|y| < 1) cannot follow and which the
model never saw as inputs. ``"keep"`` (the default) normalises them linearly, beyond the target interval;
``"clip"`` clamps them to the training [min, max] (:meth:`Normalizer.clip_raw`), i.e. the normalised values
to the target interval [lo, hi] (:meth:`Normalizer.normalize` with ``clip=True`` is the same in normalised
units), and the loader notes per file how many values it clipped (see
:func:`egg_agent.data.dataset.dataset_from_config`).
"""

from __future__ import annotations

from collections.abc import Mapping

import torch

#: Sensor modalities, their observation key and their width.
SENSOR_KEYS = {
    "motor": ("observation", "joint_angle"),
    "torque": ("observation", "joint_torque"),
    "tactile": ("observation", "tactile"),
}

DEFAULT_RANGES = {"motor": (-0.9, 0.9), "torque": (-0.9, 0.9), "tactile": (-0.85, 0.85)}


class Normalizer:
    """Per-dimension min-max scaling ``x -> lo + (hi - lo) * (x - min) / (max - min)``.

    ``stats`` maps a modality to ``(min, max)`` tensors of that modality's width; ``ranges`` maps it to
    the target interval ``(lo, hi)``. A dimension with ``max == min`` (a constant sensor) maps to the
    middle of the interval instead of dividing by zero.
    """

    def __init__(self, stats: Mapping[str, tuple[torch.Tensor, torch.Tensor]], ranges: Mapping[str, tuple[float, float]]):
        self.stats = {k: (torch.as_tensor(v[0], dtype=torch.float32), torch.as_tensor(v[1], dtype=torch.float32)) for k, v in stats.items()}
        self.ranges = {k: (float(ranges[k][0]), float(ranges[k][1])) for k in self.stats}

    @classmethod
    def fit(cls, data: Mapping[str, torch.Tensor], ranges: Mapping[str, tuple[float, float]]) -> Normalizer:
        """Fit min/max over the leading dims of each ``data[modality]`` (shape [..., D])."""
        stats = {}
        for k, x in data.items():
            x = torch.as_tensor(x, dtype=torch.float32).reshape(-1, x.shape[-1])
            stats[k] = (x.min(0).values, x.max(0).values)
        return cls(stats, ranges)

    def _scale(self, k: str):
        mn, mx = self.stats[k]
        lo, hi = self.ranges[k]
        span = mx - mn
        const = span <= 1e-12
        span = torch.where(const, torch.ones_like(span), span)
        return mn, span, lo, hi, const

    def normalize(self, k: str, x: torch.Tensor, clip: bool = False) -> torch.Tensor:
        """``x`` (raw) -> the target interval; ``clip=True`` clamps the result to [lo, hi] (values outside
        the training range, ``data.out_of_range=clip``). The default map is affine everywhere."""
        mn, span, lo, hi, const = self._scale(k)
        mn, span, const = mn.to(x), span.to(x), const.to(x.device)
        y = lo + (hi - lo) * (x - mn) / span
        y = torch.where(const, torch.full_like(y, 0.5 * (lo + hi)), y)
        return y.clamp(lo, hi) if clip else y

    def clip_raw(self, k: str, x: torch.Tensor) -> torch.Tensor:
        """``x`` (raw units) clamped per dimension to the training [min, max] of modality ``k``: the
        normalised values then lie in the target interval (the same as ``normalize(k, x, clip=True)``)."""
        mn, mx = self.stats[k]
        return torch.minimum(torch.maximum(x, mn.to(x)), mx.to(x))

    def outside(self, k: str, x: torch.Tensor) -> torch.Tensor:
        """Bool mask of the values of ``x`` (raw units, [..., D]) outside the training [min, max] of ``k``."""
        mn, mx = self.stats[k]
        return (x < mn.to(x)) | (x > mx.to(x))

    def denormalize(self, k: str, y: torch.Tensor) -> torch.Tensor:
        mn, span, lo, hi, const = self._scale(k)
        mn, span = mn.to(y), span.to(y)
        return mn + (y - lo) / (hi - lo) * span

    # -- serialisation: JSON-able dict and a flat tensor dict (for weights_only checkpoints) --
    def to_dict(self) -> dict:
        return {k: {"min": v[0].tolist(), "max": v[1].tolist(), "range": list(self.ranges[k])} for k, v in self.stats.items()}

    @classmethod
    def from_dict(cls, d: Mapping) -> Normalizer:
        stats = {k: (torch.tensor(v["min"]), torch.tensor(v["max"])) for k, v in d.items()}
        return cls(stats, {k: tuple(v["range"]) for k, v in d.items()})

    def state_dict(self) -> dict[str, torch.Tensor]:
        out = {}
        for k, (mn, mx) in self.stats.items():
            out[f"{k}.min"], out[f"{k}.max"] = mn, mx
            out[f"{k}.range"] = torch.tensor(self.ranges[k], dtype=torch.float64)  # exact Python floats
        return out

    @classmethod
    def from_state_dict(cls, sd: Mapping[str, torch.Tensor]) -> Normalizer:
        names = sorted({key.rsplit(".", 1)[0] for key in sd})
        stats = {k: (sd[f"{k}.min"], sd[f"{k}.max"]) for k in names}
        return cls(stats, {k: tuple(sd[f"{k}.range"].tolist()) for k in names})

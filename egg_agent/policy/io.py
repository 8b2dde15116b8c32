"""The IO vector T[t] of the MTRNN (Eq. 5) and its per-modality layout.

T[t] = [x_ImgFeature[t], x_Tor[t], x_Tac[t], x_Mot[t]] -- the enabled modalities of
:data:`~egg_agent.policy.config.MODALITY_ORDER` concatenated in that order (68 dims with everything:
20 whole-image + 30 trimmed-image CAE features, 7 torques, 4 tactile, 7 motor angles).

With ``model.exit_flag`` one more dimension follows the motor angles: the exit flag e[t] (not in the paper;
:mod:`egg_agent.policy.exit_flag`), read from ``("exit", "flag")``.

Tensordict sources of each block (:data:`IO_SOURCE_KEYS`): image features at
``("observation", "feature", view)`` (CAE sigmoid outputs, already in [0, 1]); sensors at
``("normalized", modality)``, written by :class:`~egg_agent.policy.model.NormalizeSensors`.
"""

from __future__ import annotations

from collections.abc import Mapping

import torch

from egg_agent.policy.config import IMAGE_VIEWS, MODALITY_ORDER, SENSOR_DIMS, ModelConfig

Layout = list[tuple[str, int, int]]

#: Where :func:`assemble_io` reads each modality from.
IO_SOURCE_KEYS = {
    "image_whole": ("observation", "feature", "whole"),
    "image_trimmed": ("observation", "feature", "trimmed"),
    "torque": ("normalized", "torque"),
    "tactile": ("normalized", "tactile"),
    "motor": ("normalized", "motor"),
    "exit": ("exit", "flag"),
}
#: The exit flag's block name in the layout (``model.exit_flag``) and its Eq. 10 feedback rate: 0, the input
#: is always the flag given (the expert's phase in training, the exit detector's latch at deployment).
EXIT = "exit"
EXIT_FEEDBACK = 0.0
#: Key of the assembled T[t] (input of the MTRNN module).
IO_KEY = ("mtrnn", "input")
#: The value of a dropped / zeroed modality in T[t] (normalised units: the centre of a sensor's range, a
#: CAE feature of 0): what ``train.modality_dropout`` writes in training and the ``zero`` sensor fault
#: (``eval.faults``, :mod:`egg_agent.rollout.faults`) at test time, so the two agree.
DROPPED_VALUE = 0.0


def modality_dim(cfg: ModelConfig, modality: str) -> int:
    if modality == "image_whole":
        return int(cfg.cae.mid_whole)
    if modality == "image_trimmed":
        return int(cfg.cae.mid_trimmed)
    if modality == EXIT:
        return 1
    return SENSOR_DIMS[modality]


def io_layout(cfg: ModelConfig) -> Layout:
    """``[(modality, start, stop), ...]`` of T[t] for the enabled modalities, in MODALITY_ORDER (then the
    exit flag's one dimension with ``model.exit_flag``)."""
    out, start = [], 0
    for mod in MODALITY_ORDER + ([EXIT] if getattr(cfg, "exit_flag", False) else []):
        if mod in cfg.modalities or mod == EXIT:
            d = modality_dim(cfg, mod)
            out.append((mod, start, start + d))
            start += d
    return out


def io_dim(layout: Layout) -> int:
    return layout[-1][2] if layout else 0


def modality_group(modality: str) -> str:
    """Loss/report group: both image views are reported together as "image"."""
    return "image" if modality in IMAGE_VIEWS else modality


def feedback_vector(layout: Layout, feedback) -> torch.Tensor:
    """Eq. 10 feedback rate alpha per IO dimension, from a FeedbackConfig (motor/torque/tactile/image)."""
    parts = [torch.full((stop - start,), EXIT_FEEDBACK if m == EXIT else float(getattr(feedback, modality_group(m))))
             for m, start, stop in layout]
    return torch.cat(parts)


def assemble_io(td, layout: Layout, sources: Mapping[str, tuple] | None = None) -> torch.Tensor:
    """T[t] (Eq. 5): concatenate the modality blocks of ``td`` (any batch shape) in layout order."""
    sources = IO_SOURCE_KEYS if sources is None else sources
    parts = []
    for m, a, b in layout:
        x = td.get(sources[m])
        if x.shape[-1] != b - a:
            raise ValueError(f"{sources[m]}: expected a last dim of {b - a} for modality {m!r}, got {tuple(x.shape)}")
        parts.append(x.to(torch.float32))
    return torch.cat(parts, -1)


def modality_means(per_dim_sse: torch.Tensor, n_steps, layout: Layout) -> dict[str, torch.Tensor]:
    """Per-dimension sums of squared errors [D] over ``n_steps`` valid steps -> mean squared errors
    ``{"total", <modality>..., "image"?}`` (the "image" group is both views together)."""
    n = torch.as_tensor(n_steps, dtype=per_dim_sse.dtype, device=per_dim_sse.device).clamp_min(1.0)
    out = {"total": per_dim_sse.sum() / (n * per_dim_sse.shape[-1])}
    groups: dict[str, list] = {}
    for m, a, b in layout:
        s = per_dim_sse[a:b].sum()
        out[m] = s / (n * (b - a))
        g = groups.setdefault(modality_group(m), [0.0, 0])
        g[0], g[1] = g[0] + s, g[1] + (b - a)
    for g, (s, d) in groups.items():
        if g not in out:
            out[g] = s / (n * d)
    return out


def masked_modality_mse(pred: torch.Tensor, target: torch.Tensor, valid: torch.Tensor, layout: Layout) -> dict[str, torch.Tensor]:
    """Mean squared error over the valid steps, in total and per modality / group.

    ``pred``/``target`` are [..., D]; ``valid`` is a bool [...] mask. Returns ``{"total": ...,
    <modality>: ..., "image": ...}`` (see :func:`modality_means`); each entry is the mean over its valid
    elements (0 when nothing is valid).
    """
    diff = (pred - target) * valid.to(pred.dtype).unsqueeze(-1)
    per_dim = diff.pow(2).reshape(-1, diff.shape[-1]).sum(0)
    return modality_means(per_dim, valid.sum(), layout)


def drop_modalities(x: torch.Tensor, layout: Layout, probs: Mapping[str, float], generator: torch.Generator | None = None):
    """Masked-modality training (``train.modality_dropout``; not in the paper, issue 20): for every sequence
    of ``x`` [B, T, D] (inputs T[t]) and every modality m of ``probs``, with probability ``probs[m]`` the
    whole block of m is set to :data:`DROPPED_VALUE` on every step of that sequence. Returns ``(x', keep)``
    with ``keep`` bool [B, M] (M = the layout's modalities, False where dropped); ``x`` is not modified."""
    keep = torch.ones(x.shape[0], len(layout), dtype=torch.bool)
    if not probs:
        return x, keep
    out = x.clone()
    for j, (m, a, b) in enumerate(layout):
        p = float(probs.get(m, 0.0))
        if p <= 0.0:
            continue
        keep[:, j] = torch.rand(x.shape[0], generator=generator) >= p
        drop = (~keep[:, j]).to(x.device)
        out[drop, ..., a:b] = DROPPED_VALUE
    return out, keep

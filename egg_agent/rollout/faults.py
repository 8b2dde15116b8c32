"""Sensor faults at test time (``eval.faults``; not in the paper, issue 20): what the policy sees, broken.

A fault is ``{modality, kind, start, duration, std, delay, region}`` (:class:`Fault`), active on the
episode's control steps ``start <= t < start + duration`` (``duration`` null: to the end; t = 0 is the
reset observation). Modalities are those of T[t] (Eq. 5): ``image_whole``, ``image_trimmed``, ``torque``,
``tactile``, ``motor``; kinds:

* ``zero``    -- the modality's block of the MTRNN input T[t] is :data:`~egg_agent.policy.io.DROPPED_VALUE`
  (0 in normalised units: the centre of a sensor's range, a CAE feature of 0), the value
  ``train.modality_dropout`` writes in training;
* ``freeze``  -- the block holds the value it had at step ``start - 1`` (at step 0 for ``start: 0``);
* ``noise``   -- Gaussian noise of std ``std`` (normalised units) is added to the block; the draws come from
  ``numpy.random.default_rng([episode seed, FAULT_STREAM, fault index])``, so an episode's noise is a
  function of its seed (an infinite ``std`` makes the input non-finite: a test of the safety guard);
* ``delay``   -- the block is the value of ``delay`` steps earlier (of step 0 before that);
* ``occlude`` -- (image modalities only) the camera frame of that view, before the CAE, is black inside
  ``region`` = ``[row0, row1, col0, col1]`` as fractions of the frame (default :data:`DEFAULT_REGION`, the
  centre quarter: on the trimmed view a rectangle over the middle of the pan, on the whole view over the pan
  and the arm above it).

Faults act on the observation the *policy* reads (:class:`FaultyPolicy` wraps the deployed policy:
frames -> CAE -> T[t] -> faults -> MTRNN), never on the sim, the safety guard's checks or the expert's
privileged state. Several faults may be active at once; faults on the same modality apply in list order,
each to the output of the ones before it. :func:`apply_faults` is the same over a whole [T, D] sequence.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from egg_agent.errors import ConfigError
from egg_agent.policy.config import IMAGE_VIEWS, MODALITY_ORDER
from egg_agent.policy.io import DROPPED_VALUE, IO_KEY, Layout

FAULT_KINDS = ("zero", "freeze", "noise", "delay", "occlude")
#: second word of a noise fault's RNG seed
FAULT_STREAM = 0xFA17
#: the experiment label of a faulted evaluation: ``<experiment>@faults(<fault_label>)``
FAULTS_TAG = "@faults("
#: ``occlude``'s default rectangle [row0, row1, col0, col1] (fractions of the frame): the centre quarter
DEFAULT_REGION = (0.25, 0.75, 0.25, 0.75)


@dataclass(frozen=True)
class Fault:
    """One scheduled sensor fault (module docstring)."""

    modality: str
    kind: str
    start: int = 0
    duration: int | None = None
    std: float = 0.0
    delay: int = 1
    region: tuple = DEFAULT_REGION

    def active(self, t: int) -> bool:
        return self.start <= t and (self.duration is None or t < self.start + self.duration)

    def label(self) -> str:
        end = "" if self.duration is None else f"+{self.duration}"
        extra = {"noise": f"(std={self.std:g})", "delay": f"(k={self.delay})",
                 "occlude": "" if tuple(self.region) == DEFAULT_REGION else "(" + ",".join(f"{v:g}" for v in self.region) + ")"}
        return f"{self.modality}:{self.kind}{extra.get(self.kind, '')}@{self.start}{end}"

    def record(self) -> dict:
        d = asdict(self)
        d["region"] = list(self.region)
        return d


def fault_label(faults: Sequence[Fault]) -> str:
    """A short name of a fault set (``torque:zero@50+20 + motor:noise(std=0.1)@0``; "" for none)."""
    return " + ".join(f.label() for f in faults)


def parse_faults(items, where: str = "eval.faults") -> list[Fault]:
    """Validated :class:`Fault` s from the config list; a bad entry is a :class:`ConfigError` naming
    ``eval.faults[i].field``."""
    return [] if items is None else [_parse_one(raw, f"{where}[{i}]") for i, raw in enumerate(items)]


def _parse_one(raw, key: str) -> Fault:
    if hasattr(raw, "items") and not isinstance(raw, Mapping):  # OmegaConf node
        raw = dict(raw.items())
    if not isinstance(raw, Mapping):
        raise ConfigError(f"{key}: expected a mapping {{modality, kind, start, duration, std, delay}}, got {raw!r}")
    known = {"modality", "kind", "start", "duration", "std", "delay", "region"}
    for k in raw:
        if k not in known:
            raise ConfigError(f"{key}.{k}: expected one of the keys {sorted(known)}, got {k!r}")
    r = dict(raw)

    def bad(name, expected):
        raise ConfigError(f"{key}.{name}: expected {expected}, got {r.get(name)!r}")

    integer = lambda v: isinstance(v, int) and not isinstance(v, bool)  # noqa: E731
    number = lambda v: isinstance(v, (int, float)) and not isinstance(v, bool)  # noqa: E731
    if r.get("modality") not in MODALITY_ORDER:
        bad("modality", f"one of {'|'.join(MODALITY_ORDER)}")
    if r.get("kind") not in FAULT_KINDS:
        bad("kind", f"one of {'|'.join(FAULT_KINDS)}")
    start = r.get("start", 0)
    if not integer(start) or start < 0:
        bad("start", "an integer step >= 0")
    dur = r.get("duration")
    if dur is not None and (not integer(dur) or dur < 1):
        bad("duration", "an integer number of steps >= 1, or null (to the end of the episode)")
    std = r.get("std") if r.get("std") is not None else 0.0
    if not number(std) or math.isnan(std) or std < 0:
        bad("std", "a number >= 0")
    if r["kind"] == "noise" and not std > 0:
        bad("std", "a number > 0 for kind noise")
    delay = r.get("delay") if r.get("delay") is not None else 1
    if not integer(delay) or delay < 1:
        bad("delay", "an integer number of steps >= 1")
    region = r.get("region")
    region = DEFAULT_REGION if region is None else tuple(region)
    if r["kind"] == "occlude":
        if r["modality"] not in IMAGE_VIEWS:
            bad("modality", "image_whole or image_trimmed for kind occlude (a masked region of that camera frame)")
        ok = (len(region) == 4 and all(number(v) for v in region) and 0 <= region[0] < region[1] <= 1
              and 0 <= region[2] < region[3] <= 1)
        if not ok:
            bad("region", "[row0, row1, col0, col1] fractions of the frame with 0 <= row0 < row1 <= 1, "
                          "0 <= col0 < col1 <= 1")
    return Fault(r["modality"], r["kind"], int(start), None if dur is None else int(dur), float(std), int(delay),
                 tuple(float(v) for v in region))


def occlude(img: torch.Tensor, region) -> torch.Tensor:
    """``img`` [..., C, H, W] with the rectangle ``region`` (fractions, module docstring) set to 0 (black)."""
    h, w = img.shape[-2:]
    r0, r1 = int(round(region[0] * h)), int(round(region[1] * h))
    c0, c1 = int(round(region[2] * w)), int(round(region[3] * w))
    out = img.clone()
    out[..., r0:r1, c0:c1] = 0
    return out


@dataclass
class _FaultState:
    history: list = field(default_factory=list)  # the fault's inputs so far (delay), bounded
    frozen: torch.Tensor | None = None
    rng: np.random.Generator | None = None


class FaultSchedule:
    """The faults of ``eval.faults`` over one episode at a time, step by step (module docstring).

    ``reset(seed)`` at an episode start; then per step ``t`` (0, 1, ...): :meth:`frames` for the camera
    frames (occlude) and :meth:`inputs` for T[t] (zero / freeze / noise / delay)."""

    def __init__(self, faults: Sequence[Fault], layout: Layout):
        self.faults = list(faults)
        self.blocks = {m: (a, b) for m, a, b in layout}
        self.state: list[_FaultState] = []
        self.reset(0)

    def reset(self, seed: int) -> None:
        self.state = [_FaultState(rng=np.random.default_rng([int(seed), FAULT_STREAM, i])) for i in range(len(self.faults))]

    def frames(self, images: Mapping[str, torch.Tensor], t: int) -> dict[str, torch.Tensor]:
        """``{view: frame}`` with the active ``occlude`` faults applied (views are "whole" / "trimmed")."""
        out = dict(images)
        for f in self.faults:
            view = IMAGE_VIEWS.get(f.modality)
            if f.kind == "occlude" and f.active(t) and view in out:
                out[view] = occlude(out[view], f.region)
        return out

    def inputs(self, x: torch.Tensor, t: int) -> torch.Tensor:
        """T[t] [..., D] with the active input faults applied (a new tensor; ``x`` is not modified)."""
        x = x.clone()
        for f, st in zip(self.faults, self.state):
            if f.kind == "occlude" or f.modality not in self.blocks:
                continue
            a, b = self.blocks[f.modality]
            block = x[..., a:b].clone()
            if f.kind == "delay":
                st.history = (st.history + [block])[-(f.delay + 1):]
            if f.kind == "freeze" and (t < f.start or st.frozen is None):
                st.frozen = block  # the last value before the fault (the first one for start 0)
            if not f.active(t):
                continue
            if f.kind == "zero":
                x[..., a:b] = DROPPED_VALUE
            elif f.kind == "freeze":
                x[..., a:b] = st.frozen
            elif f.kind == "noise":
                eps = torch.as_tensor(st.rng.standard_normal(block.shape), dtype=x.dtype)
                x[..., a:b] = block + f.std * eps
            elif f.kind == "delay":
                x[..., a:b] = st.history[0]
        return x


def apply_faults(t_seq: torch.Tensor, layout: Layout, faults: Sequence[Fault], seed: int) -> torch.Tensor:
    """The input faults over one episode's T [T, D] (step 0 first): what :class:`FaultSchedule` gives step
    by step."""
    sched = FaultSchedule(faults, layout)
    sched.reset(seed)
    return torch.stack([sched.inputs(t_seq[t], t) for t in range(t_seq.shape[0])])


class FaultyPolicy(TensorDictModuleBase):
    """The deployed policy ``(io, mtrnn, action)`` with ``faults`` on what it reads: frames occluded before
    the CAE, T[t] faulted before the MTRNN. One episode at a time (batch shape []: one collector worker's
    env); the step counter restarts at ``is_init`` and the noise from ``("episode_info", "seed")``."""

    def __init__(self, io, mtrnn, act, faults: Sequence[Fault], layout: Layout):
        super().__init__()
        self.io, self.mtrnn, self.act = io, mtrnn, act
        self.schedule = FaultSchedule(faults, layout)
        self.in_keys = list(dict.fromkeys([*io.in_keys, *mtrnn.in_keys, ("episode_info", "seed")]))
        self.out_keys = list(dict.fromkeys([*io.out_keys, *mtrnn.out_keys, *act.out_keys]))
        self.t = 0

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        if td.batch_dims != 0:
            raise ValueError(f"FaultyPolicy: one episode at a time (batch shape []), got {tuple(td.batch_size)}")
        init = td.get("is_init", None)
        if init is None or bool(init.any()):
            seed = td.get(("episode_info", "seed"), None)
            self.schedule.reset(int(seed.reshape(-1)[0]) if seed is not None else 0)
            self.t = 0
        views = {v: td.get(("observation", "image", v)) for v in IMAGE_VIEWS.values()
                 if ("observation", "image", v) in td.keys(True)}
        for v, img in self.schedule.frames(views, self.t).items():
            if img is not views[v]:
                td.set(("observation", "image", v), img)
        td = self.io(td)
        td.set(IO_KEY, self.schedule.inputs(td.get(IO_KEY), self.t))
        td = self.act(self.mtrnn(td))
        self.t += 1
        return td

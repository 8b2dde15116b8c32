"""Checkpoints: plain tensors, numbers and strings only, so they load with ``torch.load(weights_only=True)``.

Layout of a checkpoint dict::

    {"format": 1, "stage": "mtrnn", "epoch": 120, "done_stages": ["cae", "features"],
     "model": EggModel state_dict (caes.* and mtrnn.* | act.* | bc_rnn.*), "optim": {stage: optimiser state_dict},
     "rng": {"torch": uint8 tensor, "numpy": {...}, "python": [...], "generator": uint8 tensor},
     "normalizer": Normalizer.state_dict(), "config": resolved config as a JSON string,
     "history": {stage: {metric: [floats]}}}

Written atomically to ``<run dir>/checkpoints/last.pt`` (and ``final.pt`` at the end of training).
"""

from __future__ import annotations

import json
import random
from pathlib import Path

import numpy as np
import torch

from egg_agent.atomic import torch_save
from egg_agent.errors import ConfigError

FORMAT = 1


def rng_state(generator: torch.Generator | None = None) -> dict:
    kind, keys, pos, has_gauss, cached = np.random.get_state()
    state = {
        "torch": torch.get_rng_state(),
        "numpy": {"keys": torch.from_numpy(keys.astype(np.int64)), "pos": int(pos), "has_gauss": int(has_gauss), "cached": float(cached)},
        "python": _py_state_to_list(random.getstate()),
    }
    if generator is not None:
        state["generator"] = generator.get_state()
    return state


def set_rng_state(state: dict, generator: torch.Generator | None = None) -> None:
    torch.set_rng_state(state["torch"])
    n = state["numpy"]
    np.random.set_state(("MT19937", n["keys"].numpy().astype(np.uint32), n["pos"], n["has_gauss"], n["cached"]))
    random.setstate(_py_state_from_list(state["python"]))
    if generator is not None and "generator" in state:
        generator.set_state(state["generator"])


def _py_state_to_list(st):
    version, internal, gauss = st
    return [version, list(internal), gauss]


def _py_state_from_list(lst):
    version, internal, gauss = lst
    return (version, tuple(internal), gauss)


def save(path: Path, **payload) -> Path:
    payload.setdefault("format", FORMAT)
    torch_save(payload, path)
    return path


def find_policy(path: str | Path, choice: str = "selected") -> Path:
    """The checkpoint ``evaluate`` runs: a file as given; in a run dir the rollout-selected
    ``checkpoints/best.pt`` (``choice="selected"``, where ``train.select`` wrote one), else :func:`find`."""
    p = Path(path)
    if choice == "selected" and p.is_dir() and (p / "checkpoints" / "best.pt").is_file():
        return p / "checkpoints" / "best.pt"
    return find(p)


def find(path: str | Path) -> Path:
    """A checkpoint file, or the newest one in a run dir (``checkpoints/final.pt`` then ``last.pt``)."""
    p = Path(path).expanduser()
    if p.is_file():
        return p
    for name in ("checkpoints/final.pt", "checkpoints/last.pt"):
        if (p / name).is_file():
            return p / name
    raise ConfigError(f"checkpoint: expected a checkpoint file or a run dir with checkpoints/, found {str(p)!r}")


def load(path: str | Path) -> dict:
    p = find(path)
    try:
        ck = torch.load(p, map_location="cpu", weights_only=True)
    except Exception as err:  # noqa: BLE001 - any unreadable file is the user's input
        raise ConfigError(f"{p}: not a readable egg_agent checkpoint ({type(err).__name__})") from None
    if not isinstance(ck, dict) or ck.get("format") != FORMAT:
        raise ConfigError(f"{p}: not an egg_agent checkpoint (format {FORMAT} expected)")
    ck["path"] = str(p)
    return ck


def mtrnn_trained(ck: dict) -> bool:
    """Whether a checkpoint's policy network (the MTRNN, or the ``policy`` group's ACT / BC-RNN) has been
    trained at all: its policy stage finished, or is under way (a ``last.pt`` written during it). A
    ``train.stages=[cae,features]`` run's checkpoint holds CAEs and a policy at its random initialisation.
    Checkpoints without ``done_stages`` are taken as trained."""
    from egg_agent.policy.config import POLICY_NAMES

    if "done_stages" not in ck:
        return True
    return (any(p in ck["done_stages"] for p in POLICY_NAMES)
            or (ck.get("stage") in POLICY_NAMES and int(ck.get("epoch", 0)) > 0))


def config_of(ck: dict) -> dict:
    return json.loads(ck["config"])

"""``python -m egg_agent train +experiment=NAME``: the CAEs, then the MTRNN policy, on sim demos or real
logs (:mod:`egg_agent.training.trainer`)."""

from __future__ import annotations

from pathlib import Path

from omegaconf import DictConfig

from egg_agent.training.trainer import train


def run(cfg: DictConfig, run_dir: Path) -> dict:
    return train(cfg, run_dir)

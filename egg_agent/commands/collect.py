"""``python -m egg_agent collect``: demos (or a baseline) in the sim into a dataset
(:mod:`egg_agent.rollout.collect`); ``collect.out`` resumes an existing one."""

from __future__ import annotations

from pathlib import Path

from omegaconf import DictConfig

from egg_agent.rollout.collect import collect_dataset


def run(cfg: DictConfig, run_dir: Path) -> dict:
    out = Path(cfg.collect.out) if cfg.collect.out else run_dir / "dataset"
    return collect_dataset(cfg, out)

"""``python -m egg_agent report PATH``: multi-seed / ablation tables and figures from run dirs
(:mod:`egg_agent.analysis.report`)."""

from __future__ import annotations

from pathlib import Path

from omegaconf import DictConfig

from egg_agent.analysis.report import report


def run(cfg: DictConfig, run_dir: Path) -> dict:
    return report(cfg, run_dir)

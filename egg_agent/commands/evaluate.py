"""``python -m egg_agent evaluate eval.checkpoint=<train run dir | checkpoint file>``: closed-loop rollouts
of a trained policy (or ``eval.policy=expert|random|hold``) in the sim (:mod:`egg_agent.rollout.evaluate`)."""

from __future__ import annotations

from pathlib import Path

from omegaconf import DictConfig

from egg_agent.rollout.evaluate import evaluate


def run(cfg: DictConfig, run_dir: Path) -> dict:
    return evaluate(cfg, run_dir)

"""``python -m egg_agent probe probe.checkpoint=<train run> probe.demos=[<dataset>] probe.rollouts=[<evaluate run>]``:
linear probes from the policy's inputs to the scene, on the demos and on the policy's own rollouts
(:mod:`egg_agent.analysis.probes`)."""

from __future__ import annotations

from pathlib import Path

from omegaconf import DictConfig

from egg_agent.analysis.probes import run_probe


def run(cfg: DictConfig, run_dir: Path) -> dict:
    return run_probe(cfg, run_dir)

"""``python -m egg_agent demo [+experiment=NAME] [overrides]`` (``make demo``; default
``+experiment=quickstart_bc_rnn_exit_deadline``, the best recipe at the quickstart size; ``+experiment=quickstart``
is the paper's): collect -> train (CAEs + the policy) -> evaluate -> report.

Every step is the real command (``python -m egg_agent COMMAND +experiment=<experiment> ...``) in a
subprocess, each in its own run dir under the demo's run dir::

    outputs/demo/<stamp>/
        collect/   train/   evaluate/   expert/   random/   report/  (index.md, report.md, figures/)
        pipeline.json   summary.json

The policy is evaluated next to two baselines on the same episodes (same seeds): the scripted expert
(``eval.policy=expert``, an upper reference) and random smooth motion (``eval.policy=random``); neither
looks at the camera, so they run with ``env.render_images=false`` (black frames, ~15% faster).
``report`` then reads the demo folder and puts the three side by side. ``pipeline.json`` (and the
summary) hold ``experiment``, ``success_rate {policy, expert, random}``, ``egg``, ``runs`` and ``wall_s``.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig

from egg_agent.atomic import write_json
from egg_agent.errors import EggError
from egg_agent.logs import note

STEPS = ("collect", "train", "evaluate", "expert", "random", "report")


class PipelineError(EggError):
    pass


def _cmd(command: str, args: list[str], run_dir: Path, log) -> Path:
    """Run ``python -m egg_agent COMMAND args`` into ``run_dir`` (its summary.json is written last)."""
    argv = [sys.executable, "-m", "egg_agent", command, *args, f"hydra.run.dir={run_dir}"]
    log(f"$ {' '.join(argv[1:])}")
    t0 = time.time()
    proc = subprocess.run(argv, stdout=subprocess.DEVNULL, stderr=None, env=dict(os.environ))
    if proc.returncode != 0 or not (run_dir / "summary.json").is_file():
        raise PipelineError(f"demo: `{command}` failed (exit {proc.returncode}); see the messages above")
    log(f"  done in {time.time() - t0:.0f} s: {run_dir}")
    return run_dir


def run_pipeline(overrides: list[str], root: Path, steps=STEPS, log=note) -> dict:
    """Run the steps with ``overrides`` (``+experiment=...`` among them) into ``root``; returns
    ``{"dir", "index", "experiment", "success_rate": {"policy", "expert", "random"}, "egg", "runs", "wall_s"}``."""
    root = Path(root).resolve()
    root.mkdir(parents=True, exist_ok=True)
    exp = list(overrides)
    experiment = next((o.split("=", 1)[1] for o in exp if o.startswith("+experiment=")), None)
    t0 = time.time()
    dirs: dict[str, Path] = {}
    if "collect" in steps:
        dirs["collect"] = _cmd("collect", exp, root / "collect", log)
    dataset = None
    if "collect" in dirs:
        summ = json.loads((dirs["collect"] / "summary.json").read_text())
        dataset = summ.get("dataset") or str(dirs["collect"] / "dataset")
    if "train" in steps:
        extra = [f"data.paths=[{dataset}]"] if dataset else []
        dirs["train"] = _cmd("train", [*exp, *extra], root / "train", log)
    demo = [f"eval.demo_dataset={dataset}"] if dataset else []
    if "evaluate" in steps and "train" in dirs:
        dirs["evaluate"] = _cmd("evaluate", [*exp, f"eval.checkpoint={dirs['train']}", "eval.video=true", *demo],
                                root / "evaluate", log)
    for base in ("expert", "random"):
        if base in steps:
            dirs[base] = _cmd("evaluate", [*exp, f"eval.policy={base}", "eval.figures=false", "env.render_images=false"],
                              root / base, log)
    index = None
    if "report" in steps:
        rep = dirs["report"] = _cmd("report", [*exp, f"report.path={root}", "report.evaluate=false", *demo],
                                   root / "report", log)
        index = rep / "index.md"
    rates, eggs = {}, {}
    for key, name in (("evaluate", "policy"), ("expert", "expert"), ("random", "random")):
        if key in dirs:
            summ = json.loads((dirs[key] / "summary.json").read_text())
            rates[name], eggs[name] = summ["success_rate"], summ.get("egg")
    result = {"dir": str(root), "index": str(index) if index else None, "experiment": experiment,
              "success_rate": rates, "egg": eggs, "wall_s": round(time.time() - t0, 1),
              "runs": {k: str(v) for k, v in dirs.items()}}
    write_json(root / "pipeline.json", result)
    log("success rate: " + ", ".join(f"{k} {100 * v:.0f}%" for k, v in rates.items()))
    for name, egg in eggs.items():
        if egg:
            log(f"  {name}: mean doneness {egg['mean_doneness']}, raw {egg['raw']}, burnt {egg['burnt']}, "
                f"pushed out {egg['pushed_out']}, longest block {egg['max_block_cm']} cm, steps {egg['steps']}, "
                f"ends {egg['ends']}")
    log(f"wall time: {result['wall_s'] / 60:.1f} min")
    if index:
        log(f"report: {index}")
    return result


def run(cfg: DictConfig, run_dir: Path) -> dict:
    """The demo command: the command-line overrides (``+experiment=quickstart_bc_rnn_exit_deadline`` unless
    another is given, see :mod:`egg_agent.cli`) go to every step."""
    overrides = [o for o in HydraConfig.get().overrides.task if not o.startswith(("command=", "hydra."))]
    return run_pipeline(overrides, run_dir)

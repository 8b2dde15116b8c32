"""The quickstart pipeline behind ``make demo``: collect -> train (CAE + MTRNN) -> evaluate -> report.

Every step is the real command (``python -m egg_agent COMMAND +experiment=<experiment> ...``) in a
subprocess, each in its own run dir under one pipeline folder::

    outputs/demo/<stamp>/
        collect/   train/   evaluate/   expert/   random/   report/  (index.md, report.md, figures/)

The policy is evaluated next to two baselines on the same episodes (same seeds): the scripted expert
(``eval.policy=expert``, an upper reference) and a random policy (``eval.policy=random``, uniform joint
targets around the home pose); neither looks at the camera, so they run with ``env.render_images=false``
(black frames, ~15% faster). ``report`` then reads the pipeline folder and puts the three side by side.

``python -m egg_agent.pipeline [--experiment quickstart] [--out DIR] [extra hydra overrides...]`` runs it;
the last line printed is ``report: <path to index.md>``.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from datetime import datetime
from pathlib import Path

STEPS = ("collect", "train", "evaluate", "expert", "random", "report")


class PipelineError(RuntimeError):
    pass


def _cmd(command: str, args: list[str], run_dir: Path, log) -> Path:
    argv = [sys.executable, "-m", "egg_agent", command, *args, f"hydra.run.dir={run_dir}"]
    log(f"$ {' '.join(argv[1:])}")
    t0 = time.time()
    proc = subprocess.run(argv, stdout=subprocess.PIPE, stderr=None, text=True, env=dict(os.environ))
    out = proc.stdout.strip().splitlines()
    if proc.returncode != 0 or not out or not out[-1].startswith("run dir: "):
        raise PipelineError(f"`{command}` failed (exit {proc.returncode}); see the messages above")
    log(f"  done in {time.time() - t0:.0f} s: {out[-1]}")
    return Path(out[-1][len("run dir: "):])


def run_pipeline(experiment: str = "quickstart", out: str | os.PathLike | None = None, overrides: list[str] | None = None,
                 steps=STEPS, log=None) -> dict:
    """Run the pipeline; returns ``{"dir", "index", "success_rate": {"policy", "expert", "random"}, "wall_s"}``."""
    log = log or (lambda m: print(m, flush=True))
    overrides = list(overrides or [])
    stamp = datetime.now().strftime("%Y-%m-%d_%H-%M-%S")
    root = Path(out) if out else Path("outputs") / "demo" / stamp
    root = root.resolve()
    root.mkdir(parents=True, exist_ok=True)
    exp = [f"+experiment={experiment}", *overrides]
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
        rep = _cmd("report", [*exp, f"report.path={root}", "report.evaluate=false", *demo], root / "report", log)
        index = rep / "index.md"
    rates, eggs = {}, {}
    for key, name in (("evaluate", "policy"), ("expert", "expert"), ("random", "random")):
        if key in dirs:
            summ = json.loads((dirs[key] / "summary.json").read_text())
            rates[name], eggs[name] = summ["success_rate"], summ.get("egg")
    result = {"dir": str(root), "index": str(index) if index else None, "success_rate": rates, "egg": eggs,
              "wall_s": round(time.time() - t0, 1), "runs": {k: str(v) for k, v in dirs.items()}}
    with open(root / ".pipeline.json.tmp", "w") as f:
        json.dump(result, f, indent=2)
    os.replace(root / ".pipeline.json.tmp", root / "pipeline.json")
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


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m egg_agent.pipeline", description=__doc__.splitlines()[0])
    p.add_argument("--experiment", default="quickstart")
    p.add_argument("--out", default=None, help="pipeline folder (default outputs/demo/<stamp>)")
    p.add_argument("overrides", nargs="*", help="extra Hydra overrides for every step")
    a = p.parse_args(argv)
    try:
        run_pipeline(a.experiment, a.out, a.overrides)
    except PipelineError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

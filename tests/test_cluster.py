"""The cluster path: a multirun through hydra-submitit-launcher. ``submitit_local`` runs the same code path as
``submitit_slurm`` (the task function pickled, each job a separate ``submitit`` process with its own job dir)
on this machine: a real two-seed sweep of the smoke experiment."""

from __future__ import annotations

import json
import os

import pytest
from omegaconf import OmegaConf

from tests.conftest import REAL_LOGS, run_cli
from tests.fixtures.data_fixtures import SENSOR, write_log

pytest.importorskip("hydra_plugins.hydra_submitit_launcher", reason="hydra-submitit-launcher (pip install -e .[dev])")


@pytest.fixture(scope="module")
def sweep(tmp_path_factory):
    """``train -m +experiment=smoke seed=0,1 hydra/launcher=submitit_local`` from a fresh directory. The smoke
    experiment trains on the paper's train log; where shared/ is missing, on a small log in the same format
    written here (the sweep needs some real-log-format data, not the paper's)."""
    cwd = tmp_path_factory.mktemp("cluster")
    data, steps = [], 529  # the paper's train log: 529 steps
    if not (REAL_LOGS / "train_normal_4_1" / SENSOR).is_file():
        write_log(cwd / "written_log", T=24, images=False)
        data, steps = [f"data.paths=['{cwd / 'written_log'}']"], 24
    r = run_cli("train", "-m", "+experiment=smoke", "seed=0,1", "hydra/launcher=submitit_local",
                "hydra.launcher.timeout_min=10", *data, cwd=cwd, timeout=600,
                env={"OMP_NUM_THREADS": "1"})  # two jobs side by side: one thread each
    assert r.returncode == 0, f"exit {r.returncode}\nstdout:\n{r.stdout[-3000:]}\nstderr:\n{r.stderr[-3000:]}"
    return r, steps


def test_submitit_local_two_seed_sweep(sweep):
    r, steps = sweep
    root = r.run_dir  # the last stdout line: "run dir: <sweep dir>"
    assert root.is_dir() and root.parent.name == "train" and root.parent.parent.name == "multirun"
    jobs = sorted(p for p in root.iterdir() if p.is_dir() and not p.name.startswith("."))
    assert [p.name for p in jobs] == ["0_+experiment-smoke_seed-0", "1_+experiment-smoke_seed-1"]

    # it went through submitit: the launcher in the sweep's config, one submitit job (own process) per point
    multirun = OmegaConf.load(root / "multirun.yaml")
    assert multirun.hydra.launcher._target_.endswith("submitit_launcher.LocalLauncher")
    assert multirun.hydra.launcher.timeout_min == 10
    results = sorted(root.glob(".submitit/*/*_result.pkl"))
    assert len(results) == 2, sorted(str(p.relative_to(root)) for p in root.glob(".submitit/**/*"))
    logs = [p.read_text() for p in root.glob(".submitit/*/*_log.out")]
    assert len(logs) == 2 and all("Job completed successfully" in t for t in logs)

    summaries = []
    for job in jobs:
        cfg = OmegaConf.load(job / ".hydra" / "config.yaml")
        hydra_cfg = OmegaConf.load(job / ".hydra" / "hydra.yaml")
        assert hydra_cfg.hydra.runtime.choices["hydra/launcher"] == "submitit_local"
        s = json.loads((job / "summary.json").read_text())
        assert s["name"] == "smoke" and s["seed"] == cfg.seed and s["steps"] == steps
        assert s["stages"] == ["cae", "features", "mtrnn"] and s["epochs"]["mtrnn"] == 4
        total = s["final_loss"]["mtrnn"]["total"]
        assert isinstance(total, float) and 0 < total < 10
        ck = s["checkpoint"]
        assert os.path.isfile(ck) and ck.startswith(str(job)) and ck.endswith("final.pt")
        summaries.append(s)
    assert [s["seed"] for s in summaries] == [0, 1]
    # the seed reached each job: different initialisations, different losses
    assert summaries[0]["final_loss"]["mtrnn"]["total"] != summaries[1]["final_loss"]["mtrnn"]["total"]


def test_report_needs_evaluations_of_a_train_sweep(sweep, tmp_path):
    """``report`` finds both submitit job dirs, but a train-only sweep has nothing to aggregate without sim
    evaluations: with ``report.evaluate=false`` it says so (one note per job dir) and exits 2 (documented:
    egg_agent/analysis/report.py)."""
    root = sweep[0].run_dir
    r = run_cli("report", str(root), "report.figures=false", "report.evaluate=false", cwd=tmp_path, timeout=300)
    assert r.returncode == 2, r.stderr[-3000:]
    for job in ("0_+experiment-smoke_seed-0", "1_+experiment-smoke_seed-1"):
        assert f"{root / job}: no evaluation (report.evaluate=false), skipped" in r.stderr
    assert r.stderr.strip().splitlines()[-1] == (
        f"error: report.path: no evaluations under '{root}' (and report.evaluate=false)")

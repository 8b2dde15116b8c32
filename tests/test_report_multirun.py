"""``report`` on a real Hydra multirun of two tiny training seeds: evaluates each checkpoint once (cached in
the job dirs), aggregates mean/sd over seeds, writes the tables, figures and index.md."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from tests.helpers import TINY_ENV

REPORT_EVAL = ["eval.ingredients=[plain]", "eval.heats=[190]", "eval.trials=2", "eval.progress=false"]


@pytest.mark.slow
def test_report_aggregates_two_seed_multirun(cli, real_logs, tmp_path):
    tr = cli("train", "+experiment=smoke", "seed=0,1", f"data.cache_dir={tmp_path / 'feature cache'}", "-m")
    assert tr.returncode == 0, tr.stderr[-3000:]
    sweep = tr.run_dir
    jobs = sorted(p.parent for p in sweep.glob("*/summary.json"))
    # job dirs sit right under the sweep dir, named by the overrides that vary (not by the path given),
    # in characters an unquoted override value may hold (the last report call below passes one as it is)
    assert len(jobs) == 2 and [j.name for j in jobs] == ["0_+experiment-smoke_seed-0", "1_+experiment-smoke_seed-1"]

    rep = cli("report", f"report.path={sweep}", *TINY_ENV, *REPORT_EVAL)
    assert rep.returncode == 0, rep.stderr[-3000:]
    s = rep.summary
    exp = s["experiments"]["smoke"]
    assert exp["seeds"] == [0, 1] and s["evaluations"] == 2
    rates = []
    for job in jobs:
        evals = list(job.glob("evaluation-*/summary.json"))
        assert len(evals) == 1
        es = json.loads(evals[0].read_text())
        assert es["episodes"] == 2 and es["experiment"] == "smoke"
        rates.append(es["success_rate"])
    assert exp["success_rate"]["mean"] == pytest.approx(sum(rates) / 2)
    assert exp["success_rate"]["n"] == 2
    md = Path(s["report_md"]).read_text()
    assert "Ablations side by side" in md and "## smoke" in md and "plain@190" in md
    index = Path(s["index"]).read_text()
    assert s["figures"], "no figures"
    for name, p in s["figures"].items():
        p = Path(p)
        assert p.is_file() and p.stat().st_size > 1000, name
        assert p.name in index
    # a second report with the same eval settings reuses the cached evaluations
    rep2 = cli("report", f"report.path={sweep}", *TINY_ENV, *REPORT_EVAL, "report.figures=false")
    assert rep2.returncode == 0, rep2.stderr[-3000:]
    assert "evaluating" not in rep2.stderr
    assert rep2.summary["experiments"]["smoke"]["success_rate"] == exp["success_rate"]
    # one job dir, passed unquoted, is a report source of its own (its cached evaluation)
    rep3 = cli("report", f"report.path={jobs[0]}", *TINY_ENV, *REPORT_EVAL, "report.figures=false")
    assert rep3.returncode == 0, rep3.stderr[-3000:]
    assert "evaluating" not in rep3.stderr and rep3.summary["evaluations"] == 1


def test_report_without_path_is_one_line(tmp_path):
    from omegaconf import OmegaConf

    from egg_agent.commands import report
    from egg_agent.errors import ConfigError

    cfg = OmegaConf.create({"report": {"path": None, "figures": False, "evaluate": False, "out": None}})
    with pytest.raises(ConfigError, match="report.path"):
        report.run(cfg, tmp_path)
    cfg.report.path = str(tmp_path)
    with pytest.raises(ConfigError, match="no train or evaluate run dirs"):
        report.run(cfg, tmp_path / "out")


def test_feedback_override_evaluation_is_its_own_row(tmp_path):
    """An evaluation with ``eval.feedback`` set is not taken as the trained policy's: ``report`` lists it
    under its own label; the train run is matched only to a plain evaluation of its checkpoint (with
    ``report.evaluate=false`` and none on disk, the train run is left out)."""
    from egg_agent.analysis.report import evaluations_for
    from tests.helpers import compose_train, tiny_checkpoint

    train_dir = tmp_path / "train"
    ck = tiny_checkpoint(train_dir / "checkpoints" / "final.pt", name="tiny")
    over = {"checkpoint": str(ck), "experiment": "tiny@eval.feedback(image=0.8)", "train_seed": 0,
            "feedback_override": {"image": 0.8}}
    plain = {"checkpoint": str(ck), "experiment": "tiny", "train_seed": 0, "feedback_override": {}}
    train = {"command": "train", "dir": train_dir, "name": "tiny", "seed": 0, "summary": {}}
    cfg = compose_train("report.evaluate=false")
    ev_over = {"command": "evaluate", "dir": tmp_path / "ev_over", "name": "x", "seed": 0, "summary": over}
    ev_plain = {"command": "evaluate", "dir": tmp_path / "ev_plain", "name": "x", "seed": 0, "summary": plain}
    items = evaluations_for(cfg, [train, ev_over], tmp_path)
    assert [(i["experiment"], i["train_dir"]) for i in items] == [("tiny@eval.feedback(image=0.8)", None)]
    items = evaluations_for(cfg, [train, ev_over, ev_plain], tmp_path)
    assert sorted((i["experiment"], i["train_dir"] is not None) for i in items) == [
        ("tiny", True), ("tiny@eval.feedback(image=0.8)", False)]


def test_report_skips_a_train_run_without_an_mtrnn(tmp_path, capsys):
    """A CAE-only train run (``train.stages=[cae,features]``, the run ablations take ``train.cae_from``
    from) is skipped with a note, not evaluated, even with ``report.evaluate=true``."""
    from egg_agent.analysis.report import evaluations_for
    from tests.helpers import compose_train, tiny_checkpoint

    cae_dir = tmp_path / "cae"
    tiny_checkpoint(cae_dir / "checkpoints" / "final.pt", done_stages=("cae", "features"))
    cae_run = {"command": "train", "dir": cae_dir, "name": "tiny", "seed": 0, "summary": {"stages": ["cae", "features"]}}
    assert evaluations_for(compose_train("report.evaluate=true"), [cae_run], tmp_path) == []
    assert "trains no MTRNN" in capsys.readouterr().err
    assert not list(cae_dir.glob("evaluation-*"))

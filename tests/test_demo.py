"""``python -m egg_agent demo`` (``make demo``) end to end at a tiny size: collect -> train -> evaluate the
policy, the expert and random motion on the same seeds -> report, and ``pipeline.json``."""

from __future__ import annotations

import json

import pytest

pytestmark = pytest.mark.slow

# a small egg that cooks fast, so the expert's demo goes home within the time limit (the default recipe's exit
# detector is fitted on the demos' frames before their way home: tests/test_exit_flag.py's HOME_ENV)
TINY = ["env=fast", "env.image_size=32", "env.n_particles=24", "env.cook_speed=8.0", "env.time_limit_steps=200",
        "env.home_hold_steps=2", "env.heat_transfer_jitter=0.0", "collect.trials=1", "collect.ingredients=[plain]",
        "collect.heats=[190]", "collect.workers=1", "collect.progress=false", "train.cae_epochs=1",
        "train.mtrnn_epochs=3", "policy.bc_rnn.epochs=2", "policy.bc_rnn.hidden_size=16", "train.progress=false",
        "eval.ingredients=[plain]", "eval.heats=[190]", "eval.trials=1", "eval.workers=1", "eval.progress=false",
        "report.figures=false"]


def test_demo_runs_the_quickstart_pipeline(cli):
    r = cli("demo", *TINY)
    assert r.returncode == 0, r.stderr[-3000:]
    p = json.loads((r.run_dir / "pipeline.json").read_text())
    assert p["experiment"] == "quickstart_bc_rnn_exit_deadline"  # the default experiment of `demo`
    train = json.loads((r.run_dir / "train" / "summary.json").read_text())
    assert train["policy"] == "bc_rnn" and train["exit_detector"]["deadline_step"] > 0
    assert set(p["success_rate"]) == {"policy", "expert", "random"}
    assert set(p["runs"]) == {"collect", "train", "evaluate", "expert", "random", "report"}
    for name in ("evaluate", "expert", "random"):
        s = json.loads((r.run_dir / name / "summary.json").read_text())
        assert s["episodes"] == 1 and s["by_condition"].keys() == {"plain@190"}
    seeds = {json.loads((r.run_dir / n / "episodes.jsonl").read_text().splitlines()[0])["seed"]
             for n in ("evaluate", "expert", "random")}
    assert seeds == {1_000_000}  # the three on the same test seed
    assert (r.run_dir / "report" / "index.md").is_file()
    assert r.summary["success_rate"] == p["success_rate"] and p["wall_s"] > 0

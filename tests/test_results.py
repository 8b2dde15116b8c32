"""The headline results are regenerable: the table in docs/results.md equals the one ``report`` makes from
the committed summaries under results/; the table maths on a results folder of its own."""

from __future__ import annotations

import json

import pytest

from egg_agent.analysis.results import BEGIN, END, results_block, results_table, write_results_block
from egg_agent.errors import DataError
from tests.conftest import ROOT


def test_committed_results_table_is_regenerated_from_results():
    assert (ROOT / "results").is_dir() and any((ROOT / "results").iterdir())
    assert results_block(ROOT / "docs" / "results.md") == results_table(ROOT / "results")


def _summary(ok, n, seed, ends, gap=None, failures=None):
    return {"experiment": "x", "train_seed": seed, "episodes": n, "successes": ok, "success_rate": ok / n,
            "egg": {"ends": ends, "home_gap_rad_not_home": gap}, "test_seeds": [1_000_000, 1_000_001],
            "by_condition": {"plain@180": {"success": ok, "trials": n, "failures": failures or {}}}}


def test_results_table_pools_a_seeds_parts_and_writes_the_block(tmp_path, cli):
    row = tmp_path / "results" / "x-row"
    row.mkdir(parents=True)
    (row / "seed0.json").write_text(json.dumps(_summary(2, 8, 0, {"home": 8})))
    (row / "seed0-more.json").write_text(json.dumps(_summary(4, 8, 0, {"home": 6, "timeout": 2}, gap=0.1,
                                                            failures={"raw": 2, "timeout": 2})))
    (row / "seed1.json").write_text(json.dumps(_summary(0, 16, 1, {"timeout": 16}, gap=0.2,
                                                        failures={"timeout": 16, "burn": 9, "block": 12})))
    (row / "command.txt").write_text("python -m egg_agent evaluate ...\n")
    table = results_table(tmp_path / "results")
    line = [x for x in table.splitlines() if x.startswith("| x-row")][0]
    assert "6/16, 0/16" in line and "**19% ± 27**" in line and "| 32 |" in line and "18 timeout, 14 home" in line
    assert "not home: 0.15 rad from home at the nearest" in line
    # the egg's failure reasons pooled over the summaries; the ends (timeout) are not counted twice
    assert "18 timeout, 14 home; failed on: 12 block, 9 burn, 2 raw; not home" in line
    md = tmp_path / "results.md"
    md.write_text(f"# R\n\n{BEGIN}\nold\n{END}\n\nrest\n")
    r = cli("report", str(tmp_path / "results"), f"report.results_md={md}")
    assert r.returncode == 0, r.stderr[-2000:]
    assert results_block(md) == table and md.read_text().endswith("\n\nrest\n")
    probes = tmp_path / "results" / "x-probe"  # a probe summary beside the rows: no row of its own, nor in one
    probes.mkdir()
    (probes / "probe.json").write_text(json.dumps({"probe": {"doneness": {}}, "demos": {}}))
    (row / "probe.json").write_text(json.dumps({"probe": {"doneness": {}}, "demos": {}}))
    assert results_table(tmp_path / "results") == table
    (row / "bad.json").write_text("{}")
    with pytest.raises(DataError, match="bad.json: neither an evaluate summary"):
        results_table(tmp_path / "results")
    with pytest.raises(DataError, match="no .* block"):
        write_results_block(tmp_path / "nothing.md" if (tmp_path / "nothing.md").write_text("x") else md, table)


def test_real_log_rows_make_a_next_step_table(tmp_path):
    """Train summaries with next_step_mse (the real logs) are rows of their own table: mean ± sd over seeds
    of the model, beside hold, on the training and the held-out log; a row mixing kinds is an error."""
    row = tmp_path / "results" / "logs"
    row.mkdir(parents=True)
    for seed, motor in ((0, 0.01), (1, 0.03)):
        mse = {"model": {"motor": motor, "torque": 0.1}, "hold": {"motor": 0.05, "torque": 0.2}}
        (row / f"seed{seed}.json").write_text(json.dumps({"name": "real_logs", "seed": seed,
                                                          "next_step_mse": {"train": mse, "eval": mse}}))
    table = results_table(tmp_path / "results")
    lines = [x for x in table.splitlines() if x.startswith("| logs")]
    assert len(lines) == 4
    model_train = [x for x in lines if "| training | model |" in x][0]
    assert "0.0200 ± 0.0141" in model_train and "0.1000 ± 0.0000" in model_train and model_train.endswith("| 2 |")
    assert [x for x in lines if "| held-out | hold |" in x][0].count("0.0500") == 1
    (row / "e.json").write_text(json.dumps(_summary(1, 2, 0, {"home": 2})))
    with pytest.raises(DataError, match="mixes"):
        results_table(tmp_path / "results")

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


def _summary(ok, n, seed, ends):
    return {"experiment": "x", "train_seed": seed, "episodes": n, "successes": ok, "success_rate": ok / n,
            "egg": {"ends": ends}, "test_seeds": [1_000_000, 1_000_001]}


def test_results_table_pools_a_seeds_parts_and_writes_the_block(tmp_path, cli):
    row = tmp_path / "results" / "x-row"
    row.mkdir(parents=True)
    (row / "seed0.json").write_text(json.dumps(_summary(2, 8, 0, {"home": 8})))
    (row / "seed0-more.json").write_text(json.dumps(_summary(4, 8, 0, {"home": 6, "timeout": 2})))
    (row / "seed1.json").write_text(json.dumps(_summary(0, 16, 1, {"timeout": 16})))
    (row / "command.txt").write_text("python -m egg_agent evaluate ...\n")
    table = results_table(tmp_path / "results")
    line = [x for x in table.splitlines() if x.startswith("| x-row")][0]
    assert "6/16, 0/16" in line and "**19% ± 27**" in line and "| 32 |" in line and "18 timeout, 14 home" in line
    md = tmp_path / "results.md"
    md.write_text(f"# R\n\n{BEGIN}\nold\n{END}\n\nrest\n")
    r = cli("report", str(tmp_path / "results"), f"report.results_md={md}")
    assert r.returncode == 0, r.stderr[-2000:]
    assert results_block(md) == table and md.read_text().endswith("\n\nrest\n")
    (row / "bad.json").write_text("{}")
    with pytest.raises(DataError, match="bad.json: not an evaluate summary"):
        results_table(tmp_path / "results")
    with pytest.raises(DataError, match="no .* block"):
        write_results_block(tmp_path / "nothing.md" if (tmp_path / "nothing.md").write_text("x") else md, table)

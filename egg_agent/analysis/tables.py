"""Success tables in the paper's form (Tables III and IV) from episode records.

Rows are heat settings, columns ingredients, cells ``successes/trials`` with the failure reasons of the
failed trials in brackets below (a reason counted once per failed episode; ``block x2`` when two episodes
failed with it); a total column and a total row.
"""

from __future__ import annotations

from collections import Counter, OrderedDict

from egg_agent.rollout.episodes import condition_label as condition_name
from egg_agent.rollout.episodes import tally_by_condition


def by_condition(records: list[dict]) -> OrderedDict:
    """``{"<ingredient>@<heat>": {"success", "trials", "failures": {reason: n}}}`` in record order."""
    return OrderedDict(tally_by_condition((r["ingredient"], r["heat"], r["success"], r.get("reasons"))
                                          for r in records))


def _reasons(counter: dict) -> str:
    if not counter:
        return ""
    parts = [f"{k} x{v}" if v > 1 else k for k, v in sorted(counter.items(), key=lambda kv: (-kv[1], kv[0]))]
    return "(" + ", ".join(parts) + ")"


def success_table(records: list[dict], title: str = "Success rate") -> dict:
    """The table as JSON (``rows``: one per heat + total, ``columns``: ingredients + total) and markdown."""
    ings = list(OrderedDict.fromkeys(r["ingredient"] for r in records))
    heats = list(OrderedDict.fromkeys(int(round(float(r["heat"]))) for r in records))
    cond = by_condition(records)

    def cell(ks):
        s = sum(cond[k]["success"] for k in ks if k in cond)
        n = sum(cond[k]["trials"] for k in ks if k in cond)
        fails: Counter = Counter()
        for k in ks:
            if k in cond:
                fails.update(cond[k]["failures"])
        return {"success": s, "trials": n, "failures": dict(fails)}

    rows = []
    for h in heats:
        cells = {i: cell([condition_name(i, h)]) for i in ings}
        cells["total"] = cell([condition_name(i, h) for i in ings])
        rows.append({"heat": h, "cells": cells})
    tot = {i: cell([condition_name(i, h) for h in heats]) for i in ings}
    tot["total"] = cell(list(cond))
    rows.append({"heat": "total", "cells": tot})
    table = {"title": title, "columns": [*ings, "total"], "rows": rows}
    table["markdown"] = table_markdown(table)
    return table


def table_markdown(table: dict) -> str:
    cols = table["columns"]
    head = "| heat | " + " | ".join(cols) + " |"
    sep = "|---|" + "---|" * len(cols)
    lines = [f"**{table['title']}**", "", head, sep]
    for row in table["rows"]:
        h = f"{row['heat']} °C" if row["heat"] != "total" else "total"
        cells = []
        for c in cols:
            x = row["cells"][c]
            r = _reasons(x["failures"])
            cells.append(f"{x['success']}/{x['trials']}" + (f" {r}" if r else ""))
        lines.append(f"| {h} | " + " | ".join(cells) + " |")
    lines += ["", "( ): reasons of failure (one count per failed trial and reason)"]
    return "\n".join(lines) + "\n"

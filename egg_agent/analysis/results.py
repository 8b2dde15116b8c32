"""The headline results table, regenerated from committed ``summary.json`` files (``results/``).

Layout: one folder per row, ``results/<row>/``, holding the ``evaluate`` summaries of that row (or, for
the real robot logs, ``train`` summaries with ``next_step_mse``: a second table) (one or more per training seed: ``seed<k>[-<part>].json``; the parts of one seed -- evaluations on further test
seeds -- are pooled; a baseline has no training seed) and ``command.txt``, the commands that made them. :func:`results_table` aggregates each row (success per seed, mean +- sd over seeds, how the
episodes ended) into a markdown table; :func:`write_results_block` puts it between the
``<!-- results:begin -->`` / ``<!-- results:end -->`` markers of a markdown file (``docs/results.md``):
``python -m egg_agent report results/ report.results_md=docs/results.md``.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

from egg_agent.atomic import write_text
from egg_agent.errors import DataError

BEGIN, END = "<!-- results:begin -->", "<!-- results:end -->"


def _mean_sd(xs: list[float]) -> tuple[float, float]:
    m = sum(xs) / len(xs)
    sd = math.sqrt(sum((x - m) ** 2 for x in xs) / (len(xs) - 1)) if len(xs) > 1 else 0.0
    return m, sd


def _successes(s: dict) -> int:
    return int(s.get("successes", round(s["success_rate"] * s["episodes"])))


def load_rows(results_dir: Path) -> list[dict]:
    """``[{"row", "summaries": [...], "command"}]`` for every row folder, in name order."""
    rows = []
    for d in sorted(p for p in Path(results_dir).iterdir() if p.is_dir()):
        summaries = []
        for f in sorted(d.glob("*.json")):
            try:
                s = json.loads(f.read_text())
            except ValueError as err:
                raise DataError(f"{f}: not a JSON summary ({err})") from None
            kind = summary_kind(s)
            if kind == "probe":  # a `probe` summary: cited in docs/results.md, not a row of the table
                continue
            if kind is None:
                raise DataError(f"{f}: neither an evaluate summary (success_rate, episodes) nor a train summary "
                                "with next_step_mse")
            summaries.append(s)
        if not summaries:
            continue
        kinds = {summary_kind(x) for x in summaries}
        if len(kinds) > 1:
            raise DataError(f"{d}: mixes evaluate and train summaries in one row")
        cmd = d / "command.txt"
        rows.append({"row": d.name, "kind": kinds.pop(), "summaries": summaries,
                     "command": cmd.read_text().strip() if cmd.is_file() else ""})
    return rows


def summary_kind(s: dict) -> str | None:
    """``"evaluate"`` (closed-loop success), ``"next_step"`` (a train summary with ``next_step_mse``: the
    real logs' open-loop prediction error), ``"probe"`` (a ``probe`` summary, kept beside the rows it
    explains and left out of the tables), or None."""
    if isinstance(s, dict) and "success_rate" in s and "episodes" in s:
        return "evaluate"
    if isinstance(s, dict) and isinstance(s.get("next_step_mse"), dict):
        return "next_step"
    if isinstance(s, dict) and isinstance(s.get("probe"), dict):
        return "probe"
    return None


def next_step_table(rows: list[dict]) -> list[str]:
    """Rows of train summaries: the next-step MSE per modality (normalised units), mean ± sd over the
    training seeds, against holding the last value, on the training log and on the held-out log."""
    mods = ["motor", "torque", "tactile", "image"]
    lines = ["| row | experiment | log | predictor | " + " | ".join(mods) + " | seeds |",
             "|---|---|---|---|" + "---|" * len(mods) + "---|"]
    for r in rows:
        ss = r["summaries"]
        exp = ss[0].get("name", "")
        for split, label in (("train", "training"), ("eval", "held-out")):
            parts = [s["next_step_mse"].get(split) for s in ss]
            if not all(parts):
                continue
            for pred in ("model", "hold"):
                cells = []
                for m in mods:
                    xs = [float(p[pred][m]) for p in parts if m in p.get(pred, {})]
                    if not xs:
                        cells.append("")
                        continue
                    mu, sd = _mean_sd(xs)
                    cells.append(f"{mu:.4f}" + (f" ± {sd:.4f}" if len(xs) > 1 and pred == "model" else ""))
                lines.append(f"| {r['row']} | `{exp}` | {label} | {pred} | " + " | ".join(cells) + f" | {len(ss)} |")
    return lines


def _egg_failures(ss: list[dict], skip: set) -> list[tuple[str, int]]:
    """The failure reasons of the summaries' episodes (``by_condition[*].failures``) other than the ends
    in ``skip`` (time limit, torque limit: already counted as ends), most frequent first."""
    n: dict = {}
    for s in ss:
        for cond in (s.get("by_condition") or {}).values():
            for k, v in (cond.get("failures") or {}).items():
                if k not in skip:
                    n[k] = n.get(k, 0) + int(v)
    return sorted(n.items(), key=lambda kv: (-kv[1], kv[0]))


def results_table(results_dir: Path) -> str:
    """The markdown table of the rows under ``results_dir``."""
    lines = ["| row | experiment | success per training seed | mean ± sd over seeds | episodes | how they end | test seeds |",
             "|---|---|---|---|---|---|---|"]
    cmds = []
    rows = load_rows(results_dir)
    for r in rows:
        if r["kind"] != "evaluate":
            continue
        ss = r["summaries"]
        by_seed: dict = {}
        for s in ss:  # the evaluations of one training seed pooled
            k, n_ok = by_seed.get(s.get("train_seed"), (0, 0)), _successes(s)
            by_seed[s.get("train_seed")] = (k[0] + int(s["episodes"]), k[1] + n_ok)
        per = [f"{ok}/{n}" for n, ok in by_seed.values()]
        m, sd = _mean_sd([100.0 * ok / n for n, ok in by_seed.values()])
        n = sum(int(s["episodes"]) for s in ss)
        ends: dict = {}
        for s in ss:
            for k, v in ((s.get("egg") or {}).get("ends") or {}).items():
                ends[k] = ends.get(k, 0) + int(v)
        how = ", ".join(f"{v} {k}" for k, v in sorted(ends.items(), key=lambda kv: (-kv[1], kv[0])))
        why = _egg_failures(ss, skip=set(ends))
        if why:  # what was wrong with the egg (an episode can fail on several: a burnt block that timed out)
            how += "; failed on: " + ", ".join(f"{v} {k}" for k, v in why)
        gaps = [float(g) for s in ss if (g := (s.get("egg") or {}).get("home_gap_rad_not_home")) is not None]
        if gaps:  # how near home the episodes that did not end there came (a stalled exit: just over 0.08)
            how += f"; not home: {sum(gaps) / len(gaps):.2f} rad from home at the nearest"
        seeds = sorted({int(x) for s in ss for x in (s.get("test_seeds") or [])})
        seed_txt = f"{seeds[0]:,}–{seeds[-1]:,}" if seeds else ""
        exp = ss[0].get("experiment") or ss[0].get("name", "")
        rate = f"**{m:.0f}% ± {sd:.0f}**" if len(by_seed) > 1 else f"**{m:.0f}%** (one seed)"
        lines.append(f"| {r['row']} | `{exp}` | {', '.join(per)} | {rate} | {n} | {how} | {seed_txt} |")
    ns = [r for r in rows if r["kind"] == "next_step"]
    if ns:
        lines += ["", "Real robot logs, next-step prediction error (MSE, normalised units; `hold` = the last value):", "",
                  *next_step_table(ns)]
    for r in rows:
        if r["command"]:
            cmds.append(f"- `{r['row']}`:\n" + "\n".join(f"  `{c}`" for c in r["command"].splitlines() if c.strip()))
    return "\n".join(lines + ([""] + ["Commands:"] + cmds if cmds else [])) + "\n"


def write_results_block(md_path: Path, table: str) -> None:
    """Replace the block between the markers of ``md_path`` by ``table`` (atomically)."""
    md_path = Path(md_path)
    text = md_path.read_text()
    if BEGIN not in text or END not in text:
        raise DataError(f"{md_path}: no {BEGIN} ... {END} block to fill")
    head, rest = text.split(BEGIN, 1)
    _, tail = rest.split(END, 1)
    write_text(md_path, f"{head}{BEGIN}\n{table}{END}{tail}")


def results_block(md_path: Path) -> str:
    """The table currently between the markers of ``md_path``."""
    text = Path(md_path).read_text()
    return text.split(BEGIN, 1)[1].split(END, 1)[0].lstrip("\n")

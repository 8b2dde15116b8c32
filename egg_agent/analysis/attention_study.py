"""Where the attention goes (paper, Fig. 9; issue 20): per-modality attention against the scene.

The paper reads its Fig. 9 as the gate leaning on vision while the arm hides the pan less, and on force
and touch as the egg changes. From evaluation rollouts run with ``eval.scene_measures=true`` (per-step
``pan_occlusion``: the fraction of the pan the arm and turner hide in the head camera, and ``doneness``:
the egg's mean doneness, docs/sim.md "Scene measures") and the per-step gate A[t] [T, D], this module
gives, per modality (A averaged over the modality's IO dims), the Pearson correlation with each measure
over all steps of the saved episodes (:func:`attention_scene_stats`); the figure of binned means is
:func:`egg_agent.analysis.figures.attention_scene_figure`.
"""

from __future__ import annotations

import numpy as np

MEASURES = ("pan_occlusion", "doneness")


def pooled_scene(episodes, layout) -> dict[str, np.ndarray] | None:
    """Per-step ``{modality: mean A, "pan_occlusion", "doneness"}`` over the episodes that have all three
    (non-finite steps dropped); None if none has."""
    cols: dict[str, list] = {}
    for _, a in episodes:
        att = a.get("attention")
        if att is None or any(a.get(m) is None for m in MEASURES):
            continue
        n = min(len(att), *(len(a[m]) for m in MEASURES))
        for m, lo, hi in layout:
            cols.setdefault(m, []).append(np.asarray(att[:n, lo:hi], np.float64).mean(1))
        for m in MEASURES:
            cols.setdefault(m, []).append(np.asarray(a[m][:n], np.float64).reshape(n, -1)[:, 0])
    if not cols:
        return None
    out = {k: np.concatenate(v) for k, v in cols.items()}
    ok = np.all([np.isfinite(v) for v in out.values()], axis=0)
    return {k: v[ok] for k, v in out.items()}


def pearson(x: np.ndarray, y: np.ndarray) -> float | None:
    if len(x) < 3 or np.std(x) < 1e-12 or np.std(y) < 1e-12:
        return None  # a constant series (e.g. A == 1 without the gate) has no correlation
    return round(float(np.corrcoef(x, y)[0, 1]), 4)


def attention_scene_stats(episodes, layout) -> dict | None:
    """``{"steps": n, "episodes": k, "correlation": {measure: {modality: r | None}}, "mean": {modality:
    mean A}, "measure_mean": {measure: mean}}`` over ``episodes`` ([(record, arrays)]); None without the
    scene measures."""
    pool = pooled_scene(episodes, layout)
    if pool is None:
        return None
    mods = [m for m, _, _ in layout]
    return {
        "steps": int(len(pool[MEASURES[0]])),
        "episodes": sum(1 for _, a in episodes if a.get("attention") is not None and all(a.get(m) is not None for m in MEASURES)),
        "correlation": {meas: {m: pearson(pool[m], pool[meas]) for m in mods} for meas in MEASURES},
        "mean": {m: round(float(pool[m].mean()), 5) if len(pool[m]) else None for m in mods},
        "measure_mean": {meas: round(float(pool[meas].mean()), 4) if len(pool[meas]) else None for meas in MEASURES},
    }


def correlation_markdown(stats_by_name: dict[str, dict]) -> str:
    """A report table: rows experiment x measure, columns the modalities, cells Pearson r."""
    mods = list(dict.fromkeys(m for s in stats_by_name.values() for m in s["mean"]))
    lines = ["## Where the attention goes (Fig. 9: Pearson r of per-modality attention with the scene)", "",
             "| experiment | measure | steps | " + " | ".join(mods) + " |", "|---|---|---|" + "---|" * len(mods)]
    for name, s in stats_by_name.items():
        for meas in MEASURES:
            cells = [s["correlation"][meas].get(m) for m in mods]
            lines.append(f"| {name} | {meas} | {s['steps']} | "
                         + " | ".join("–" if c is None else f"{c:+.2f}" for c in cells) + " |")
    lines += ["", "pan_occlusion: fraction of the pan hidden by the arm/turner in the head camera; doneness: the "
              "egg's mean doneness (eval.scene_measures, docs/sim.md). – : a constant series (no gate) or no data.", ""]
    return "\n".join(lines)

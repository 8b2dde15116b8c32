"""Reports (``python -m egg_agent report report.path=<dir>``): multi-seed / ablation tables and the paper's figures.

``report.path`` is a Hydra multirun dir (``outputs/multirun/train/<stamp>``: one job dir per
experiment x seed, each with ``.hydra/``, ``summary.json`` and ``checkpoints/``), a single train or
evaluate run dir, or any folder holding such run dirs (searched recursively).

How evaluations are found (documented design):

* an ``evaluate`` run found under the path counts for the train run whose checkpoint it evaluated (its
  experiment and seed come from the checkpoint's config);
* a ``train`` run without one is evaluated once, in-process, with this command's ``eval`` and ``env``
  settings (``report.evaluate=true``; e.g. ``eval.trials=2 eval.workers=2``), into
  ``<train run>/evaluation-<key>/`` where ``<key>`` hashes the eval + env settings; a later report with
  the same settings reuses it, other settings evaluate again beside it;
* a train run that trains no MTRNN (``train.stages=[cae,features]``, the CAE run ablations start from with
  ``train.cae_from``) is skipped with a note: its MTRNN is at its random initialisation;
* ``evaluate`` runs of the baselines (``eval.policy=random|hold``) appear as experiments
  ``random-policy`` / ``hold-policy``.

Writes into its own run dir (or ``report.out``): ``report.md`` (one table per experiment: success rate
mean +- sd over seeds, per-condition rates, failure reasons, the pooled table in the paper's form; then
the side-by-side ablation table), ``report.json``, ``figures/*.png`` (+ the mp4 when an evaluation has
one) and ``index.md`` embedding the tables and figures.
"""

from __future__ import annotations

import json
import math
import shutil
from collections import OrderedDict
from pathlib import Path

from omegaconf import DictConfig, OmegaConf

from egg_agent.analysis.tables import success_table
from egg_agent.atomic import atomic_path, write_json, write_text
from egg_agent.errors import ConfigError
from egg_agent.logs import note
from egg_agent.policy.registry import policy_label

ORDER = ("paper", "paper_cpu", "quickstart", "smoke", "real_logs", "default")


# ------------------------------------------------------------------------------------------- discovery


def _read_json(p: Path):
    try:
        return json.loads(Path(p).read_text())
    except (OSError, ValueError):
        return None


def find_runs(root: Path) -> list[dict]:
    """Run dirs under ``root`` (itself included): ``{"dir", "command", "name", "seed", "summary"}``."""
    out = []
    cands = [root] + sorted(p.parent for p in root.rglob("summary.json") if p.parent != root)
    for d in cands:
        summ = _read_json(d / "summary.json")
        conf = d / ".hydra" / "config.yaml"
        if summ is None or not conf.is_file():
            continue
        c = OmegaConf.load(conf)
        name = str(c.get("name", "default"))
        policy = str((c.get("policy") or {}).get("name", "mtrnn"))
        m = c.get("model") or {}
        kind = str(m.get("attention_kind", "paper")) if m.get("attention", True) else None
        out.append({"dir": d, "command": str(c.get("command", "")), "name": name,
                    # a train run's row: its experiment, with the policy where it is not the MTRNN
                    "label": policy_label(name, policy, kind) if str(c.get("command", "")) == "train" else name,
                    "seed": int(c.get("seed", 0)), "summary": summ})
    return out


def _ckpt_key(p) -> str:
    try:
        return str(Path(p).resolve())
    except (OSError, TypeError):
        return str(p)


def evaluations_for(cfg: DictConfig, runs: list[dict], out_dir: Path) -> list[dict]:
    """One evaluation per trained checkpoint (found or made) plus stand-alone evaluate runs:
    ``[{"experiment", "seed", "eval_dir", "summary", "train_dir"}]``."""
    from egg_agent.rollout.evaluate import eval_key
    from egg_agent.training.checkpoint import find

    evals = [r for r in runs if r["command"] == "evaluate"]
    by_ckpt = {}
    for r in evals:
        ck = r["summary"].get("checkpoint")
        if ck and not r["summary"].get("feedback_override") and not r["summary"].get("faults"):
            # test-time feedback rates or sensor faults: a row of its own
            by_ckpt.setdefault(_ckpt_key(ck), r)
    items, used = [], set()
    key = eval_key(cfg)
    for t in [r for r in runs if r["command"] == "train"]:
        stages = t["summary"].get("stages")
        if stages is not None and "mtrnn" not in stages:
            note(f"note: {t['dir']}: trains no MTRNN (stages {list(stages)}), skipped")
            continue
        try:
            ck = find(t["dir"])
        except ConfigError:
            note(f"note: {t['dir']}: no checkpoint, skipped")
            continue
        hit = by_ckpt.get(_ckpt_key(ck))
        if hit is None:
            for alt in (ck.parent / "final.pt", ck.parent / "last.pt"):
                hit = hit or by_ckpt.get(_ckpt_key(alt))
        if hit is not None:
            used.add(str(hit["dir"]))
            items.append({"experiment": t.get("label", t["name"]), "seed": t["seed"], "eval_dir": hit["dir"], "summary": hit["summary"],
                          "train_dir": t["dir"]})
            continue
        edir = t["dir"] / f"evaluation-{key}"
        summ = _read_json(edir / "summary.json")
        if summ is None:
            if not cfg.report.evaluate:
                note(f"note: {t['dir']}: no evaluation (report.evaluate=false), skipped")
                continue
            summ = evaluate_checkpoint(cfg, ck, edir, video=not items and bool(cfg.eval.video))
        items.append({"experiment": t.get("label", t["name"]), "seed": t["seed"], "eval_dir": edir, "summary": summ, "train_dir": t["dir"]})
    for r in evals:
        if str(r["dir"]) in used:
            continue
        s = r["summary"]
        exp = s.get("experiment") or r["name"]
        seed = s.get("train_seed") if s.get("train_seed") is not None else r["seed"]
        items.append({"experiment": exp, "seed": int(seed), "eval_dir": r["dir"], "summary": s, "train_dir": None})
    return items


def evaluate_checkpoint(cfg: DictConfig, ckpt: Path, edir: Path, video: bool = False) -> dict:
    """Evaluate one checkpoint in-process with this command's eval/env settings, into ``edir`` (atomic)."""
    from egg_agent.rollout.evaluate import evaluate

    ecfg = OmegaConf.create(OmegaConf.to_container(cfg, resolve=True))
    ecfg.command = "evaluate"
    ecfg.eval.checkpoint = str(ckpt)
    ecfg.eval.figures = False
    ecfg.eval.video = video
    note(f"evaluating {ckpt} -> {edir}")
    with atomic_path(edir) as tmp:
        tmp.mkdir(parents=True)
        summ = evaluate(ecfg, tmp)
        summ = json.loads(json.dumps(summ).replace(str(tmp), str(edir)))
        write_json(tmp / "summary.json", summ)
    return summ


# ------------------------------------------------------------------------------------------- aggregation


def _records(item) -> list[dict]:
    p = Path(item["eval_dir"]) / "episodes.jsonl"
    if not p.is_file():
        return []
    return [json.loads(line) for line in p.read_text().splitlines() if line.strip()]


def mean_sd(xs: list[float]) -> tuple[float, float]:
    n = len(xs)
    if n == 0:
        return float("nan"), float("nan")
    m = sum(xs) / n
    sd = math.sqrt(sum((x - m) ** 2 for x in xs) / (n - 1)) if n > 1 else 0.0
    return m, sd


def _fmt(m: float, sd: float, n: int) -> str:
    if math.isnan(m):
        return "–"
    return f"{100 * m:.0f}% ± {100 * sd:.0f}" if n > 1 else f"{100 * m:.0f}%"


def _rate(recs) -> float | None:
    return sum(r["success"] for r in recs) / len(recs) if recs else None


def aggregate(items: list[dict]) -> OrderedDict:
    from envs import INGREDIENTS_TRAIN

    exps: dict = {}
    for it in items:
        exps.setdefault(it["experiment"], []).append(it)
    order = sorted(exps, key=lambda n: (ORDER.index(n) if n in ORDER else len(ORDER) + (1 if n.startswith(("no_", "feedback_")) else 0)
                                        + (2 if n.endswith("-policy") else 0), n))
    out: OrderedDict = OrderedDict()
    for name in order:
        seeds = sorted(exps[name], key=lambda it: it["seed"])
        per_seed = []
        pooled = []
        for it in seeds:
            recs = _records(it)
            pooled += recs
            groups = {"total": recs, "trained": [r for r in recs if r["ingredient"] in INGREDIENTS_TRAIN],
                      "untrained": [r for r in recs if r["ingredient"] not in INGREDIENTS_TRAIN]}
            conds = OrderedDict()
            for r in recs:
                conds.setdefault(r["condition"], []).append(r)
            fails: dict = {}
            for r in recs:
                if not r["success"]:
                    for reason in r.get("reasons") or ["unknown"]:
                        fails[reason] = fails.get(reason, 0) + 1
            per_seed.append({"seed": it["seed"], "eval_dir": str(it["eval_dir"]), "episodes": len(recs),
                             "rates": {g: _rate(v) for g, v in groups.items()},
                             "by_condition": {c: {"success": sum(x["success"] for x in v), "trials": len(v)} for c, v in conds.items()},
                             "failures": fails})
        conds = list(OrderedDict.fromkeys(c for s in per_seed for c in s["by_condition"]))
        agg = {}
        for g in ("total", "trained", "untrained"):
            vals = [s["rates"][g] for s in per_seed if s["rates"][g] is not None]
            m, sd = mean_sd(vals)
            agg[g] = {"mean": m, "sd": sd, "n": len(vals)}
        cond_agg = {}
        for c in conds:
            vals = [s["by_condition"][c]["success"] / s["by_condition"][c]["trials"] for s in per_seed if c in s["by_condition"]]
            m, sd = mean_sd(vals)
            cond_agg[c] = {"mean": m, "sd": sd, "n": len(vals)}
        fails: dict = {}
        for s in per_seed:
            for k, v in s["failures"].items():
                fails[k] = fails.get(k, 0) + v
        table = success_table(pooled, f"{name}: pooled over {len(per_seed)} seed(s)") if pooled else None
        out[name] = {"seeds": [s["seed"] for s in per_seed], "per_seed": per_seed, "success_rate": agg,
                     "by_condition": cond_agg, "failures": fails, "pooled_table": table, "items": seeds}
    return out


def experiment_markdown(name: str, e: dict) -> str:
    sr = e["success_rate"]
    lines = [f"## {name}", "",
             f"seeds: {', '.join(map(str, e['seeds']))}; success rate {_fmt(sr['total']['mean'], sr['total']['sd'], sr['total']['n'])}"
             f" (mean ± sd over seeds; per seed: "
             + ", ".join(f"{100 * s['rates']['total']:.0f}%" for s in e["per_seed"] if s["rates"]["total"] is not None) + ")", "",
             "| condition | success (mean ± sd) | per seed |", "|---|---|---|"]
    for c, a in e["by_condition"].items():
        per = " ".join(f"{s['by_condition'][c]['success']}/{s['by_condition'][c]['trials']}" for s in e["per_seed"] if c in s["by_condition"])
        lines.append(f"| {c} | {_fmt(a['mean'], a['sd'], a['n'])} | {per} |")
    fl = ", ".join(f"{k} x{v}" for k, v in sorted(e["failures"].items(), key=lambda kv: -kv[1])) or "none"
    lines += ["", f"failure reasons (episodes, all seeds): {fl}", ""]
    if e["pooled_table"]:
        lines += [e["pooled_table"]["markdown"], ""]
    return "\n".join(lines)


def ablation_markdown(exps: OrderedDict) -> str:
    names = list(exps)
    conds = list(OrderedDict.fromkeys(c for e in exps.values() for c in e["by_condition"]))
    head = "| | " + " | ".join(names) + " |"
    lines = ["## Ablations side by side (success rate, mean ± sd over seeds)", "", head, "|---|" + "---|" * len(names)]
    lines.append("| seeds | " + " | ".join(str(len(exps[n]["seeds"])) for n in names) + " |")
    for c in conds:
        cells = []
        for n in names:
            a = exps[n]["by_condition"].get(c)
            cells.append(_fmt(a["mean"], a["sd"], a["n"]) if a else "–")
        lines.append(f"| {c} | " + " | ".join(cells) + " |")
    for g, label in (("trained", "trained mixtures"), ("untrained", "untrained mixtures"), ("total", "**total**")):
        cells = [_fmt(exps[n]["success_rate"][g]["mean"], exps[n]["success_rate"][g]["sd"], exps[n]["success_rate"][g]["n"]) for n in names]
        if all(x == "–" for x in cells):
            continue
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    lines.append("| main failure | " + " | ".join(
        (max(exps[n]["failures"].items(), key=lambda kv: kv[1])[0] if exps[n]["failures"] else "–") for n in names) + " |")
    return "\n".join(lines) + "\n"


# ------------------------------------------------------------------------------------------- robustness


def _split_faults(name: str) -> tuple[str, str]:
    """``"<experiment>@faults(<label>)"`` -> (experiment, label); a run without faults -> (name, "")."""
    from egg_agent.rollout.faults import FAULTS_TAG

    if FAULTS_TAG in name and name.endswith(")"):
        base, label = name.split(FAULTS_TAG, 1)
        return base, label[:-1]
    return name, ""


def _egg_mean(items: list[dict], key: str) -> float | None:
    vals = [float(it["summary"]["egg"][key]) for it in items
            if (it["summary"].get("egg") or {}).get(key) is not None]
    return sum(vals) / len(vals) if vals else None


ROBUST_EGG = ("mean_doneness", "raw", "burnt")


def robustness(exps: OrderedDict) -> dict | None:
    """The robustness table (issue 20): rows the policies (experiments without their fault label), columns
    no fault + each fault set, cells the success rate (mean, sd over seeds) and the egg-state means; None
    when no evaluation has faults."""
    if not any(_split_faults(n)[1] for n in exps):
        return None
    rows: OrderedDict = OrderedDict()
    cols = [""]
    for name, e in exps.items():
        base, label = _split_faults(name)
        if label not in cols:
            cols.append(label)
        sr = e["success_rate"]["total"]
        rows.setdefault(base, {})[label] = {"success_mean": sr["mean"], "success_sd": sr["sd"], "seeds": sr["n"],
                                            **{k: _egg_mean(e["items"], k) for k in ROBUST_EGG}}
    return {"columns": ["no fault" if c == "" else c for c in cols], "rows": {
        base: {("no fault" if c == "" else c): cells.get(c) for c in cols} for base, cells in rows.items()}}


def robustness_markdown(table: dict) -> str:
    cols = table["columns"]
    lines = ["## Robustness under sensor faults (success mean ± sd over seeds; egg: doneness / raw / burnt means)", "",
             "| policy | " + " | ".join(cols) + " |", "|---|" + "---|" * len(cols)]
    for base, cells in table["rows"].items():
        out = []
        for c in cols:
            x = cells.get(c)
            if x is None:
                out.append("–")
                continue
            egg = " / ".join("–" if x[k] is None else f"{x[k]:.2f}" if k == "mean_doneness" else f"{x[k]:.1f}" for k in ROBUST_EGG)
            out.append(f"{_fmt(x['success_mean'], x['success_sd'], x['seeds'])} ({egg})")
        lines.append(f"| {base} | " + " | ".join(out) + " |")
    lines += ["", "Columns: the `eval.faults` set of the evaluation (modality:kind@start+duration); cells over the same "
              "test episodes.", ""]
    return "\n".join(lines)


def attention_scene(exps: OrderedDict) -> dict:
    """Fig. 9's correlations per experiment (pooled over its seeds' saved episodes) where the evaluations
    ran with ``eval.scene_measures``; {} otherwise."""
    from egg_agent.analysis import figures as F
    from egg_agent.analysis.attention_study import attention_scene_stats

    out = {}
    for name, e in exps.items():
        eps, layout = [], None
        for it in e["items"]:
            recs = _records(it)
            have = F.episode_arrays(Path(it["eval_dir"]), recs)
            eps += have
            if layout is None and have and have[0][1].get("attention") is not None:
                layout = _layout_of_eval(it)
        if layout is None:
            continue
        stats = attention_scene_stats(eps, layout)
        if stats is not None:
            out[name] = {"stats": stats, "episodes": eps, "layout": layout}
    return out


def _layout_of_eval(item) -> list | None:
    ck = item["summary"].get("checkpoint")
    if not ck or not Path(ck).is_file():
        return None
    from egg_agent.analysis.figures import layout_of
    from egg_agent.policy.model import checkpoint_model_config
    from egg_agent.training import checkpoint as ckpt_io

    try:
        return layout_of(checkpoint_model_config(ckpt_io.load(ck)))
    except Exception:  # noqa: BLE001 - a figure input only
        return None


# ------------------------------------------------------------------------------------------- figures


def report_figures(cfg: DictConfig, exps: OrderedDict, fdir: Path) -> dict:
    from egg_agent.analysis import figures as F
    from egg_agent.rollout.evaluate import env_config_for

    out: dict = {}
    main = None
    for name, e in exps.items():
        s = e["items"][0]["summary"]
        if s.get("attention") and main is None:
            main = name
    main = main or next((n for n, e in exps.items() if e["items"][0]["summary"].get("checkpoint")), None)
    env_cfg = env_config_for(cfg)
    if main is not None:
        it = exps[main]["items"][0]
        recs = _records(it)
        eps = F.episode_arrays(Path(it["eval_dir"]), recs)
        ck = it["summary"].get("checkpoint")
        if eps and ck:
            from egg_agent.policy.model import load_policy_checkpoint

            _, model, model_cfg, _ = load_policy_checkpoint(ck, image_input="image")
            layout = F.layout_of(model_cfg)
            r, a = next(((r, a) for r, a in eps if r["ingredient"] == "plain" and int(r["heat"]) == 180), eps[0])
            if a.get("attention") is not None:
                tag = f"{main}, {r['condition']}, episode {r['episode']}"
                out["attention over all IO dims"] = F.attention_map(a["attention"], layout, fdir / "attention_all.png", f"attention ({tag})")
                out["attention per modality"] = F.attention_by_modality(a["attention"], layout, fdir / "attention_modality.png",
                                                                        f"attention per modality ({tag})")
                p = F.attention_motor(a["attention"], layout, fdir / "attention_motor.png", f"attention on motor joints ({tag})")
                if p:
                    out["attention on the motor joints"] = p
            runs = [{"u_cs": a.get("u_cs"), "ingredient": r["ingredient"], "heat": r["heat"], "success": r["success"]} for r, a in eps]
            p = F.pca_cs(runs, fdir / "pca_cs.png", f"PCA of u_Cs ({main}, seed {it['seed']})")
            if p:
                out["PCA of Cs"] = p
            frames = {v: eps[0][1].get(f"frames_{v}") for v in ("whole", "trimmed")}
            frames = {k: v for k, v in frames.items() if v is not None}
            if frames:
                p = F.cae_reconstructions(model, frames, fdir / "cae_reconstructions.png")
                if p:
                    out["CAE reconstructions"] = p
        video = Path(it["eval_dir"]) / "video.mp4"
        if video.is_file():
            with atomic_path(fdir / "rollout_attention.mp4") as tmp:
                shutil.copyfile(video, tmp)
            out["head camera with attention bars (mp4)"] = fdir / "rollout_attention.mp4"
    # turner-tip trajectories: demos, then each experiment's policy on one condition
    all_conds = [c for e in exps.values() for c in e["by_condition"]]
    cond = "plain@190" if "plain@190" in all_conds else (all_conds[0] if all_conds else None)
    if cond:
        ing, heat = cond.split("@")
        panels = []
        demo = cfg.eval.demo_dataset or _demo_dataset_of(exps)
        if demo:
            panels.append((f"demos ({cond})", F.demo_tips(demo, env_cfg, ing, float(heat))))
        for name, e in exps.items():
            it = e["items"][0]
            tips = [a.get("turner_tip") for r, a in F.episode_arrays(Path(it["eval_dir"]), [r for r in _records(it) if r["condition"] == cond])]
            panels.append((f"{name} ({cond})", tips))
        p = F.tip_trajectories(panels, fdir / "tip_trajectories.png", **F._pan(env_cfg))
        if p:
            out["turner-tip trajectories"] = p
    return {k: str(v) for k, v in out.items()}


def _demo_dataset_of(exps) -> str | None:
    for e in exps.values():
        for it in e["items"]:
            td = it.get("train_dir")
            if td is None:
                continue
            conf = Path(td) / ".hydra" / "config.yaml"
            try:
                c = OmegaConf.load(conf)
                paths = list(c.data.paths or [])
            except Exception:  # noqa: BLE001 - a figure input only
                paths = []
            for p in paths:
                if isinstance(p, str) and "${" not in p and Path(p).is_dir() and ((Path(p) / "meta.json").is_file()
                                                                                or (Path(p) / "dataset" / "meta.json").is_file()):
                    return p
    return None


# ------------------------------------------------------------------------------------------- command


def report(cfg: DictConfig, run_dir: Path) -> dict:
    """The ``report`` command's work (module docstring); returns the summary."""
    r = cfg.report
    if not r.path:
        raise ConfigError("report.path: expected a multirun dir or run dirs (train/evaluate), got none "
                          "(e.g. report.path=outputs/multirun/train/<stamp>)")
    root = Path(r.path).expanduser().resolve()
    if not root.is_dir():
        raise ConfigError(f"report.path: expected a directory, found {str(root)!r}")
    out_dir = Path(r.out).resolve() if r.out else run_dir
    if r.get("results_md"):
        from egg_agent.analysis.results import results_table, write_results_block

        table = results_table(root)
        write_results_block(Path(r.results_md), table)
        write_text(out_dir / "results.md", table)
        return {"source": str(root), "results_md": str(Path(r.results_md).resolve()), "table": table}
    runs = [x for x in find_runs(root) if x["command"] in ("train", "evaluate") and x["dir"] != run_dir]
    if not runs:
        raise ConfigError(f"report.path: no train or evaluate run dirs (with summary.json and .hydra/) under {str(root)!r}")
    items = evaluations_for(cfg, runs, out_dir)
    if not items:
        raise ConfigError(f"report.path: no evaluations under {str(root)!r} (and report.evaluate=false)")
    exps = aggregate(items)
    md = ["# egg_agent report", "", f"source: `{root}`", ""]
    md.append(ablation_markdown(exps))
    robust = robustness(exps)
    if robust is not None:
        md.append(robustness_markdown(robust))
    scene = attention_scene(exps)
    if scene:
        from egg_agent.analysis.attention_study import correlation_markdown

        md.append(correlation_markdown({n: v["stats"] for n, v in scene.items()}))
    for name, e in exps.items():
        md.append(experiment_markdown(name, e))
    text = "\n".join(md)
    write_text(out_dir / "report.md", text)
    figs = report_figures(cfg, exps, out_dir / "figures") if r.figures else {}
    if r.figures and scene:
        from egg_agent.analysis.figures import attention_scene_figure

        for i, (name, v) in enumerate(scene.items()):
            p = attention_scene_figure(v["episodes"], v["layout"], out_dir / "figures" / f"attention_scene_{i}.png",
                                       f"where the attention goes ({name})")
            if p:
                figs[f"attention vs the scene ({name})"] = str(p)
    from egg_agent.analysis.figures import write_index

    write_index(out_dir / "index.md", "egg_agent report", [(k, str(Path(v).relative_to(out_dir))) for k, v in figs.items()],
                preamble=text.replace("# egg_agent report", "").strip())
    js = {n: {k: v for k, v in e.items() if k not in ("items", "pooled_table")} | {"pooled_table": (e["pooled_table"] or {}).get("rows")}
          for n, e in exps.items()}
    if robust is not None:
        js["robustness"] = robust
    if scene:
        js["attention_scene"] = {n: v["stats"] for n, v in scene.items()}
    write_json(out_dir / "report.json", js)
    return {
        "source": str(root),
        "runs": len(runs),
        "evaluations": len(items),
        "experiments": {n: {"seeds": e["seeds"], "success_rate": e["success_rate"]["total"],
                            "by_condition": e["by_condition"], "failures": e["failures"]} for n, e in exps.items()},
        "robustness": robust,
        "attention_scene": {n: v["stats"]["correlation"] for n, v in scene.items()},
        "report_md": str(out_dir / "report.md"),
        "index": str(out_dir / "index.md"),
        "figures": figs,
    }

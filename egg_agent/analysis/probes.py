"""Linear probes: what the policy's inputs carry about the scene (docs/design.md, "Feature probes").

A ridge regression (:func:`ridge_fit`, on inputs standardised over the demos) from an input set
(:data:`INPUT_SETS`: the CAE features of both views, torque and touch, the joint angles) to a scene measure
stored per step (:data:`TARGET_WIDTHS`: the egg's mean doneness, the blade tip's position; ``collect.scene_measures``
in the demos, ``eval.scene_measures`` in the rollouts), scored

- on the demos, by episode-wise k-fold cross-validation: how well the input carries the measure on the
  frames the policy was trained on;
- on the policy's own rollouts, the probe fitted on all demos: R², the mean error, and the read of a done
  egg (the mean prediction where the true doneness is at least ``probe.done_threshold``) beside the
  demos' read of their own done eggs: whether an egg the policy stirred looks done to its features; and,
  per way of ending (home, timeout, ...), the true doneness and the read over the last steps;
- on what the MTRNN reads at those steps (the image slice of x_IO, Eq. 10's mix of its own prediction and
  the frame's features): how much of that the model receives.

R² is ``1 - SS_res / SS_tot`` per target dimension (mean over dimensions), ``SS_tot`` about the scored
set's own mean, so a probe that predicts a constant scores <= 0.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch

from egg_agent.atomic import write_text
from egg_agent.errors import ConfigError, DataError
from egg_agent.logs import note

#: input sets: the per-step arrays (evaluate's ``arrays/*.npz`` names) each probe reads
INPUT_SETS = {"image": ("feature_whole", "feature_trimmed"), "torque_tactile": ("joint_torque", "tactile"),
              "motor": ("joint_angle",)}
#: scene measures and their widths
TARGET_WIDTHS = {"doneness": 1, "turner_tip": 3}
#: a demo episode's stored arrays under the names of evaluate's episode arrays
DEMO_KEYS = {"joint_angle": ("observation", "joint_angle"), "joint_torque": ("observation", "joint_torque"),
             "tactile": ("observation", "tactile"), "doneness": ("scene", "doneness"),
             "turner_tip": ("scene", "turner_tip")}
MTRNN_INPUT = "mtrnn_input"
END = "_end"  # how a rollout ended (its record's "end")


# -- the regression ---------------------------------------------------------------------------------
def ridge_fit(X: np.ndarray, Y: np.ndarray, alpha: float) -> dict:
    """Ridge regression ``Y ~ Xs W + b`` on ``Xs`` = X standardised by its own mean and std (float64);
    constant input columns are left at 0."""
    X, Y = np.asarray(X, np.float64), np.asarray(Y, np.float64).reshape(len(X), -1)
    mu, sd = X.mean(0), X.std(0)
    sd = np.where(sd > 1e-12, sd, np.inf)
    Xs = (X - mu) / sd
    ym = Y.mean(0)
    A = Xs.T @ Xs + float(alpha) * np.eye(X.shape[1])
    W = np.linalg.solve(A, Xs.T @ (Y - ym))
    return {"mu": mu, "sd": sd, "W": W, "b": ym}


def ridge_predict(fit: dict, X: np.ndarray) -> np.ndarray:
    return ((np.asarray(X, np.float64) - fit["mu"]) / fit["sd"]) @ fit["W"] + fit["b"]


def r2(Y: np.ndarray, P: np.ndarray) -> float:
    """Mean over target dimensions of ``1 - SS_res / SS_tot`` (NaN where a dimension is constant)."""
    Y, P = np.asarray(Y, np.float64).reshape(len(Y), -1), np.asarray(P, np.float64).reshape(len(Y), -1)
    ss_tot = ((Y - Y.mean(0)) ** 2).sum(0)
    ss_res = ((Y - P) ** 2).sum(0)
    ok = ss_tot > 1e-12
    return float(np.mean(1.0 - ss_res[ok] / ss_tot[ok])) if ok.any() else float("nan")


def cross_validated(Xs: list[np.ndarray], Ys: list[np.ndarray], folds: int, alpha: float) -> list[np.ndarray]:
    """Each episode's predictions by a probe fitted on the other folds (episode ``i`` in fold ``i % folds``)."""
    folds = min(int(folds), len(Xs))
    if folds < 2:
        raise DataError(f"probe: cross-validation needs at least 2 demo episodes, got {len(Xs)}")
    out: list[np.ndarray | None] = [None] * len(Xs)
    for f in range(folds):
        train = [i for i in range(len(Xs)) if i % folds != f]
        fit = ridge_fit(np.concatenate([Xs[i] for i in train]), np.concatenate([Ys[i] for i in train]), alpha)
        for i in range(f, len(Xs), folds):
            out[i] = ridge_predict(fit, Xs[i])
    return out


# -- the episodes -----------------------------------------------------------------------------------
def _encoders(checkpoint: str):
    """The checkpoint's deployed CAE encoders (the features the policy computes), its views, IO layout and
    image feedback rate (Eq. 10's alpha)."""
    from egg_agent.policy.cae import DeployedEncoders
    from egg_agent.policy.io import io_layout
    from egg_agent.policy.model import load_policy_checkpoint
    from egg_agent.training import checkpoint as ckpt_io

    path = ckpt_io.find_policy(checkpoint)
    _, model, model_cfg, _ = load_policy_checkpoint(ckpt_io.load(path), inference=False)  # a one-line error if unreadable
    views = [v for v in ("whole", "trimmed") if f"image_{v}" in model_cfg.modalities]
    enc = DeployedEncoders({v: model.caes[v] for v in views}, mode=model_cfg.inference_weights) if views else None
    return path, enc, views, io_layout(model_cfg), float(model_cfg.feedback.image)


@torch.no_grad()
def demo_episodes(paths: list[str], encoders, views: list[str], chunk: int = 256) -> list[dict]:
    """Every episode of the demo datasets as ``{name: [T, d] array}`` (:data:`DEMO_KEYS`, the features of
    ``views`` encoded by ``encoders``); a dataset without scene measures is a one-line DataError."""
    from tensordict import TensorDict

    from egg_agent.data import EggDataset

    out = []
    for p in paths:
        ds = EggDataset(p)
        if not ds.has_key(DEMO_KEYS["doneness"]):
            raise DataError(f"{p}: its episodes have no scene measures (collect it with collect.scene_measures=true)")
        for i in range(len(ds)):
            td = ds.load_episode(i, with_features=False)
            ep = {name: td.get(key).numpy().astype(np.float64).reshape(td.batch_size[0], -1) for name, key in DEMO_KEYS.items()}
            ep[END] = str((ds.episodes[i].get("outcome") or {}).get("end"))
            if views:
                imgs = {v: td.get(("observation", "image", v)) for v in views}
                feats = {v: [] for v in views}
                T = td.batch_size[0]
                for a in range(0, T, chunk):
                    part = TensorDict({("observation", "image", v): imgs[v][a:a + chunk] for v in views},
                                      batch_size=[min(chunk, T - a)])
                    encoders(part)
                    for v in views:
                        feats[v].append(part.get(("observation", "feature", v)).numpy())
                for v in views:
                    ep[f"feature_{v}"] = np.concatenate(feats[v]).astype(np.float64)
            out.append(ep)
    return out


def rollout_episodes(dirs: list[str], layout, alpha_image: float) -> list[dict]:
    """The saved per-step arrays of evaluate runs (``episodes.jsonl`` → ``arrays``), each with
    :data:`MTRNN_INPUT` where the MTRNN's input T[t] and output y_IO were recorded: the image slice of what the
    cell read, x_IO[t] = alpha y_IO[t-1] + (1 - alpha) T[t] (Eq. 10; x_IO[0] = T[0]), alpha the run's image
    feedback rate (its ``summary.json`` → ``feedback``, else ``alpha_image``: the checkpoint's)."""
    image = [(a, b) for m, a, b in layout if m.startswith("image_")]
    out = []
    for d in dirs:
        rec_path = Path(d) / "episodes.jsonl"
        if not rec_path.is_file():
            raise DataError(f"{d}: not an evaluate run dir (no episodes.jsonl)")
        summary = Path(d) / "summary.json"
        alpha = float(((json.loads(summary.read_text()) if summary.is_file() else {}).get("feedback") or {})
                      .get("image", alpha_image))
        for line in rec_path.read_text().splitlines():
            rec = json.loads(line)
            if not rec.get("arrays"):
                continue
            with np.load(Path(d) / rec["arrays"], allow_pickle=False) as z:
                if "doneness" not in z.files:
                    raise DataError(f"{Path(d) / rec['arrays']}: no scene measures (evaluate with eval.scene_measures=true)")
                ep = {k: np.asarray(z[k], np.float64).reshape(len(z[k]), -1) for k in z.files
                      if k in DEMO_KEYS or k.startswith("feature_") or k in ("input", "y_io")}
            if "input" in ep and "y_io" in ep and image:
                t_in = np.concatenate([ep["input"][:, a:b] for a, b in image], 1)
                y = np.concatenate([ep["y_io"][:, a:b] for a, b in image], 1)
                x = t_in.copy()
                x[1:] = alpha * y[:-1] + (1.0 - alpha) * t_in[1:]
                ep[MTRNN_INPUT] = x
            ep[END] = str(rec.get("end"))
            out.append(ep)
    return out


def _x(ep: dict, inputs: tuple[str, ...]) -> np.ndarray:
    return np.concatenate([ep[k] for k in inputs], 1)


# -- the probe --------------------------------------------------------------------------------------
def _end_means(eps: list[dict], preds: list[np.ndarray], end_steps: int) -> dict:
    """Per way of ending: the episodes, and the means over their last ``end_steps`` steps of the true doneness
    and of the probe's read (what the policy saw as it went home, ran out of time, ...)."""
    out: dict = {}
    for ep, p in zip(eps, preds):
        d = out.setdefault(ep[END], {"episodes": 0, "doneness": [], "read": []})
        d["episodes"] += 1
        d["doneness"].append(float(ep["doneness"][-end_steps:, 0].mean()))
        d["read"].append(float(p[-end_steps:, 0].mean()))
    return {k: {"episodes": v["episodes"], "doneness": round(float(np.mean(v["doneness"])), 4),
                "read": round(float(np.mean(v["read"])), 4)} for k, v in sorted(out.items())}


def probe_table(demos: list[dict], rollouts: list[dict], targets: list[str], views: list[str], alpha: float,
                folds: int, done_threshold: float, end_steps: int = 20) -> dict:
    """``{target: {input set: {demo_r2, rollout_r2, rollout_bias, mtrnn_input_r2, ...done_read..., demo_end,
    rollout_end}}}``; ``*_end`` (doneness only): :func:`_end_means` over the last ``end_steps`` steps."""
    sets = {name: tuple(k for k in keys if not k.startswith("feature_") or k[len("feature_"):] in views)
            for name, keys in INPUT_SETS.items()}
    sets = {k: v for k, v in sets.items() if v}
    out: dict = {}
    for tg in targets:
        Yd = [ep[tg] for ep in demos]
        ydone = np.concatenate([ep["doneness"] for ep in demos])[:, 0] >= done_threshold
        row = {}
        for name, keys in sets.items():
            Xd = [_x(ep, keys) for ep in demos]
            cv_eps = cross_validated(Xd, Yd, folds, alpha)
            cv = np.concatenate(cv_eps)
            Y = np.concatenate(Yd)
            cell = {"demo_r2": round(r2(Y, cv), 4)}
            if tg == "doneness":
                cell["demo_done_read"] = round(float(cv[ydone].mean()), 4) if ydone.any() else None
                cell["demo_end"] = _end_means(demos, cv_eps, end_steps)
            if rollouts:
                fit = ridge_fit(np.concatenate(Xd), Y, alpha)
                Yr = np.concatenate([ep[tg] for ep in rollouts])
                Pr_eps = [ridge_predict(fit, _x(ep, keys)) for ep in rollouts]
                Pr = np.concatenate(Pr_eps)
                cell["rollout_r2"] = round(r2(Yr, Pr), 4)
                cell["rollout_bias"] = round(float((Pr - Yr).mean()), 4)
                rdone = np.concatenate([ep["doneness"] for ep in rollouts])[:, 0] >= done_threshold
                if tg == "doneness":
                    cell["rollout_done_read"] = round(float(Pr[rdone].mean()), 4) if rdone.any() else None
                    cell["rollout_end"] = _end_means(rollouts, Pr_eps, end_steps)
                if name == "image" and all(MTRNN_INPUT in ep for ep in rollouts):
                    Pm = ridge_predict(fit, np.concatenate([ep[MTRNN_INPUT] for ep in rollouts]))
                    cell["mtrnn_input_r2"] = round(r2(Yr, Pm), 4)
                    if tg == "doneness":
                        cell["mtrnn_input_done_read"] = round(float(Pm[rdone].mean()), 4) if rdone.any() else None
            row[name] = cell
        out[tg] = row
    return out


COLUMNS = (("demo_r2", "R² demos (CV)"), ("rollout_r2", "R² policy's rollouts"), ("mtrnn_input_r2", "R² MTRNN input"),
           ("rollout_bias", "mean error, rollouts"), ("demo_done_read", "done egg reads, demos"),
           ("rollout_done_read", "done egg reads, rollouts"), ("mtrnn_input_done_read", "done egg reads, MTRNN input"))


def table_markdown(table: dict) -> str:
    lines = []
    cell = table.get("doneness", {}).get("image", {})
    if "demo_end" in cell:
        ends = [("demos", k, v) for k, v in cell["demo_end"].items()]
        ends += [("rollouts", k, v) for k, v in cell.get("rollout_end", {}).items()]
        lines += ["**doneness over the last steps of an episode, by how it ended (image probe)**", "",
                  "| episodes | end | n | true doneness | image probe reads |", "|---|---|---:|---:|---:|"]
        lines += [f"| {w} | {k} | {v['episodes']} | {v['doneness']:.3f} | {v['read']:.3f} |" for w, k, v in ends]
        lines.append("")
    for tg, row in table.items():
        cols = [(k, h) for k, h in COLUMNS if any(k in c for c in row.values())]
        lines += [f"**{tg}**", "", "| input | " + " | ".join(h for _, h in cols) + " |",
                  "|---|" + "---:|" * len(cols)]
        for name, c in row.items():
            vals = ["—" if c.get(k) is None else f"{c[k]:.3f}" for k, _ in cols]
            lines.append(f"| {name} | " + " | ".join(vals) + " |")
        lines.append("")
    return "\n".join(lines)


def run_probe(cfg, run_dir: Path) -> dict:
    """The ``probe`` command: fit and score the probes of ``cfg.probe``; ``probe.md`` and the summary."""
    p = cfg.probe
    if not p.checkpoint:
        raise ConfigError("probe.checkpoint: expected a train run dir or checkpoint file (its CAEs encode the demos), got null")
    if not p.demos:
        raise ConfigError("probe.demos: expected datasets collected with collect.scene_measures=true, got []")
    path, enc, views, layout, alpha_image = _encoders(str(p.checkpoint))
    demos = demo_episodes([str(d) for d in p.demos], enc, views)
    rollouts = rollout_episodes([str(d) for d in p.rollouts], layout, alpha_image)
    if p.rollouts and not rollouts:
        raise DataError(f"probe.rollouts: no saved episode arrays in {list(p.rollouts)} (evaluate with eval.arrays_per_condition > 0)")
    table = probe_table(demos, rollouts, list(p.targets), views, float(p.alpha), int(p.folds), float(p.done_threshold),
                        int(p.end_steps))
    run_dir.mkdir(parents=True, exist_ok=True)
    md = table_markdown(table)
    write_text(run_dir / "probe.md", md)
    note(md)
    n_done = int(sum((ep["doneness"][:, 0] >= p.done_threshold).sum() for ep in rollouts))
    return {"checkpoint": str(path), "views": views, "probe": table, "table_md": str(run_dir / "probe.md"),
            "demos": {"paths": [str(d) for d in p.demos], "episodes": len(demos), "steps": int(sum(len(e["doneness"]) for e in demos))},
            "rollouts": {"paths": [str(d) for d in p.rollouts], "episodes": len(rollouts),
                         "steps": int(sum(len(e["doneness"]) for e in rollouts)), "done_steps": n_done},
            "alpha": float(p.alpha), "folds": int(p.folds), "done_threshold": float(p.done_threshold),
            "end_steps": int(p.end_steps)}

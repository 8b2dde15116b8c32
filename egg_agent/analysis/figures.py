"""Figures from rollouts (paper, Figs. 6-10), PNG through matplotlib's Agg backend, every file atomic.

* :func:`attention_map` -- A[t] over all IO dimensions vs time (Fig. 8a), modality boundaries marked;
* :func:`attention_by_modality` -- A[t] averaged per modality (Fig. 8b);
* :func:`attention_motor` -- A[t] on the 7 motor joints (Fig. 8c);
* :func:`pca_cs` -- PCA (numpy SVD) of u_Cs[t] of several rollouts, coloured by heat / by ingredient (Fig. 9);
* :func:`tip_trajectories` -- turner-tip paths seen from above: demos, policy, no-attention policy (Fig. 7);
* :func:`cae_reconstructions` -- whole and trimmed head-camera frames above their CAE reconstructions (Fig. 6);
* :func:`attention_video` -- mp4 (cv2.VideoWriter, mp4v) of the head camera with the per-modality
  attention bars beside it.

Values in the attention maps are min-max normalised over the shown map, as in the paper ("lighter =
more focus").
"""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from egg_agent.analysis.attention_study import MEASURES, attention_scene_stats, pearson, pooled_scene  # noqa: E402
from egg_agent.atomic import atomic_path, write_text  # noqa: E402

MODALITY_LABELS = {"image_whole": "whole image", "image_trimmed": "trimmed image", "torque": "torque",
                   "tactile": "tactile", "motor": "motor"}
HEAT_COLOURS = {180: "tab:blue", 190: "tab:red"}


def save_fig(fig, path: Path) -> Path:
    path = Path(path)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=110, bbox_inches="tight")
    plt.close(fig)
    return path


def _norm01(x: np.ndarray) -> np.ndarray:
    lo, hi = float(np.min(x)), float(np.max(x))
    return np.zeros_like(x) + 0.5 if hi - lo < 1e-12 else (x - lo) / (hi - lo)


def layout_of(model_cfg) -> list[tuple[str, int, int]]:
    from egg_agent.policy.io import io_layout

    return [tuple(x) for x in io_layout(model_cfg)]


# -------------------------------------------------------------------------------------- attention


def attention_map(att: np.ndarray, layout, path: Path, title: str = "") -> Path:
    fig, ax = plt.subplots(figsize=(9, 4))
    im = ax.imshow(_norm01(att.T), aspect="auto", origin="lower", cmap="magma", interpolation="nearest")
    for _, a, _ in layout:
        ax.axhline(a - 0.5, color="w", lw=0.6)
    ax.set_yticks([(a + b - 1) / 2 for _, a, b in layout], [MODALITY_LABELS.get(m, m) for m, _, _ in layout], fontsize=7)
    ax.set_xlabel("step")
    ax.set_title(title or "attention over all IO dimensions (normalised)")
    fig.colorbar(im, ax=ax, fraction=0.03)
    return save_fig(fig, path)


def modality_means(att: np.ndarray, layout) -> tuple[list[str], np.ndarray]:
    names = [m for m, _, _ in layout]
    return names, np.stack([att[:, a:b].mean(1) for _, a, b in layout], 1)


def attention_by_modality(att: np.ndarray, layout, path: Path, title: str = "") -> Path:
    names, mm = modality_means(att, layout)
    fig, ax = plt.subplots(figsize=(9, 2.6))
    im = ax.imshow(_norm01(mm.T), aspect="auto", origin="lower", cmap="magma", interpolation="nearest")
    ax.set_yticks(range(len(names)), [MODALITY_LABELS.get(n, n) for n in names])
    ax.set_xlabel("step")
    ax.set_title(title or "attention averaged per modality (normalised)")
    fig.colorbar(im, ax=ax, fraction=0.03)
    return save_fig(fig, path)


def attention_motor(att: np.ndarray, layout, path: Path, title: str = "") -> Path | None:
    blk = [(a, b) for m, a, b in layout if m == "motor"]
    if not blk:
        return None
    a, b = blk[0]
    fig, ax = plt.subplots(figsize=(9, 2.6))
    im = ax.imshow(_norm01(att[:, a:b].T), aspect="auto", origin="lower", cmap="magma", interpolation="nearest")
    ax.set_yticks(range(b - a), [f"joint {j + 1}" for j in range(b - a)])
    ax.set_xlabel("step")
    ax.set_title(title or "attention on the motor joints (normalised)")
    fig.colorbar(im, ax=ax, fraction=0.03)
    return save_fig(fig, path)


# -------------------------------------------------------------------------------------- PCA of Cs


def pca(xs: list[np.ndarray], k: int = 2) -> tuple[list[np.ndarray], np.ndarray]:
    """Project each [T_i, n] sequence on the first k principal components of all of them (numpy SVD).
    Returns (projections, explained variance ratios)."""
    allx = np.concatenate(xs, 0).astype(np.float64)
    mu = allx.mean(0)
    _, s, vt = np.linalg.svd(allx - mu, full_matrices=False)
    var = s**2 / max(1e-12, float((s**2).sum()))
    k = min(k, vt.shape[0])
    return [(x - mu) @ vt[:k].T for x in xs], var[:k]


def pca_cs(runs: list[dict], path: Path, title: str = "") -> Path | None:
    """``runs``: [{"u_cs": [T, n], "ingredient", "heat", "success"}]; two panels: by heat, by ingredient."""
    runs = [r for r in runs if r.get("u_cs") is not None and len(r["u_cs"]) > 1]
    if not runs:
        return None
    proj, var = pca([r["u_cs"] for r in runs])
    if proj[0].shape[1] < 2:
        proj = [np.concatenate([p, np.zeros((len(p), 1))], 1) for p in proj]
        var = np.concatenate([var, [0.0]])
    ings = sorted({r["ingredient"] for r in runs})
    cmap = plt.get_cmap("tab10")
    fig, axes = plt.subplots(1, 2, figsize=(10, 4.2), sharex=True, sharey=True)
    for p, r in zip(proj, runs):
        h = int(round(float(r["heat"])))
        for ax, col, lab in ((axes[0], HEAT_COLOURS.get(h, "tab:gray"), f"{h} °C"),
                             (axes[1], cmap(ings.index(r["ingredient"]) % 10), r["ingredient"])):
            ax.plot(p[:, 0], p[:, 1], color=col, lw=1.0, alpha=0.85, label=lab)
            ax.plot(p[0, 0], p[0, 1], "o", color=col, ms=3)
            ax.plot(p[-1, 0], p[-1, 1], "s" if r.get("success") else "x", color=col, ms=5)
    for ax, t in zip(axes, ("coloured by heat", "coloured by ingredient")):
        hs, ls = ax.get_legend_handles_labels()
        uniq = dict(zip(ls, hs))
        ax.legend(uniq.values(), uniq.keys(), fontsize=7)
        ax.set_title(t, fontsize=9)
        ax.set_xlabel(f"PC1 ({100 * var[0]:.0f}%)")
    axes[0].set_ylabel(f"PC2 ({100 * var[1]:.0f}%)")
    fig.suptitle(title or "PCA of u_Cs (o start, s success end, x failure end)")
    return save_fig(fig, path)


# -------------------------------------------------------------------------------------- trajectories


def tips_from_joint_angles(qs: list[np.ndarray], env_cfg: dict | None = None) -> list[np.ndarray]:
    """Turner-tip positions [T, 3] of joint-angle sequences [T, 7] by the sim's forward kinematics."""
    import mujoco

    from envs import EnvConfig, make_egg_env

    cfg = dict(env_cfg or {})
    cfg.update(n_particles=4, render_height=16, render_width=16, image_size=8)
    env = make_egg_env("plain", 190, seed=0, config=EnvConfig(**{k: v for k, v in cfg.items() if k not in ("ingredient", "heat")}))
    ph = env.physics
    out = []
    for q in qs:
        tips = np.zeros((len(q), 3), np.float32)
        for t, qt in enumerate(np.asarray(q, np.float64)):
            ph.data.qpos[ph.arm_qadr] = qt
            mujoco.mj_kinematics(ph.model.ptr, ph.data.ptr)
            tips[t] = ph.turner_tip_pos()
        out.append(tips)
    env.close()
    return out


def tip_trajectories(panels: list[tuple[str, list[np.ndarray]]], path: Path, pan_center=(0.42, 0.0),
                     pan_radius: float = 0.12, title: str = "") -> Path | None:
    """``panels``: [(label, [tips [T, 3], ...])]; one top-view panel each, time as colour."""
    panels = [(lab, [t for t in tips if t is not None and len(t)]) for lab, tips in panels]
    panels = [p for p in panels if p[1]]
    if not panels:
        return None
    fig, axes = plt.subplots(1, len(panels), figsize=(4 * len(panels), 4.2), squeeze=False)
    for ax, (lab, tips) in zip(axes[0], panels):
        ax.add_patch(plt.Circle(pan_center, pan_radius, fill=False, color="k", lw=1.2))
        for tip in tips:
            tt = np.linspace(0, 1, len(tip))
            ax.scatter(tip[:, 0], tip[:, 1], c=tt, cmap="viridis", s=2)
            ax.plot(tip[:, 0], tip[:, 1], lw=0.4, color="gray", alpha=0.5)
        ax.set_aspect("equal")
        r = pan_radius * 1.3
        pts = np.concatenate([t[:, :2] for t in tips] + [np.array([[pan_center[0] - r, pan_center[1] - r],
                                                                   [pan_center[0] + r, pan_center[1] + r]])])
        lo, hi = pts.min(0), pts.max(0)
        c, half = (lo + hi) / 2, float((hi - lo).max()) / 2 + 0.01
        ax.set_xlim(c[0] - half, c[0] + half)
        ax.set_ylim(c[1] - half, c[1] + half)
        ax.set_title(f"{lab} ({len(tips)} ep.)", fontsize=9)
        ax.set_xlabel("x (m)")
    axes[0][0].set_ylabel("y (m)")
    fig.suptitle(title or "turner-tip trajectories from above (colour: time)")
    return save_fig(fig, path)


# -------------------------------------------------------------------------------------- CAE


def cae_reconstructions(model, frames: dict[str, np.ndarray], path: Path) -> Path | None:
    """``frames``: {"whole": uint8 [N, 3, S, S], "trimmed": ...}; rows: input, reconstruction per view."""
    import torch

    rows, labels = [], []
    for view, x in frames.items():
        if x is None or view not in getattr(model, "caes", {}):
            continue
        with torch.no_grad():
            xin = torch.as_tensor(x).float() / 255.0
            rec, _ = model.caes[view].eval()(xin)
        rows += [xin.numpy(), rec.clamp(0, 1).numpy()]
        labels += [f"{view}: input", f"{view}: CAE"]
    if not rows:
        return None
    n = rows[0].shape[0]
    fig, axes = plt.subplots(len(rows), n, figsize=(1.4 * n, 1.5 * len(rows)), squeeze=False)
    for i, (row, lab) in enumerate(zip(rows, labels)):
        for j in range(n):
            ax = axes[i][j]
            ax.imshow(np.transpose(row[j], (1, 2, 0)))
            ax.set_xticks([])
            ax.set_yticks([])
            if j == 0:
                ax.set_ylabel(lab, fontsize=7)
    fig.suptitle("CAE reconstructions (whole and trimmed views)")
    return save_fig(fig, path)


# -------------------------------------------------------------------------------------- video


def attention_video(path: Path, arrays: dict, model_cfg, fps: float = 10.0, size: int = 256) -> Path | None:
    """Head camera (whole view) with the per-modality attention bars beside it, one frame per step."""
    import cv2

    imgs = arrays.get("image_whole")
    if imgs is None or not len(imgs):
        return None
    att = arrays.get("attention")
    names, mm = (modality_means(att, layout_of(model_cfg)) if att is not None and model_cfg is not None else ([], None))
    if mm is not None:
        lo, hi = float(mm.min()), float(mm.max())
        mmn = (mm - lo) / (hi - lo) if hi - lo > 1e-12 else np.full_like(mm, 0.5)
    panel_w = 220 if names else 0
    w, h = size + panel_w, size
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=".mp4", dir=path.parent)
    os.close(fd)
    try:
        vw = cv2.VideoWriter(tmp, cv2.VideoWriter_fourcc(*"mp4v"), float(fps), (w, h))
        if not vw.isOpened():
            raise OSError(f"{path}: cv2.VideoWriter (mp4v) could not open")
        for t, img in enumerate(imgs):
            frame = np.zeros((h, w, 3), np.uint8)
            rgb = np.transpose(img, (1, 2, 0))
            frame[:, :size] = cv2.resize(rgb, (size, size), interpolation=cv2.INTER_NEAREST)[:, :, ::-1]
            if names:
                bh = max(1, (h - 20) // len(names))
                for k, n in enumerate(names):
                    y = 10 + k * bh
                    val = float(mmn[t, k]) if t < len(mmn) else 0.0
                    cv2.rectangle(frame, (size + 90, y + 4), (size + 90 + int(120 * val), y + bh - 4), (60, 200, 255), -1)
                    cv2.putText(frame, MODALITY_LABELS.get(n, n)[:13], (size + 4, y + bh // 2 + 4),
                                cv2.FONT_HERSHEY_SIMPLEX, 0.35, (255, 255, 255), 1)
            cv2.putText(frame, f"step {t}", (6, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1)
            vw.write(frame)
        vw.release()
        if os.path.getsize(tmp) == 0:
            raise OSError(f"{path}: the video came out empty")
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return path


# -------------------------------------------------------------------------------------- drivers


def load_npz(path: Path) -> dict:
    with np.load(path, allow_pickle=False) as d:
        out = {k: d[k] for k in d.files}
    if "meta" in out:
        out["meta"] = json.loads(str(out["meta"]))
    return out


def episode_arrays(run_dir: Path, records: list[dict]) -> list[tuple[dict, dict]]:
    return [(r, load_npz(Path(run_dir) / r["arrays"])) for r in records if r.get("arrays")]


def demo_tips(dataset: str | None, env_cfg: dict | None, ingredient: str = "plain", heat: float = 190,
              limit: int = 4) -> list[np.ndarray]:
    """Turner-tip paths of the demos of one condition in a collect dataset (joint angles -> FK)."""
    if not dataset:
        return []
    from egg_agent.data.dataset import EggDataset

    root = Path(dataset)
    if (root / "dataset").is_dir() and not (root / "meta.json").exists():
        root = root / "dataset"
    try:
        ds = EggDataset(root)
    except Exception:  # noqa: BLE001 - a figure input, not the run's input: skip it
        return []
    qs = []
    for i, ep in enumerate(ds.episodes):
        ing, h = ep.get("ingredient", ep.get("mixture")), ep.get("heat")
        if ing is not None and (ing != ingredient or (h is not None and int(round(float(h))) != int(round(float(heat))))):
            continue
        qs.append(ds.load_episode(i, with_features=False).get(("observation", "joint_angle")).numpy())
        if len(qs) >= limit:
            break
    return tips_from_joint_angles(qs, env_cfg) if qs else []


def eval_figures(run_dir: Path, records: list[dict], model_cfg, ckpt_path: str | None,
                 demo_dataset: str | None = None, env_cfg: dict | None = None) -> dict:
    """The figures of one evaluate run into ``<run_dir>/figures`` (+ index.md); returns {name: path}."""
    run_dir = Path(run_dir)
    fdir = run_dir / "figures"
    eps = episode_arrays(run_dir, records)
    out: dict[str, str] = {}
    if not eps:
        return out
    if model_cfg is not None:
        layout = layout_of(model_cfg)
        # the attention figures of the paper are on plain egg at 180 C: take that episode when present
        pick = next(((r, a) for r, a in eps if r["ingredient"] == "plain" and int(r["heat"]) == 180), eps[0])
        r, a = pick
        if a.get("attention") is not None:
            tag = f"{r['condition']}, episode {r['episode']}"
            out["attention_all"] = str(attention_map(a["attention"], layout, fdir / "attention_all.png", f"attention, all IO dims ({tag})"))
            out["attention_modality"] = str(attention_by_modality(a["attention"], layout, fdir / "attention_modality.png",
                                                                  f"attention per modality ({tag})"))
            p = attention_motor(a["attention"], layout, fdir / "attention_motor.png", f"attention on motor joints ({tag})")
            if p:
                out["attention_motor"] = str(p)
        stats = attention_scene_stats(eps, layout)  # eval.scene_measures: Fig. 9's attention vs the scene
        if stats is not None:
            from egg_agent.atomic import write_json

            write_json(run_dir / "attention_scene.json", stats)
            p = attention_scene_figure(eps, layout, fdir / "attention_scene.png")
            if p:
                out["attention_scene"] = str(p)
        runs = [{"u_cs": a.get("u_cs"), "ingredient": r["ingredient"], "heat": r["heat"], "success": r["success"]} for r, a in eps]
        p = pca_cs(runs, fdir / "pca_cs.png")
        if p:
            out["pca_cs"] = str(p)
        frames = {v: eps[0][1].get(f"frames_{v}") for v in ("whole", "trimmed")}
        if ckpt_path and any(f is not None for f in frames.values()):
            from egg_agent.policy.model import load_policy_checkpoint

            _, model, _, _ = load_policy_checkpoint(ckpt_path, image_input="image")
            p = cae_reconstructions(model, {k: v for k, v in frames.items() if v is not None}, fdir / "cae_reconstructions.png")
            if p:
                out["cae_reconstructions"] = str(p)
    cond = "plain@190" if any(r["condition"] == "plain@190" for r, _ in eps) else eps[0][0]["condition"]
    ing, heat = cond.split("@")
    pol = [a.get("turner_tip") for r, a in eps if r["condition"] == cond]
    panels = [(f"demos ({cond})", demo_tips(demo_dataset, env_cfg, ing, float(heat)))] if demo_dataset else []
    panels.append((f"policy ({cond})", pol))
    p = tip_trajectories(panels, fdir / "tip_trajectories.png", **_pan(env_cfg))
    if p:
        out["tip_trajectories"] = str(p)
    write_index(fdir / "index.md", "Evaluation figures", [(k, Path(v).name) for k, v in out.items()])
    return out


def _pan(env_cfg: dict | None) -> dict:
    from envs import EnvConfig

    d = EnvConfig()
    c = env_cfg or {}
    return {"pan_center": tuple(c.get("pan_center", d.pan_center)), "pan_radius": float(c.get("pan_radius", d.pan_radius))}


def write_index(path: Path, title: str, items: list[tuple[str, str]], preamble: str = "") -> Path:
    lines = [f"# {title}", ""]
    if preamble:
        lines += [preamble, ""]
    for name, rel in items:
        if str(rel).endswith(".mp4"):
            lines += [f"## {name}", "", f"[{rel}]({rel})", ""]
        else:
            lines += [f"## {name}", "", f"![{name}]({rel})", ""]
    write_text(path, "\n".join(lines))
    return Path(path)


def attention_scene_figure(episodes, layout, path: Path, title: str = "", bins: int = 8) -> Path | None:
    """Two panels: per-modality mean attention (binned means, each modality's series) against (a) the
    pan's occluded fraction and (b) the egg's doneness, correlations in the legend (the pooled steps of
    :mod:`egg_agent.analysis.attention_study`)."""
    pool = pooled_scene(episodes, layout)
    if pool is None or not len(pool[MEASURES[0]]):
        return None
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8), sharey=True)
    labels = {"pan_occlusion": "fraction of the pan hidden by the arm", "doneness": "egg doneness (mean)"}
    for ax, meas in zip(axes, MEASURES):
        x = pool[meas]
        edges = np.linspace(x.min(), x.max() + 1e-9, bins + 1)
        idx = np.clip(np.digitize(x, edges) - 1, 0, bins - 1)
        centres = 0.5 * (edges[:-1] + edges[1:])
        for m, _, _ in layout:
            y = pool[m]
            means = np.array([y[idx == b].mean() if (idx == b).any() else np.nan for b in range(bins)])
            r = pearson(y, x)
            ax.plot(centres, means, marker="o", ms=3, label=f"{MODALITY_LABELS.get(m, m)} (r={'–' if r is None else f'{r:+.2f}'})")
        ax.set_xlabel(labels[meas])
        ax.legend(fontsize=7)
    axes[0].set_ylabel("mean attention A")
    fig.suptitle(title or "where the attention goes (Fig. 9)")
    fig.tight_layout()
    return save_fig(fig, Path(path))

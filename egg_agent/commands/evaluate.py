"""``python -m egg_agent evaluate eval.checkpoint=<train run dir | checkpoint file>``: closed-loop rollouts.

Each control step (the env's ``control_period_s``: 2.5 Hz in the paper; the sim runs as fast as it can,
not in wall-clock time) the policy of the checkpoint gets the real observations (images -> CAE features,
sensors min-max normalised), mixes them with its own previous prediction inside the MTRNN by the feedback
rates (Eq. 10) and its predicted joint angles, de-normalised to radians, are the action -- through the
rollout safety guard (:mod:`egg_agent.rollout`) -- to the position-servoed arm.

Conditions are ``eval.ingredients x eval.heats`` with ``eval.trials`` trials each. Seed scheme: trial k
of every condition uses the sim seed ``eval.seed_base + 1000 * eval.seed + k`` (default 1,000,000 + k):
the same episodes for every checkpoint (paired ablations), far above the seeds ``collect`` gives the
training demos. Episodes run in ``eval.workers`` processes through TorchRL collectors
(``Collector`` for one worker, ``MultiSyncCollector`` for more).

Writes into the run dir (every file atomically):

* ``episodes.jsonl`` -- one record per episode (condition, seed, outcome, failure reasons, safety events);
* ``table.md`` / ``table.json`` -- the success table in the paper's form (Tables III/IV);
* ``arrays/ep_XXXX.npz`` -- per-step arrays of the first ``eval.arrays_per_condition`` trials of each
  condition: attention [T, D], cs / u_cs [T, 7], cf, y_io, input (T[t]), action (policy), command (sent),
  safety events, joint angles/torques, tactile, turner tip [T, 3] (x, y, z in the world frame); the
  first episode also a few head-camera frames (``frames_whole`` / ``frames_trimmed``);
* ``figures/`` (``eval.figures``) and ``video.mp4`` (``eval.video``);
* ``summary.json`` (via the app): ``{"episodes", "success_rate", "by_condition", "table_md", ...}``.
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
from functools import partial
from pathlib import Path

import numpy as np
import torch
from omegaconf import DictConfig

from egg_agent import checkpoint as ckpt_io
from egg_agent.analysis.tables import by_condition, success_table
from egg_agent.atomic import atomic_path, write_json, write_text
from egg_agent.config import feedback_overrides, to_container
from egg_agent.errors import ConfigError
from egg_agent.logging_utils import note, progress
from egg_agent.rollout import (
    EpisodeAccumulator,
    episode_record,
    make_eval_env,
    make_eval_policy,
    make_schedule,
    shard,
)

POLICIES = ("model", "expert", "random", "hold")
FRAMES_KEPT = 8


def _check(cfg: DictConfig) -> None:
    e = cfg.eval
    if e.policy not in POLICIES:
        raise ConfigError(f"eval.policy: expected one of {list(POLICIES)}, got {e.policy!r}")
    if e.safety.out_of_range not in ("hold", "clip"):
        raise ConfigError(f"eval.safety.out_of_range: expected 'hold' or 'clip', got {e.safety.out_of_range!r}")
    if e.policy == "model" and not e.checkpoint:
        raise ConfigError("eval.checkpoint: expected a train run dir or a checkpoint file, got none "
                          "(e.g. eval.checkpoint=outputs/train/<stamp>)")
    if not list(e.ingredients) or not list(e.heats):
        raise ConfigError("eval.ingredients / eval.heats: expected non-empty lists")
    from envs import INGREDIENTS

    for ing in e.ingredients:
        if ing not in INGREDIENTS:
            raise ConfigError(f"eval.ingredients: expected names from {sorted(INGREDIENTS)}, got {ing!r}")
    if e.chunk_steps < 1:
        raise ConfigError(f"eval.chunk_steps: expected an integer >= 1, got {e.chunk_steps}")


def load_for_eval(checkpoint: str, feedback: dict | None = None):
    """(checkpoint path, model config, state sizes) -- the checkpoint is validated here, once.
    ``feedback``: ``eval.feedback``'s rates, which replace the trained ones (the model config has them)."""
    from egg_agent.modules.policy import load_policy_checkpoint

    ck = ckpt_io.load(checkpoint)
    if not ckpt_io.mtrnn_trained(ck):
        raise ConfigError(f"{ck['path']}: its MTRNN was never trained (stages done: {', '.join(ck['done_stages']) or 'none'}); "
                          f"train one on these CAEs with `train train.cae_from=<this run dir>`")
    try:
        _, model, model_cfg, _ = load_policy_checkpoint(ck, image_input="image", feedback=feedback)
    except (KeyError, RuntimeError, ValueError) as err:
        raise ConfigError(f"{ck['path']}: cannot build the policy from this checkpoint "
                          f"({type(err).__name__}: {str(err).splitlines()[0] if str(err) else ''})") from None
    cell = model.mtrnn.cell
    sizes = {"u_cf": cell.cf_size, "u_cs": cell.cs_size, "y_io": cell.io_dim}
    return ck, model_cfg, sizes


def env_config_for(cfg: DictConfig, model_cfg=None) -> dict:
    """The eval run's ``env`` node as EnvConfig fields; the camera size follows the model's CAE."""
    env_cfg = to_container(cfg.env)
    env_cfg.pop("ingredient", None)
    env_cfg.pop("heat", None)
    if model_cfg is not None and any(m.startswith("image_") for m in model_cfg.modalities):
        size = int(model_cfg.cae.image_size)
        if int(env_cfg.get("image_size", size)) != size:
            note(f"note: env.image_size set to {size} (the checkpoint's CAE input size)")
        env_cfg["image_size"] = size
    return env_cfg


def run_episodes(schedule, env_cfg: dict, policy_kw: dict, workers: int, chunk: int, state_sizes: dict | None,
                 safety: dict, keep_images=(), show_progress: bool = False, threads: int = 1,
                 expert: dict | None = None) -> EpisodeAccumulator:
    """Play ``schedule`` through TorchRL collectors; returns the accumulated episodes."""
    from torchrl.collectors import Collector, MultiSyncCollector

    workers = max(1, min(int(workers), len(schedule)))
    shards = shard(schedule, workers)
    env_fns = [partial(make_eval_env, s, env_cfg, state_sizes, safety, None, threads, expert) for s in shards]
    pol_fn = partial(make_eval_policy, **policy_kw)
    common = dict(total_frames=-1, split_trajs=False, env_device="cpu", policy_device="cpu", storing_device="cpu",
                  trust_policy=True)
    if workers == 1:
        collector = Collector(env_fns[0], policy_factory=pol_fn, frames_per_batch=int(chunk), **common)
    else:
        collector = MultiSyncCollector(env_fns, policy_factory=pol_fn, frames_per_batch=int(chunk) * workers,
                                       num_threads=1, num_sub_threads=int(threads), cat_results="stack", **common)
    acc = EpisodeAccumulator(keep_images=keep_images)
    ids = [s.episode for s in schedule]
    bar = progress(len(ids), "evaluate", show_progress)
    done = 0
    try:
        for batch in collector:
            acc.add(batch)
            n = sum(1 for i in ids if i in acc.outcome)
            bar.update(n - done)
            done = n
            if acc.complete(ids):
                break
    finally:
        bar.close()
        collector.shutdown()
    return acc


def _save_npz(path: Path, arrays: dict) -> None:
    with atomic_path(path, suffix=".npz") as tmp:
        with open(tmp, "wb") as f:
            np.savez_compressed(f, **arrays)


def write_records(run_dir: Path, schedule, acc: EpisodeAccumulator, arrays_per_condition: int,
                  frames_episode: int | None) -> list[dict]:
    records = []
    arr_dir = run_dir / "arrays"
    for spec in schedule:
        arrays = acc.arrays(spec.episode)
        rec = episode_record(spec, acc.outcome[spec.episode], arrays)
        rec["arrays"] = None
        if spec.trial < arrays_per_condition or spec.episode == frames_episode:
            keep = {k: v for k, v in arrays.items() if not k.startswith("image_")}
            if spec.episode == frames_episode:
                for view in ("whole", "trimmed"):
                    imgs = arrays.get(f"image_{view}")
                    if imgs is not None and len(imgs):
                        idx = np.linspace(0, len(imgs) - 1, min(FRAMES_KEPT, len(imgs))).round().astype(int)
                        keep[f"frames_{view}"] = imgs[idx]
                        keep["frames_step"] = idx
            keep["meta"] = np.array(json.dumps({k: rec[k] for k in ("episode", "ingredient", "heat", "seed", "trial",
                                                                     "success", "reasons")}))
            name = f"ep_{spec.episode:04d}.npz"
            _save_npz(arr_dir / name, keep)
            rec["arrays"] = f"arrays/{name}"
        records.append(rec)
    with atomic_path(run_dir / "episodes.jsonl") as tmp:
        Path(tmp).write_text("".join(json.dumps(r) + "\n" for r in records))
    return records


def summarize(records: list[dict], run_dir: Path, title: str) -> dict:
    table = success_table(records, title)
    write_text(run_dir / "table.md", table["markdown"])
    write_json(run_dir / "table.json", {k: v for k, v in table.items() if k != "markdown"})
    n = len(records)
    succ = sum(1 for r in records if r["success"])
    safety: dict = {}
    for r in records:
        for k, v in r["safety"].items():
            safety[k] = safety.get(k, 0) + int(v)
    return {
        "episodes": n,
        "success_rate": succ / n if n else 0.0,
        "successes": succ,
        "by_condition": by_condition(records),
        "table_md": str(run_dir / "table.md"),
        "table_json": str(run_dir / "table.json"),
        "records": str(run_dir / "episodes.jsonl"),
        "safety_events": safety,
        "commands_finite": all(r["commands_finite"] for r in records),
        "egg": egg_state_means(records),
    }


#: outcome fields averaged over the episodes by :func:`egg_state_means`
EGG_STATE_FIELDS = ("mean_doneness", "raw", "burnt", "pushed_out", "max_block_cm", "steps")


def egg_state_means(records: list[dict]) -> dict:
    """How far the episodes got, beyond success: the means of the outcome's egg state (doneness, raw /
    burnt / pushed-out particle counts, longest block, steps) and how the episodes ended."""
    out: dict = {}
    for k in EGG_STATE_FIELDS:
        vals = [float(r[k]) for r in records if r.get(k) is not None]
        out[k] = round(sum(vals) / len(vals), 3) if vals else None
    ends: dict = {}
    for r in records:
        ends[str(r.get("end"))] = ends.get(str(r.get("end")), 0) + 1
    out["ends"] = ends
    return out


def eval_key(cfg: DictConfig) -> str:
    """A short hash of what decides an evaluation's episodes (eval settings except the checkpoint and the
    process layout, and the env): report reuses an evaluation only when this matches."""
    import hashlib

    ev = to_container(cfg.eval)
    for k in ("checkpoint", "workers", "progress", "figures", "video", "demo_dataset", "threads", "chunk_steps"):
        ev.pop(k, None)
    blob = json.dumps({"eval": ev, "env": to_container(cfg.env)}, sort_keys=True)
    return hashlib.sha1(blob.encode()).hexdigest()[:10]


def run(cfg: DictConfig, run_dir: Path) -> dict:
    _check(cfg)
    e = cfg.eval
    t0 = time.time()
    torch.set_num_threads(int(e.threads))
    model_cfg, sizes, ck_path, attention = None, None, None, None
    experiment, train_seed = cfg.name, None
    fb_over = feedback_overrides(e) if e.policy == "model" else {}
    if e.policy == "model":
        ck, model_cfg, sizes = load_for_eval(e.checkpoint, fb_over)
        ck_path = ck["path"]
        attention = bool(model_cfg.attention)
        try:
            tconf = ckpt_io.config_of(ck)
            experiment, train_seed = tconf.get("name", experiment), tconf.get("seed")
        except (KeyError, TypeError, ValueError):
            pass
        if fb_over:  # another policy than the trained one: its own row in a report
            experiment = f"{experiment}@eval.feedback(" + ",".join(f"{k}={v:g}" for k, v in sorted(fb_over.items())) + ")"
    env_cfg = env_config_for(cfg, model_cfg)
    schedule = make_schedule(e.ingredients, e.heats, e.trials, e.seed_base, e.seed)
    from envs import EnvConfig

    home = list(EnvConfig().home_qpos) if "home_qpos" not in env_cfg else list(env_cfg["home_qpos"])
    policy_kw = dict(ckpt_path=ck_path, kind=str(e.policy), threads=int(e.threads), seed=int(e.seed),
                     random_radius=float(e.random_radius), home=home, feedback=fb_over or None)
    # head-camera frames are kept for the first episode (CAE figure, video) and the first video_episodes
    n_img = max(int(e.video_episodes) if e.video else 0, 1 if (e.figures or e.video or e.arrays_per_condition > 0) else 0)
    keep_images = {schedule[i].episode for i in range(min(len(schedule), n_img))}
    safety = to_container(e.safety)
    expert = to_container(cfg.collect.expert) if e.policy == "expert" else None
    acc = run_episodes(schedule, env_cfg, policy_kw, e.workers, e.chunk_steps, sizes, safety, keep_images,
                       bool(e.progress), int(e.threads), expert)
    frames_ep = schedule[0].episode if keep_images else None
    records = write_records(run_dir, schedule, acc, int(e.arrays_per_condition), frames_ep)
    title = f"Success rate ({cfg.name}, policy={e.policy})"
    summary = {"name": cfg.name, "seed": int(cfg.seed), "policy": str(e.policy), "checkpoint": ck_path,
               "experiment": experiment if e.policy == "model" else f"{e.policy}-policy", "train_seed": train_seed,
               "attention": attention,
               # the constant A of a gate-off model (1.0: the paper's ablation; model.fixed_attention)
               "fixed_attention": float(model_cfg.fixed_attention) if model_cfg is not None and not attention else None,
               "feedback": dataclasses.asdict(model_cfg.feedback) if model_cfg is not None else None,
               "feedback_override": fb_over, "eval_key": eval_key(cfg), **summarize(records, run_dir, title)}
    if e.figures or e.video:
        from egg_agent.analysis import figures as figs

        figures = {}
        if e.figures:
            figures = figs.eval_figures(run_dir, records, model_cfg, ck_path, demo_dataset=e.demo_dataset, env_cfg=env_cfg)
        if e.video and keep_images:
            ep0 = schedule[0].episode
            frames = acc.arrays(ep0)
            video = figs.attention_video(run_dir / "video.mp4", frames, model_cfg, fps=float(e.video_fps))
            if video:
                figures["video"] = str(video)
        summary["figures"] = figures
    summary["wall_s"] = round(time.time() - t0, 2)
    summary["workers"] = int(e.workers)
    summary["cpu_count"] = os.cpu_count()
    return summary

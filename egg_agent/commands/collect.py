"""``python -m egg_agent collect``: the privileged scripted expert (or a baseline) in the sim, through TorchRL
collectors, into a demo dataset (DESIGN.md "Data schema"; ``egg_agent.data.writer.EpisodeWriter``).

1. the plan: ``collect.ingredients`` x ``collect.heats`` x ``collect.trials`` episodes, each with its own
   seed (``1000 * seed + trial``) and key (``"plain@190#3"``; baselines ``"replay:..."``/``"random:..."``);
2. episodes already in ``collect.out`` are skipped (resume after Ctrl-C or a kill);
3. ``Collector`` (``collect.workers=1``) or ``MultiSyncCollector`` (spawned worker processes) runs
   ``egg_agent.collect.ScheduledEggEnv``; every complete episode is written at once (memory-mapped,
   atomically) with its metadata: ingredient, heat, trial, seed, mode, outcome, source "sim", and the
   expert's phase per step as the ``"expert_phase"`` int64 [T] key;
4. ``summary.json``: ``{"episodes", "success_rate", "dataset", "by_condition": {"plain@190": {"success",
   "trials", "failures"}}, ...}`` over the whole plan (resumed episodes included).
"""

from __future__ import annotations

import time
from dataclasses import fields
from pathlib import Path

from omegaconf import DictConfig

from egg_agent.collect import MODES, run_plan, summarize_outcomes
from egg_agent.config import to_container
from egg_agent.errors import ConfigError
from egg_agent.logging_utils import note, progress

IMAGE_KEYS = (("observation", "image", "whole"), ("observation", "image", "trimmed"))


def env_overrides_from(cfg_env) -> dict:
    """The ``env`` node's fields that differ from :class:`envs.config.EnvConfig`'s defaults (without the
    per-episode ingredient/heat)."""
    from envs.config import EnvConfig

    d = to_container(cfg_env) if isinstance(cfg_env, DictConfig) else dict(cfg_env or {})
    base = EnvConfig()
    out = {}
    names = {f.name for f in fields(EnvConfig)}
    for k, v in d.items():
        if k in ("ingredient", "heat") or k not in names:
            continue
        dv = getattr(base, k)
        norm = list(dv) if isinstance(dv, tuple) else dv
        if v != norm:
            out[k] = tuple(v) if isinstance(dv, tuple) and isinstance(v, list) else v
    return out


def collect_plan(plan, out_dir, *, workers: int = 1, env_overrides: dict | None = None,
                 expert_cfg: dict | None = None, images: bool = True, show_progress: bool = True,
                 frames_per_worker: int = 32, extra: dict | None = None) -> dict:
    """Run ``plan`` (skipping keys already in ``out_dir``) and write every episode; returns the summary."""
    from egg_agent.data.writer import EpisodeWriter
    from envs.config import EnvConfig

    image_size = int((env_overrides or {}).get("image_size", EnvConfig().image_size))
    writer = EpisodeWriter(out_dir, image_size=image_size if images else None, source="sim",
                           extra={"collect": {"env_overrides": {k: list(v) if isinstance(v, tuple) else v
                                                                 for k, v in (env_overrides or {}).items()},
                                              "expert": dict(expert_cfg or {}), **(extra or {})}})
    keys = {s.key for s in plan}
    done_before = writer.done_keys() & keys
    todo = [s for s in plan if s.key not in done_before]
    if done_before:
        note(f"collect: resuming {out_dir}: {len(done_before)} of {len(plan)} episodes already there")
    bar = progress(len(plan), "collect", enabled=show_progress)
    bar.update(len(done_before))
    stats = {"ok": sum(1 for e in writer.meta["episodes"] if e.get("key") in keys and (e.get("outcome") or {}).get("success")),
             "n": len(done_before), "steps": 0}
    t0 = time.perf_counter()

    def on_episode(spec, td, outcome):
        if not images:
            for k in IMAGE_KEYS:
                if k in td.keys(include_nested=True):
                    td = td.exclude(k)
        meta = {**spec.meta(), "outcome": outcome, "source": "sim"}
        writer.append(td, meta)
        stats["n"] += 1
        stats["ok"] += int(bool(outcome.get("success")))
        stats["steps"] += int(td.batch_size[0])
        bar.update(1)
        bar.set_postfix(success=f"{stats['ok'] / max(1, stats['n']):.0%}", last=f"{spec.key}:{'ok' if outcome.get('success') else ','.join(outcome.get('reasons', []))}")

    try:
        run_plan(todo, on_episode, workers=workers, env_overrides=env_overrides, expert_cfg=expert_cfg,
                 frames_per_worker=frames_per_worker)
    except KeyboardInterrupt:
        bar.close()
        note(f"collect: interrupted; {len(writer.done_keys() & keys)} of {len(plan)} episodes are in {out_dir} "
             f"(run again with collect.out={out_dir} to resume)")
        raise SystemExit(130) from None
    finally:
        bar.close()
    wall = time.perf_counter() - t0
    entries = [e for e in writer.meta["episodes"] if e.get("key") in keys]
    summary = summarize_outcomes(entries)
    new = len(todo)
    summary.update({
        "dataset": str(Path(out_dir).resolve()),
        "mode": plan[0].mode if plan else None,
        "workers": int(max(1, min(workers, max(1, new)))),
        "collected": new,
        "resumed": len(done_before),
        "wall_s": round(wall, 2),
        "episodes_per_min": round(60.0 * new / wall, 3) if new and wall > 0 else None,
        "steps": stats["steps"],
        "mean_episode_steps": round(stats["steps"] / new, 1) if new else None,
    })
    writer.set_fields(collect_summary={k: v for k, v in summary.items() if k != "by_condition"})
    return summary


def collect_dataset(cfg: DictConfig, out_dir: Path) -> dict:
    """The ``collect`` command's work into ``out_dir`` (resumable): plan from ``cfg.collect``, env from
    ``cfg.env``; returns the summary dict (the train command uses it to build a demo set on demand)."""
    from egg_agent.baselines import expert_plan, random_plan, replay_plan

    c = cfg.collect
    if c.mode not in MODES:
        raise ConfigError(f"collect.mode: expected one of {list(MODES)}, got {c.mode!r}")
    if c.frames_per_worker < 1:
        raise ConfigError(f"collect.frames_per_worker: expected an integer >= 1, got {c.frames_per_worker!r}")
    if not 0 <= int(cfg.seed) < 1000:
        raise ConfigError(f"seed: expected 0 <= seed < 1000 for collection (demo seeds are 1000*seed + trial), got {cfg.seed!r}")
    from envs.ingredients import INGREDIENTS

    for ing in c.ingredients:
        if ing not in INGREDIENTS:
            raise ConfigError(f"collect.ingredients: expected names from {sorted(INGREDIENTS)}, got {ing!r}")
    from envs.expert import ExpertConfig

    expert = to_container(c.expert) if isinstance(c.expert, DictConfig) else dict(c.expert or {})
    try:
        ExpertConfig().replace(**expert)
    except TypeError as e:
        raise ConfigError(f"collect.expert: {e}") from None
    ings, heats = list(c.ingredients), [float(h) for h in c.heats]
    if c.mode == "expert":
        plan = expert_plan(ings, heats, c.trials, cfg.seed, c.first_trial)
    elif c.mode == "random":
        plan = random_plan(ings, heats, c.trials, cfg.seed, c.first_trial)
    else:
        if not c.replay_from:
            raise ConfigError("collect.replay_from: expected an expert dataset folder for collect.mode=replay, got null")
        plan = replay_plan(str(c.replay_from), ings, heats, c.trials, cfg.seed, c.replay_seed_offset, c.first_trial)
    return collect_plan(plan, Path(out_dir), workers=c.workers, env_overrides=env_overrides_from(cfg.env),
                        expert_cfg=expert, images=c.images, show_progress=c.progress,
                        frames_per_worker=c.frames_per_worker)


def run(cfg: DictConfig, run_dir: Path) -> dict:
    out = Path(cfg.collect.out) if cfg.collect.out else run_dir / "dataset"
    return collect_dataset(cfg, out)

"""Demo collection: a plan of episodes played by in-env actors (the privileged scripted expert, an
open-loop replay, random smooth motion) into a dataset (docs/design.md, "Data schema";
:class:`egg_agent.data.writer.EpisodeWriter`).

1. the plan: ``collect.ingredients`` x ``collect.heats`` x ``collect.trials`` episodes, trial-major, each
   with its demo seed (``1000 * seed + trial``, :func:`~egg_agent.rollout.episodes.episode_seed`) and key
   (``"plain@190#3"``; baselines ``"replay:..."`` / ``"random:..."``);
2. episodes already in the dataset are skipped (resume after Ctrl-C or a kill);
3. :func:`~egg_agent.rollout.runner.run_schedule` plays the rest (``collect.workers`` processes); every
   complete episode is written at once (memory-mapped, atomically) with its metadata: ingredient, heat,
   trial, seed, mode, outcome, source "sim", and the actor's phase per step as ``"expert_phase"`` [T];
   with ``collect.scene_measures`` also the scene per step under ``"scene"`` (:data:`SCENE_KEYS`: the egg's
   mean doneness, the pan's occluded fraction, the blade tip's position), the targets of
   :mod:`egg_agent.analysis.probes`;
4. the summary: ``{"episodes", "success_rate", "dataset", "by_condition", ...}`` over the whole plan
   (resumed episodes included).

Baselines: **replay** (``collect.mode=replay collect.replay_from=<expert dataset>``) replays, for trial
``t`` of a condition, the recording of trial ``t+1`` (cyclically) of that condition on the seed
``1000*seed + t + collect.replay_seed_offset``, never the recording's own; **random**
(``collect.mode=random``) is :class:`envs.expert.RandomMotion`.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import fields
from pathlib import Path

import numpy as np
import torch
from omegaconf import DictConfig

from egg_agent.config import to_container
from egg_agent.errors import ConfigError, DataError
from egg_agent.logs import note, progress
from egg_agent.rollout.episodes import (
    EpisodeSpec,
    condition_label,
    episode_seed,
    make_schedule,
    summarize_outcomes,
)
from egg_agent.rollout.runner import EpisodeAccumulator, reindex, run_schedule

COLLECT_MODES = ("expert", "replay", "random")
IMAGE_KEYS = (("observation", "image", "whole"), ("observation", "image", "trimmed"))
#: the keys of a collected step that the dataset keeps
STEP_KEYS = ("observation", ("next", "done"), ("next", "terminated"), ("next", "truncated"), "action",
             ("actor", "phase"))
#: ``collect.scene_measures``: the env's per-step scene entries (docs/sim.md, "Scene measures") and where an
#: episode stores them: the state of the scene the step's observation shows
SCENE_KEYS = {("info", "doneness"): ("scene", "doneness"), ("info", "pan_occlusion"): ("scene", "pan_occlusion"),
              ("info", "raw"): ("scene", "raw"),
              ("info", "turner_tip"): ("scene", "turner_tip")}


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


def episode_from_steps(steps, action_key="action"):
    """The schema's episode TensorDict [T] from the collected steps of one episode; ``action_key``: the
    entry stored as the ``"action"`` (DAgger: the expert's label ``("actor", "action")``)."""
    out = steps.select(*STEP_KEYS[:-1]).clone()
    if ("info", "doneness") in steps.keys(True):  # collected with scene_measures
        for src, dst in SCENE_KEYS.items():
            out.set(dst, steps.get(src).to(torch.float32).clone())
    if action_key != "action":
        out.set("action", steps.get(action_key).clone())
    out.set("expert_phase", steps.get(("actor", "phase")).to(torch.int64).clone())
    return out


def replay_plan(source, ingredients: Sequence[str], heats: Sequence[float], trials: int, base_seed: int = 0,
                seed_offset: int = 500, first_trial: int = 0) -> list[EpisodeSpec]:
    """Open-loop replays: for every (ingredient, heat, trial) a recorded expert episode of that condition
    (another trial's when there are several) replayed on a seed different from its recording's."""
    from egg_agent.data import EggDataset

    ds = source if not isinstance(source, str) else EggDataset(source)
    by_cond: dict[str, list[int]] = {}
    for i, e in enumerate(ds.episodes):
        if e.get("mode", "expert") != "expert" or e.get("ingredient") is None:
            continue
        by_cond.setdefault(condition_label(e["ingredient"], e["heat"]), []).append(i)
    plan = make_schedule(ingredients, heats, trials, seed=base_seed, mode="replay", first_trial=first_trial)
    for spec in plan:
        rec = by_cond.get(spec.condition)
        if not rec:
            raise DataError(f"{ds.root}: no expert episode of {spec.condition} to replay (has {sorted(by_cond)})")
        i = rec[(spec.trial + 1) % len(rec)]
        entry = ds.episodes[i]
        td = ds.load_episode(i, with_features=False)
        seed = episode_seed(spec.trial, base_seed) + seed_offset
        while seed == int(entry.get("seed", -1)):
            seed += 1
        spec.seed = seed
        spec.replay_actions = np.asarray(td.get("action").numpy(), np.float64)
        spec.replay_phases = td.get("expert_phase").numpy() if "expert_phase" in td.keys() else None
        spec.replay_of = entry.get("key")
    return plan


def collect_plan(plan, out_dir, *, workers: int = 1, env_overrides: dict | None = None,
                 expert_cfg: dict | None = None, images: bool = True, show_progress: bool = True,
                 frames_per_worker: int = 32, random_duration=(180, 360), command_noise: float = 0.0,
                 command_noise_corr: float = 0.9, scene_measures: bool = False) -> dict:
    """Run ``plan`` (skipping keys already in ``out_dir``) and write every episode; returns the summary.
    ``scene_measures``: also store the scene per step (:data:`SCENE_KEYS`)."""
    from egg_agent.data.writer import EpisodeWriter
    from envs.config import EnvConfig

    env_overrides = dict(env_overrides or {})
    image_size = int(env_overrides.get("image_size", EnvConfig().image_size))
    noise = {"command_noise": float(command_noise), "command_noise_corr": float(command_noise_corr)}
    writer = EpisodeWriter(out_dir, image_size=image_size if images else None, source="sim",
                           extra={"collect": {"env_overrides": {k: list(v) if isinstance(v, tuple) else v
                                                                 for k, v in env_overrides.items()},
                                              "expert": dict(expert_cfg or {}), **noise}})
    keys = {s.key for s in plan}
    done_before = writer.done_keys() & keys
    todo = reindex([s for s in plan if s.key not in done_before])
    if done_before:
        note(f"collect: resuming {out_dir}: {len(done_before)} of {len(plan)} episodes already there")
    bar = progress(len(plan), "collect", enabled=show_progress)
    bar.update(len(done_before))
    stats = {"ok": sum(1 for e in writer.meta["episodes"] if e.get("key") in keys and (e.get("outcome") or {}).get("success")),
             "n": len(done_before), "steps": 0}
    t0 = time.perf_counter()
    by_index = {s.index: s for s in todo}

    def on_episode(eid, steps, outcome):
        spec = by_index[eid]
        td = episode_from_steps(steps)
        if not images:
            td = td.exclude(*IMAGE_KEYS)
        writer.append(td, {**spec.meta(), "outcome": outcome, "source": "sim"})
        stats["n"] += 1
        stats["ok"] += int(bool(outcome.get("success")))
        stats["steps"] += int(td.batch_size[0])
        bar.update(1)
        bar.set_postfix(success=f"{stats['ok'] / max(1, stats['n']):.0%}",
                        last=f"{spec.key}:{'ok' if outcome.get('success') else ','.join(outcome.get('reasons', []))}")

    env_kwargs = dict(env_cfg=env_overrides, expert_cfg=dict(expert_cfg or {}), random_duration=tuple(random_duration),
                      end_on_nonfinite=True, scene_measures=bool(scene_measures), **noise)
    step_keys = (*STEP_KEYS, *SCENE_KEYS) if scene_measures else STEP_KEYS
    try:
        run_schedule(todo, EpisodeAccumulator(lambda eid: step_keys, on_episode), env_kwargs=env_kwargs,
                     workers=workers, frames_per_worker=frames_per_worker)
    except KeyboardInterrupt:
        bar.close()
        note(f"collect: interrupted; {len(writer.done_keys() & keys)} of {len(plan)} episodes are in {out_dir} "
             f"(run again with collect.out={out_dir} to resume)")
        raise SystemExit(130) from None
    finally:
        bar.close()
    wall = time.perf_counter() - t0
    summary = summarize_outcomes([e for e in writer.meta["episodes"] if e.get("key") in keys])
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
    ``cfg.env``; returns the summary (``train`` calls it to build a demo set on demand)."""
    c = cfg.collect
    if c.mode not in COLLECT_MODES:
        raise ConfigError(f"collect.mode: expected one of {list(COLLECT_MODES)}, got {c.mode!r}")
    if not 0 <= int(cfg.seed) < 1000:
        raise ConfigError(f"seed: expected 0 <= seed < 1000 for collection (demo seeds are 1000*seed + trial), got {cfg.seed!r}")
    from envs.expert import ExpertConfig
    from envs.ingredients import INGREDIENTS

    for ing in c.ingredients:
        if ing not in INGREDIENTS:
            raise ConfigError(f"collect.ingredients: expected names from {sorted(INGREDIENTS)}, got {ing!r}")
    expert = to_container(c.expert) if isinstance(c.expert, DictConfig) else dict(c.expert or {})
    try:
        ExpertConfig().replace(**expert)
    except TypeError as e:
        raise ConfigError(f"collect.expert: {e}") from None
    ings, heats = list(c.ingredients), [float(h) for h in c.heats]
    if c.mode == "replay":
        if not c.replay_from:
            raise ConfigError("collect.replay_from: expected an expert dataset folder for collect.mode=replay, got null")
        plan = replay_plan(str(c.replay_from), ings, heats, c.trials, cfg.seed, c.replay_seed_offset, c.first_trial)
    else:
        plan = make_schedule(ings, heats, c.trials, seed=int(cfg.seed), mode=str(c.mode), first_trial=c.first_trial)
    return collect_plan(plan, Path(out_dir), workers=c.workers, env_overrides=env_overrides_from(cfg.env),
                        expert_cfg=expert, images=c.images, show_progress=c.progress,
                        frames_per_worker=c.frames_per_worker, random_duration=tuple(c.random_duration),
                        command_noise=c.command_noise, command_noise_corr=c.command_noise_corr,
                        scene_measures=bool(c.scene_measures))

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
  safety events, joint angles/torques, tactile, turner tip [T, 3] (x, y, z in the world frame), with
  ``eval.scene_measures`` the pan's occluded fraction and the mean doneness [T, 1]; the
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
from tensordict import TensorDictBase

from egg_agent.analysis.tables import by_condition, success_table
from egg_agent.atomic import atomic_path, write_json, write_text
from egg_agent.config import feedback_overrides, to_container
from egg_agent.data.config import OUT_OF_RANGE
from egg_agent.errors import ConfigError
from egg_agent.logs import note
from egg_agent.rollout.episodes import make_schedule
from egg_agent.rollout.faults import FAULTS_TAG, fault_label, parse_faults
from egg_agent.rollout.runner import EpisodeAccumulator, make_actor_policy, run_schedule
from egg_agent.rollout.safety import SAFETY_EVENTS
from egg_agent.training import checkpoint as ckpt_io


class EvalPolicy(torch.nn.Module):
    """The collector policy of a ``"policy"`` episode, under ``torch.no_grad``: ``kind`` "model" (the
    checkpoint's trained policy, in eval mode; ``feedback``: ``eval.feedback``'s rates replacing the trained
    ones; a list of checkpoints: their :class:`~egg_agent.policy.ensemble.EnsemblePolicy`, ``eval.ensemble``)
    or "hold" (command the current joint angles: a floor)."""

    def __init__(self, ckpt_path: str | list[str] | None, kind: str = "model", threads: int = 1,
                 feedback: dict | None = None, faults: list | None = None, out_of_range: str | None = None,
                 ensemble_mode: str = "mean", exit_gate: dict | None = None):
        super().__init__()
        torch.set_num_threads(int(threads))
        self.kind = kind
        self.policy = None
        if kind == "model":
            paths = [str(p) for p in ckpt_path] if isinstance(ckpt_path, (list, tuple)) else [str(ckpt_path)]
            members = [self._load(p, feedback, faults, out_of_range, exit_gate) for p in paths]
            if len(members) == 1:
                self.policy = members[0][0]
            else:
                from egg_agent.policy.ensemble import EnsemblePolicy
                from egg_agent.policy.registry import state_keys, state_sizes_of

                keys = state_keys()
                self.policy = EnsemblePolicy([m for m, _ in members], [keys[n] for n in state_sizes_of(members[0][1])],
                                             ensemble_mode)
            self.policy.eval()

    @staticmethod
    def _load(path: str, feedback, faults, out_of_range, exit_gate=None):
        from egg_agent.policy.model import load_policy_checkpoint

        policy, model, *_ = load_policy_checkpoint(path, image_input="image", feedback=feedback, out_of_range=out_of_range,
                                                   **(exit_gate or {}))
        if faults:  # eval.faults: on what the policy reads (egg_agent/rollout/faults.py)
            from egg_agent.rollout.faults import FaultyPolicy, parse_faults

            io, mtrnn, act = policy.module
            policy = FaultyPolicy(io, mtrnn, act, parse_faults(faults), model.layout)
        return policy.eval(), model

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        with torch.no_grad():
            if self.kind == "model":
                return self.policy(td)
            td.set("action", td.get(("observation", "joint_angle")).to(torch.float32).clone())
            return td


def make_eval_policy(ckpt_path: str | list[str] | None, kind: str = "model", threads: int = 1,
                     feedback: dict | None = None, faults: list | None = None,
                     out_of_range: str | None = None, ensemble_mode: str = "mean", exit_gate: dict | None = None) -> EvalPolicy:
    """Policy factory for the collector workers (each loads the checkpoint itself; a list: an ensemble);
    ``faults``: the ``eval.faults`` entries as plain dicts; ``out_of_range``: ``eval.out_of_range`` (None:
    as trained); ``exit_gate``: ``{"exit_threshold", "exit_oracle"}`` of ``eval`` (``model.exit_flag`` models)."""
    return EvalPolicy(ckpt_path, kind, threads, feedback, faults, out_of_range, ensemble_mode, exit_gate)


# --------------------------------------------------------------------------------------------------
# episodes -> records and arrays

#: per-step keys kept for the episode arrays (root of the step = what the policy saw and did)
STEP_KEYS = {
    "action": "action",
    "joint_angle": ("observation", "joint_angle"),
    "joint_torque": ("observation", "joint_torque"),
    "tactile": ("observation", "tactile"),
    "turner_tip": ("info", "turner_tip"),
    "pan_occlusion": ("info", "pan_occlusion"),  # eval.scene_measures only
    "doneness": ("info", "doneness"),  # eval.scene_measures only
    "raw": ("info", "raw"),  # eval.scene_measures only: raw particles in the pan (the outcome's raw, every step)
    "attention": ("mtrnn", "attention"),
    "cs": ("mtrnn", "cs"),
    "u_cs": ("mtrnn", "u_cs"),
    "cf": ("mtrnn", "cf"),
    "y_io": ("mtrnn", "y_io"),
    "input": ("mtrnn", "input"),
    "exit_prob": ("exit", "prob"),  # model.exit_flag only: the exit detector's p[t] (the flag is input's last dim)
    "feature_whole": ("observation", "feature", "whole"),
    "feature_trimmed": ("observation", "feature", "trimmed"),
}
NEXT_KEYS = {"command": ("next", "safety", "command"), "safety": ("next", "safety", "event")}
IMAGE_KEY = ("observation", "image", "whole")
TRIM_KEY = ("observation", "image", "trimmed")


def episode_record(spec, outcome: dict, arrays: dict) -> dict:
    """One JSON line: the condition, the sim's outcome and the safety events of one episode."""
    ev = arrays.get("safety")
    counts = {e: int(ev[:, j].sum()) for j, e in enumerate(SAFETY_EVENTS)} if ev is not None else {e: 0 for e in SAFETY_EVENTS}
    first = None
    if ev is not None and ev.any():
        t, j = np.argwhere(ev)[0]
        first = {"event": SAFETY_EVENTS[int(j)], "step": int(t)}
    cmd = arrays.get("command")
    rec = {
        **spec.record(),
        "condition": spec.condition,
        **outcome,
        "safety": counts,
        "safety_first": first,
        "commands_finite": bool(np.isfinite(cmd).all()) if cmd is not None else True,
    }
    att = arrays.get("attention")
    att = None if att is None else att[np.isfinite(att)]  # a non-finite fault (noise std .inf) may make A NaN
    if att is not None and att.size:
        rec["attention_mean"] = round(float(att.mean()), 5)
        rec["attention_min"] = round(float(att.min()), 5)
        rec["attention_max"] = round(float(att.max()), 5)
    return rec


#: ``eval.policy``: the checkpoint's model, or a baseline on the same seeds: the scripted expert (an upper
#: reference), random smooth motion (:class:`envs.expert.RandomMotion`) or "hold" (keep the current pose)
POLICIES = ("model", "expert", "random", "hold")
#: the in-env actor of a baseline policy (the others act through the collector: mode "policy")
ACTOR_POLICIES = ("expert", "random")
FRAMES_KEPT = 8


def _check(cfg: DictConfig) -> None:
    e = cfg.eval
    if e.policy not in POLICIES:
        raise ConfigError(f"eval.policy: expected one of {list(POLICIES)}, got {e.policy!r}")
    if e.out_of_range is not None and e.out_of_range not in OUT_OF_RANGE:
        raise ConfigError(f"eval.out_of_range: expected null (as trained) or one of {list(OUT_OF_RANGE)}, "
                          f"got {e.out_of_range!r}")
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
    from egg_agent.policy.model import load_policy_checkpoint

    ck = ckpt_io.load(checkpoint)
    if not ckpt_io.mtrnn_trained(ck):
        raise ConfigError(f"{ck['path']}: its MTRNN was never trained (stages done: {', '.join(ck['done_stages']) or 'none'}); "
                          f"train one on these CAEs with `train train.cae_from=<this run dir>`")
    try:
        _, model, model_cfg, _ = load_policy_checkpoint(ck, image_input="image", feedback=feedback)
    except (KeyError, RuntimeError, ValueError) as err:
        raise ConfigError(f"{ck['path']}: cannot build the policy from this checkpoint "
                          f"({type(err).__name__}: {str(err).splitlines()[0] if str(err) else ''})") from None
    from egg_agent.policy.registry import state_sizes_of

    return ck, model_cfg, state_sizes_of(model)


def checkpoint_identity(ck: dict, default_name: str) -> tuple[str, object, str]:
    """``(experiment, training seed, policy name)`` of a loaded checkpoint: its run's ``name`` (with
    ``@dagger_round(k)`` for a policy before DAgger's last round), ``seed`` and ``policy`` group."""
    from egg_agent.policy.registry import policy_name_of

    experiment, train_seed, policy_name = default_name, None, "mtrnn"
    try:
        tconf = ckpt_io.config_of(ck)
        experiment, train_seed = tconf.get("name", experiment), tconf.get("seed")
        policy_name = policy_name_of(tconf)
        if ck.get("stage") == "dagger" and "dagger" not in list(ck.get("done_stages", [])):
            # a policy before DAgger's last round (checkpoints/round_<k>.pt): a rung of its own
            experiment = f"{experiment}@dagger_round({int(ck['epoch']) // int(tconf['train']['dagger']['epochs'])})"
    except (KeyError, TypeError, ValueError, AttributeError):
        pass
    return experiment, train_seed, policy_name


def ensemble_members(e, ck: dict, model_cfg, sizes: dict, feedback: dict | None):
    """``eval.ensemble`` checked against ``eval.checkpoint`` (loaded: ``ck``, ``model_cfg``, ``sizes``): every
    member is another training run of the same experiment and policy, with the same inputs, state sizes and
    sensor range. Returns ``(checkpoint paths, the ensemble's state sizes, training seeds)``, eval.checkpoint's
    first; a member that differs is a one-line :class:`ConfigError` naming it."""
    from egg_agent.policy.ensemble import ensemble_state_sizes
    from egg_agent.policy.model import checkpoint_out_of_range

    if e.faults:
        raise ConfigError("eval.faults: not with eval.ensemble (each member would draw its own noise); "
                          "evaluate the members one by one")
    name, seed, policy = checkpoint_identity(ck, "")
    paths, seeds = [ck["path"]], [seed]
    for i, member in enumerate(e.ensemble):
        field = f"eval.ensemble[{i}]"
        try:
            ck_m, cfg_m, sizes_m = load_for_eval(str(ckpt_io.find_policy(member, str(e.checkpoint_choice))), feedback)
        except ConfigError as err:
            raise ConfigError(f"{field}: {err}") from None
        name_m, seed_m, policy_m = checkpoint_identity(ck_m, "")
        for what, mine, theirs in (("experiment", name_m, name), ("policy", policy_m, policy),
                                   ("modalities", list(cfg_m.modalities), list(model_cfg.modalities)),
                                   ("CAE image size", cfg_m.cae.image_size, model_cfg.cae.image_size),
                                   ("recurrent state sizes", sizes_m, sizes),
                                   ("data.out_of_range", checkpoint_out_of_range(ck_m), checkpoint_out_of_range(ck))):
            if mine != theirs:
                raise ConfigError(f"{field}: {ck_m['path']} has {what} {mine!r}, eval.checkpoint has {theirs!r} "
                                  f"(an ensemble is training runs of one recipe)")
        if ck_m["path"] in paths:
            raise ConfigError(f"{field}: {ck_m['path']} is already a member (eval.checkpoint or an earlier entry)")
        paths.append(ck_m["path"])
        seeds.append(seed_m)
    return paths, ensemble_state_sizes(sizes, len(paths)), seeds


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


def episode_keys(keep_images) -> callable:
    """The step keys the evaluation keeps of episode ``eid`` (head-camera frames only for ``keep_images``)."""
    base = list(STEP_KEYS.values()) + list(NEXT_KEYS.values())
    with_images = base + [IMAGE_KEY, TRIM_KEY]
    keep = set(keep_images or ())
    return lambda eid: with_images if eid in keep else base


def run_episodes(schedule, env_cfg: dict, policy_kw: dict, workers: int, chunk: int, state_sizes: dict | None,
                 safety: dict, keep_images=(), show_progress: bool = False, threads: int = 1,
                 expert: dict | None = None, random_duration=(180, 360),
                 takeover_step: int | None = None, scene_measures: bool = False) -> EpisodeAccumulator:
    """Play ``schedule`` through the safety guard; returns the accumulated episodes. An actor schedule
    (mode expert / random) is driven by its in-env actor, a ``"policy"`` one by ``policy_kw``'s policy."""
    acc = EpisodeAccumulator(episode_keys(keep_images))
    actor = bool(schedule) and schedule[0].mode != "policy"
    pol_fn = make_actor_policy if actor else partial(make_eval_policy, **policy_kw)
    env_kwargs = dict(env_cfg=env_cfg, expert_cfg=dict(expert or {}), random_duration=tuple(random_duration),
                      safety=safety, state_sizes=state_sizes, label_expert=takeover_step is not None and not actor,
                      takeover_step=takeover_step, scene_measures=scene_measures)
    return run_schedule(schedule, acc, env_kwargs=env_kwargs, policy_factory=pol_fn, workers=workers,
                        frames_per_worker=chunk, threads=threads, show_progress=show_progress, desc="evaluate")


def episode_arrays(acc: EpisodeAccumulator, eid: int) -> dict[str, np.ndarray]:
    """The per-step arrays of episode ``eid`` (``STEP_KEYS`` / ``NEXT_KEYS`` names, images as
    ``image_whole`` / ``image_trimmed``)."""
    steps = acc.steps(eid)
    if steps is None:
        return {}
    names = {**STEP_KEYS, **NEXT_KEYS, "image_whole": IMAGE_KEY, "image_trimmed": TRIM_KEY}
    have = set(steps.keys(True))
    return {n: steps.get(k).numpy() for n, k in names.items() if k in have}


def _save_npz(path: Path, arrays: dict) -> None:
    with atomic_path(path, suffix=".npz") as tmp:
        with open(tmp, "wb") as f:
            np.savez_compressed(f, **arrays)


def write_records(run_dir: Path, schedule, acc: EpisodeAccumulator, arrays_per_condition: int,
                  frames_episode: int | None, faults: list[dict] | None = None) -> list[dict]:
    records = []
    arr_dir = run_dir / "arrays"
    for spec in schedule:
        arrays = episode_arrays(acc, spec.index)
        rec = episode_record(spec, acc.outcome[spec.index], arrays)
        rec["faults"] = list(faults or [])
        rec["arrays"] = None
        if spec.trial < arrays_per_condition or spec.index == frames_episode:
            keep = {k: v for k, v in arrays.items() if not k.startswith("image_")}
            if spec.index == frames_episode:
                for view in ("whole", "trimmed"):
                    imgs = arrays.get(f"image_{view}")
                    if imgs is not None and len(imgs):
                        idx = np.linspace(0, len(imgs) - 1, min(FRAMES_KEPT, len(imgs))).round().astype(int)
                        keep[f"frames_{view}"] = imgs[idx]
                        keep["frames_step"] = idx
            keep["meta"] = np.array(json.dumps({k: rec[k] for k in ("episode", "ingredient", "heat", "seed", "trial",
                                                                     "success", "reasons")}))
            name = f"ep_{spec.index:04d}.npz"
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
    # the episodes that did not end at home: how near home they came after leaving it (a stalled exit is
    # a small gap; a policy that never turned for home, a large one)
    gaps = [float(r["home_gap_rad"]) for r in records if r.get("end") != "home" and r.get("home_gap_rad") is not None]
    out["home_gap_rad_not_home"] = round(sum(gaps) / len(gaps), 3) if gaps else None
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
    for k, off in (("faults", []), ("scene_measures", False), ("ensemble", []),
                   ("ensemble_mode", "mean"), ("exit_threshold", None), ("exit_oracle", None)):  # keys added later, at their defaults: the key of
        if ev.get(k) == off:  # an evaluation without them is the one it had before they existed
            ev.pop(k)
    blob = json.dumps({"eval": ev, "env": to_container(cfg.env)}, sort_keys=True)
    return hashlib.sha1(blob.encode()).hexdigest()[:10]


def evaluate(cfg: DictConfig, run_dir: Path) -> dict:
    """The ``evaluate`` command's work: the rollouts, records, table, figures; returns the summary."""
    _check(cfg)
    e = cfg.eval
    t0 = time.time()
    torch.set_num_threads(int(e.threads))
    model_cfg, sizes, ck_path, attention, policy_name, out_of_range = None, None, None, None, None, None
    members = None  # eval.ensemble: every member's checkpoint, eval.checkpoint's first
    experiment, train_seed = cfg.name, None
    fb_over = feedback_overrides(e) if e.policy == "model" else {}
    if e.policy == "model":
        from egg_agent.policy.model import checkpoint_out_of_range
        from egg_agent.policy.registry import policy_label

        ck, model_cfg, sizes = load_for_eval(str(ckpt_io.find_policy(e.checkpoint, str(e.checkpoint_choice))), fb_over)
        ck_path = ck["path"]
        attention = bool(model_cfg.attention)
        experiment, train_seed, policy_name = checkpoint_identity(ck, experiment)
        kind = str(getattr(model_cfg, "attention_kind", "paper")) if attention else None
        experiment = policy_label(experiment, policy_name, kind)  # e.g. paper_cpu@policy(act): a row of its own
        if e.ensemble:  # eval.ensemble: these checkpoints and eval.checkpoint's acting as one (eval.ensemble_mode)
            members, sizes, seeds = ensemble_members(e, ck, model_cfg, sizes, fb_over)
            mode = "" if e.ensemble_mode == "mean" else f",{e.ensemble_mode}"
            experiment, train_seed = f"{experiment}@ensemble({len(members)}{mode})", "+".join(str(x) for x in seeds)
        if fb_over:  # another policy than the trained one: its own row in a report
            experiment = f"{experiment}@eval.feedback(" + ",".join(f"{k}={v:g}" for k, v in sorted(fb_over.items())) + ")"
        trained_range = checkpoint_out_of_range(ck)
        out_of_range = str(e.out_of_range or trained_range)
        if out_of_range != trained_range:  # deployed with another sensor range than trained: its own row
            experiment = f"{experiment}@eval.out_of_range({out_of_range})"
        if e.takeover_step is not None:  # the expert finishes the episode: its own row too
            experiment = f"{experiment}@takeover({int(e.takeover_step)})"
        if (e.exit_threshold is not None or e.exit_oracle is not None) and not getattr(model_cfg, "exit_flag", False):
            raise ConfigError(f"eval.exit_threshold / eval.exit_oracle: {ck_path} has no exit flag (train with model.exit_flag=true)")
        if e.exit_threshold is not None:  # another gate than the trained one: its own row
            experiment = f"{experiment}@eval.exit_threshold({float(e.exit_threshold):g})"
        if e.exit_oracle is not None:  # the privileged diagnostic: its own row
            experiment = f"{experiment}@exit_oracle({float(e.exit_oracle):g})"
    exit_kw = {k: float(e[k]) for k in ("exit_threshold", "exit_oracle") if e.policy == "model" and e[k] is not None}
    scene_measures = bool(e.scene_measures) or "exit_oracle" in exit_kw  # the oracle reads the sim's doneness
    faults = parse_faults(e.faults) if e.policy == "model" else []
    for i, f in enumerate(faults):
        if f.modality not in model_cfg.modalities:
            raise ConfigError(f"eval.faults[{i}].modality: expected a modality of the checkpoint's model "
                              f"({', '.join(model_cfg.modalities)}), got {f.modality!r}")
    if e.faults and e.policy != "model":
        note(f"note: eval.faults ignored for eval.policy={e.policy} (faults act on a trained policy's inputs)")
    if faults:  # a fault set: its own row, and a column of the report's robustness table
        experiment = f"{experiment}{FAULTS_TAG}{fault_label(faults)})"
    env_cfg = env_config_for(cfg, model_cfg)
    mode = str(e.policy) if e.policy in ACTOR_POLICIES else "policy"
    schedule = make_schedule(e.ingredients, e.heats, e.trials, seed=int(e.seed), base=int(e.seed_base), mode=mode,
                             trial_major=False)
    policy_kw = dict(ckpt_path=members or ck_path, kind=str(e.policy), threads=int(e.threads), feedback=fb_over or None,
                     faults=[f.record() for f in faults] or None,
                     out_of_range=out_of_range, ensemble_mode=str(e.ensemble_mode), exit_gate=exit_kw or None)
    # head-camera frames are kept for the first episode (CAE figure, video) and the first video_episodes
    n_img = max(int(e.video_episodes) if e.video else 0, 1 if (e.figures or e.video or e.arrays_per_condition > 0) else 0)
    keep_images = {schedule[i].index for i in range(min(len(schedule), n_img))}
    safety = to_container(e.safety)
    expert = to_container(cfg.collect.expert)
    acc = run_episodes(schedule, env_cfg, policy_kw, e.workers, e.chunk_steps, sizes, safety, keep_images,
                       bool(e.progress), int(e.threads), expert, tuple(cfg.collect.random_duration),
                       e.takeover_step if e.policy == "model" else None, scene_measures)
    frames_ep = schedule[0].index if keep_images else None
    records = write_records(run_dir, schedule, acc, int(e.arrays_per_condition), frames_ep,
                            faults=[f.record() for f in faults])
    title = f"Success rate ({cfg.name}, policy={e.policy})"
    summary = {"name": cfg.name, "seed": int(cfg.seed), "policy": str(e.policy), "checkpoint": ck_path,
               # eval.ensemble: the members' checkpoints (eval.checkpoint's first; their training seeds: train_seed)
               "ensemble": members, "ensemble_mode": str(e.ensemble_mode) if members else None,
               "experiment": experiment if e.policy == "model" else f"{e.policy}-policy", "train_seed": train_seed,
               # the checkpoint's learning algorithm (the policy group: mtrnn | act | bc_rnn; null for a baseline)
               "policy_name": policy_name,
               "attention": attention,
               # the gate's form (model.attention_kind; null for the baselines)
               "attention_kind": getattr(model_cfg, "attention_kind", "paper") if model_cfg is not None else None,
               # the constant A of a gate-off model (1.0: the paper's ablation; model.fixed_attention)
               "fixed_attention": float(model_cfg.fixed_attention) if model_cfg is not None and not attention else None,
               "feedback": dataclasses.asdict(model_cfg.feedback) if model_cfg is not None else None,
               "feedback_override": fb_over,
               # the sensor range the policy read: "keep" | "clip" (eval.out_of_range, or as trained); null for a baseline
               "out_of_range": out_of_range, "faults": [f.record() for f in faults], "faults_label": fault_label(faults),
               "takeover_step": e.takeover_step if e.policy == "model" else None,
               # model.exit_flag: the gate's eval.exit_threshold / eval.exit_oracle, where set
               "exit_override": exit_kw,
               "eval_key": eval_key(cfg), "test_seeds": sorted({int(x.seed) for x in schedule}),
               **summarize(records, run_dir, title)}
    if e.figures or e.video:
        from egg_agent.analysis import figures as figs

        figures = {}
        if e.figures:
            figures = figs.eval_figures(run_dir, records, model_cfg, ck_path, demo_dataset=e.demo_dataset, env_cfg=env_cfg)
        if e.video and keep_images:
            frames = episode_arrays(acc, schedule[0].index)
            video = figs.attention_video(run_dir / "video.mp4", frames, model_cfg, fps=float(e.video_fps))
            if video:
                figures["video"] = str(video)
        summary["figures"] = figures
    summary["wall_s"] = round(time.time() - t0, 2)
    summary["workers"] = int(e.workers)
    summary["cpu_count"] = os.cpu_count()
    return summary

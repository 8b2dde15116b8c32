"""Closed-loop rollout plumbing: scheduled sim episodes, the safety guard, and episode records.

One evaluation is a list of episodes (:class:`EpisodeSpec`: id, ingredient, heat, seed). Each collector
worker owns a :class:`ScheduledEggEnv` that plays its share of the list: at every reset it switches to the
next episode's condition (one :func:`envs.make_egg_env` per condition, cached), seeds the task with the
episode's seed and writes ``("episode_info", ...)`` into every step, the turner-tip position
``("info", "turner_tip")`` and, on the final step, the outcome (``env.last_outcome``) as tensors under
``("outcome", ...)`` -- so that whole episodes can be rebuilt from the collector's batches in the main
process. When its share is done the worker plays one-step padding episodes (id -1), which are dropped.

Between the policy and the env sits :class:`SafetyGuard` (a TorchRL transform, paper item "safety"):

* a non-finite sensor observation is replaced by the last finite one before the policy sees it, and the
  command of that step is the last safe one (event ``nonfinite-observation``);
* a non-finite predicted command (event ``nonfinite-action``) or one outside the joint limits
  (``out-of-range``; ``eval.safety.out_of_range: hold | clip``) is replaced by the last safe command;
* a measured joint torque above ``eval.safety.torque_fraction`` x the env's safety limit (the sim also ends
  the episode there: reason ``torque-limit``) makes the arm hold its last safe command (``torque-stop``);
* a command that moves any joint by more than ``eval.safety.max_step_rad`` from the last one sent (a
  joint-velocity limit, as on a real arm; default 0.15 rad per 0.4 s step, 1.5x the largest step of the
  scripted expert) is cut to that step (``rate-limit``).

The command actually sent is ``("next", "safety", "command")``; the events are ``("next", "safety",
"event")`` (bool [E], :data:`SAFETY_EVENTS`). So NaN or an out-of-range target never reaches the arm.
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

from dataclasses import asdict, dataclass  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402
from tensordict import TensorDictBase  # noqa: E402
from torchrl.data import Bounded, Categorical, Composite, Unbounded  # noqa: E402
from torchrl.envs import EnvBase  # noqa: E402
from torchrl.envs.transforms import Transform  # noqa: E402

#: failure reasons the sim reports (env.last_outcome["reasons"]), in table order
REASONS = ("block", "burn", "raw", "push-out", "torque-limit", "timeout", "instability")
#: how an episode ended (outcome["end"])
ENDS = ("home", "torque-limit", "timeout", "instability")
#: safety-guard events (per step, ("next","safety","event"))
SAFETY_EVENTS = ("nonfinite-observation", "nonfinite-action", "out-of-range", "torque-stop", "rate-limit")
SENSOR_OBS = (("observation", "joint_angle"), ("observation", "joint_torque"), ("observation", "tactile"))
PAD_ID = -1


@dataclass
class EpisodeSpec:
    episode: int
    ingredient: str
    heat: float
    seed: int
    trial: int = 0

    @property
    def condition(self) -> str:
        return condition_name(self.ingredient, self.heat)


def condition_name(ingredient: str, heat) -> str:
    return f"{ingredient}@{int(round(float(heat)))}"


def episode_seed(seed_base: int, eval_seed: int, trial: int) -> int:
    """The sim seed of trial ``trial`` of any condition (see evaluate's docstring for the scheme)."""
    return int(seed_base) + 1000 * int(eval_seed) + int(trial)


def make_schedule(ingredients, heats, trials: int, seed_base: int, eval_seed: int) -> list[EpisodeSpec]:
    out = []
    for ing in ingredients:
        for heat in heats:
            for k in range(int(trials)):
                out.append(EpisodeSpec(len(out), str(ing), float(heat), episode_seed(seed_base, eval_seed, k), k))
    return out


def shard(schedule: list[EpisodeSpec], workers: int) -> list[list[EpisodeSpec]]:
    """Round-robin split (balanced: shards differ by at most one episode)."""
    return [schedule[i::workers] for i in range(workers)]


# --------------------------------------------------------------------------------------------------
# the scheduled env


class ScheduledEggEnv(EnvBase):
    """Plays a list of episodes of the egg task, one per reset (see the module docstring).

    ``env_cfg``: :class:`envs.EnvConfig` fields (a plain dict) shared by all episodes; ``pad_overrides``
    the fields of the one-step padding episodes played after the list is exhausted.
    """

    def __init__(self, schedule, env_cfg: dict, pad_overrides: dict | None = None, device="cpu"):
        super().__init__(device=device, batch_size=torch.Size([]))
        from envs import EnvConfig

        self.schedule = [s if isinstance(s, EpisodeSpec) else EpisodeSpec(**s) for s in schedule]
        self.env_cfg = {k: v for k, v in dict(env_cfg).items() if k not in ("ingredient", "heat")}
        self._base_cfg = EnvConfig(**self.env_cfg)
        self.pad_overrides = dict(pad_overrides or {"time_limit_steps": 1})
        self._envs: dict = {}
        self._next = 0
        self.current: EpisodeSpec | None = None
        self.inner = None
        self.last_outcome: dict | None = None
        first = self.schedule[0] if self.schedule else EpisodeSpec(PAD_ID, "plain", 190.0, 0)
        proto = self._env_for(first.ingredient, first.heat, pad=False)
        obs = proto.observation_spec.clone()
        obs["episode_info"] = Composite(
            id=Unbounded(shape=(1,), dtype=torch.int64), seed=Unbounded(shape=(1,), dtype=torch.int64),
            trial=Unbounded(shape=(1,), dtype=torch.int64), heat=Unbounded(shape=(1,), dtype=torch.float32),
            shape=(),
        )
        obs["info"] = Composite(turner_tip=Unbounded(shape=(3,), dtype=torch.float32), shape=())
        obs["outcome"] = Composite(
            final=Categorical(2, shape=(1,), dtype=torch.bool), success=Categorical(2, shape=(1,), dtype=torch.bool),
            reasons=Categorical(2, shape=(len(REASONS),), dtype=torch.bool),
            end=Unbounded(shape=(1,), dtype=torch.int64), max_block_cm=Unbounded(shape=(1,), dtype=torch.float32),
            raw=Unbounded(shape=(1,), dtype=torch.int64), burnt=Unbounded(shape=(1,), dtype=torch.int64),
            pushed_out=Unbounded(shape=(1,), dtype=torch.int64), steps=Unbounded(shape=(1,), dtype=torch.int64),
            mean_doneness=Unbounded(shape=(1,), dtype=torch.float32),
            nonfinite_actions=Unbounded(shape=(1,), dtype=torch.int64),
            shape=(),
        )
        self.inner = proto
        self.current = first
        self.observation_spec = obs
        self.action_spec = proto.action_spec.clone()
        self.reward_spec = proto.reward_spec.clone()
        self.torque_limit = torch.tensor(self._base_cfg.torque_limit, dtype=torch.float32)

    # -- what privileged helpers (the scripted expert's transform) read from "the" env
    @property
    def physics(self):
        return self.inner.physics

    @property
    def episode_seed(self) -> int:
        return int(self.current.seed)

    @property
    def episode_index(self) -> int:
        return max(0, int(self.current.episode))

    # -- helpers
    def _env_for(self, ingredient: str, heat: float, pad: bool):
        from envs import make_egg_env

        key = (ingredient, float(heat), pad)
        if key not in self._envs:
            over = dict(self.pad_overrides) if pad else {}
            cfg = self._base_cfg.replace(**over) if over else self._base_cfg
            self._envs[key] = make_egg_env(ingredient, heat, seed=0, config=cfg)
        return self._envs[key]

    def _extras(self, td: TensorDictBase, outcome: dict | None) -> TensorDictBase:
        s = self.current
        td.set(("episode_info", "id"), torch.tensor([s.episode], dtype=torch.int64))
        td.set(("episode_info", "seed"), torch.tensor([s.seed], dtype=torch.int64))
        td.set(("episode_info", "trial"), torch.tensor([s.trial], dtype=torch.int64))
        td.set(("episode_info", "heat"), torch.tensor([s.heat], dtype=torch.float32))
        tip = self.inner.physics.turner_tip_pos()
        td.set(("info", "turner_tip"), torch.as_tensor(np.asarray(tip, np.float32)))
        o = outcome or {}
        reasons = set(o.get("reasons", []))
        end = o.get("end")
        vals = {
            "final": torch.tensor([outcome is not None]),
            "success": torch.tensor([bool(o.get("success", False))]),
            "reasons": torch.tensor([r in reasons for r in REASONS]),
            "end": torch.tensor([ENDS.index(end) if end in ENDS else -1], dtype=torch.int64),
            "max_block_cm": torch.tensor([float(o.get("max_block_cm", 0.0))], dtype=torch.float32),
            "raw": torch.tensor([int(o.get("raw", 0))], dtype=torch.int64),
            "burnt": torch.tensor([int(o.get("burnt", 0))], dtype=torch.int64),
            "pushed_out": torch.tensor([int(o.get("pushed_out", 0))], dtype=torch.int64),
            "steps": torch.tensor([int(o.get("steps", 0))], dtype=torch.int64),
            "mean_doneness": torch.tensor([float(o.get("mean_doneness", 0.0))], dtype=torch.float32),
            "nonfinite_actions": torch.tensor([int(o.get("nonfinite_actions", 0))], dtype=torch.int64),
        }
        for k, v in vals.items():
            td.set(("outcome", k), v)
        return td

    # -- EnvBase API
    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        if self._next < len(self.schedule):
            spec, pad = self.schedule[self._next], False
            self._next += 1
        else:
            last = self.schedule[-1] if self.schedule else EpisodeSpec(PAD_ID, "plain", 190.0, 0)
            spec, pad = EpisodeSpec(PAD_ID, last.ingredient, last.heat, 0), True
        self.current = spec
        self.inner = self._env_for(spec.ingredient, spec.heat, pad)
        self.inner.set_seed(spec.seed)
        self.last_outcome = None
        td = self.inner._reset()
        return self._extras(td, None)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        td = self.inner._step(tensordict)
        outcome = self.inner.last_outcome if bool(td.get("done").any()) else None
        if outcome is not None:
            self.last_outcome = dict(outcome)
        return self._extras(td, outcome)

    def _set_seed(self, seed: int | None):  # episodes carry their own seeds
        return seed

    def close(self, *, raise_if_closed: bool = True):
        for env in self._envs.values():
            try:
                env.close(raise_if_closed=False)
            except Exception:  # noqa: BLE001 - best effort at shutdown
                pass
        self._envs.clear()
        try:
            super().close(raise_if_closed=raise_if_closed)
        except TypeError:  # pragma: no cover - older signature
            super().close()


# --------------------------------------------------------------------------------------------------
# safety


class SafetyGuard(Transform):
    """Sits between policy and env: only finite, in-limit joint targets reach the arm (module docstring).

    ``low``/``high``: joint limits (rad); ``margin``: shrink them by this much; ``torque_limit``: the env's
    safety limit (N m) times ``torque_fraction`` triggers a hold; ``out_of_range``: "hold" (keep the last
    safe command) or "clip" (clip to the limits); ``max_step_rad``: the joint-velocity limit, the largest
    change of any joint's command per control step (0: none) -- a larger step is cut to it (``rate-limit``).
    """

    def __init__(self, low, high, torque_limit=None, torque_fraction: float = 1.0, margin: float = 0.0,
                 out_of_range: str = "hold", max_step_rad: float = 0.0):
        super().__init__(in_keys=[], out_keys=[])
        if out_of_range not in ("hold", "clip"):
            raise ValueError(f"eval.safety.out_of_range: expected 'hold' or 'clip', got {out_of_range!r}")
        if not max_step_rad >= 0.0:
            raise ValueError(f"eval.safety.max_step_rad: expected a number >= 0, got {max_step_rad!r}")
        self.max_step = float(max_step_rad)
        low, high = torch.as_tensor(low, dtype=torch.float32), torch.as_tensor(high, dtype=torch.float32)
        self.register_buffer("low", low + margin)
        self.register_buffer("high", high - margin)
        tl = None if torque_limit is None else torch.as_tensor(torque_limit, dtype=torch.float32) * float(torque_fraction)
        self.torque_limit = tl
        self.mode = out_of_range
        self._last_safe: torch.Tensor | None = None
        self._last_obs: dict = {}
        self._hold = torch.zeros(len(SAFETY_EVENTS), dtype=torch.bool)
        self._events = torch.zeros(len(SAFETY_EVENTS), dtype=torch.bool)
        self._command: torch.Tensor | None = None

    # -- observation side
    def _check_obs(self, td: TensorDictBase) -> torch.Tensor:
        ev = torch.zeros(len(SAFETY_EVENTS), dtype=torch.bool)
        for key in SENSOR_OBS:
            x = td.get(key, None)
            if x is None:
                continue
            bad = ~torch.isfinite(x)
            if bool(bad.any()):
                ev[0] = True
                prev = self._last_obs.get(key)
                prev = torch.zeros_like(x) if prev is None else prev
                x = torch.where(bad, prev, x)
                td.set(key, x)
            self._last_obs[key] = x.clone()
        if self.torque_limit is not None:
            tq = td.get(("observation", "joint_torque"), None)
            if tq is not None and bool((tq.abs() > self.torque_limit).any()):
                ev[3] = True
        return ev

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        self._last_obs = {}
        ev = self._check_obs(tensordict_reset)
        q = tensordict_reset.get(("observation", "joint_angle"), None)
        self._last_safe = None if q is None else torch.minimum(torch.maximum(q.to(torch.float32), self.low), self.high)
        self._hold = ev.clone()
        tensordict_reset.set(("safety", "event"), ev)
        cmd = self._last_safe if self._last_safe is not None else 0.5 * (self.low + self.high)
        tensordict_reset.set(("safety", "command"), cmd.clone())
        return tensordict_reset

    # -- action side
    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        a = tensordict.get("action", None)
        ev = torch.zeros(len(SAFETY_EVENTS), dtype=torch.bool)
        if a is None:
            return tensordict
        a = a.to(torch.float32)
        last = self._last_safe if self._last_safe is not None else 0.5 * (self.low + self.high)
        cmd = a
        if not bool(torch.isfinite(a).all()):
            ev[1] = True
            cmd = last
        elif bool(((a < self.low) | (a > self.high)).any()):
            ev[2] = True
            cmd = torch.minimum(torch.maximum(a, self.low), self.high) if self.mode == "clip" else last
        if bool(self._hold[0]) or bool(self._hold[3]):  # last observation was unsafe: hold this step
            cmd = last
        elif self.max_step > 0 and bool(((cmd - last).abs() > self.max_step).any()):
            ev[4] = True  # joint-velocity limit: move at most max_step towards the prediction
            cmd = last + (cmd - last).clamp(-self.max_step, self.max_step)
        self._events = ev | self._hold
        self._last_safe = cmd.clone()
        self._command = cmd.clone()
        tensordict.set("action", cmd)
        return tensordict

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        ev_obs = self._check_obs(next_tensordict)
        next_tensordict.set(("safety", "event"), self._events.clone())
        cmd = self._command if self._command is not None else tensordict.get("action")
        next_tensordict.set(("safety", "command"), cmd.clone())
        self._hold = ev_obs
        return next_tensordict

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        observation_spec["safety"] = Composite(
            event=Categorical(2, shape=(len(SAFETY_EVENTS),), dtype=torch.bool),
            command=Bounded(low=self.low.clone(), high=self.high.clone(), shape=(7,), dtype=torch.float32),
            shape=(),
        )
        return observation_spec

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:  # not used outside an env
        return tensordict


# --------------------------------------------------------------------------------------------------
# factories (module-level so that spawned collector workers can unpickle them)


def make_eval_env(schedule, env_cfg: dict, state_sizes: dict | None = None, safety: dict | None = None,
                  pad_overrides: dict | None = None, threads: int = 1, expert: dict | None = None):
    """``TransformedEnv(ScheduledEggEnv, [InitTracker, (ExpertTransform), SafetyGuard, MTRNN primer])``;
    ``safety``: ``eval.safety`` fields (those missing take :class:`egg_agent.config.SafetyConfig`'s defaults);
    ``expert`` (a dict of ExpertConfig fields, or None): run the scripted expert in the env for the
    ``expert`` baseline policy."""
    from torchrl.envs import InitTracker, TransformedEnv
    from torchrl.envs.transforms import Compose, TensorDictPrimer

    torch.set_num_threads(int(threads))
    base = ScheduledEggEnv(schedule, env_cfg, pad_overrides)
    from egg_agent.config import SafetyConfig

    safety = {**asdict(SafetyConfig()), **dict(safety or {})}  # the eval.safety defaults, one source
    lo, hi = base.action_spec.space.low, base.action_spec.space.high
    guard = SafetyGuard(lo, hi, torque_limit=base.torque_limit, torque_fraction=float(safety["torque_fraction"]),
                        margin=float(safety["joint_margin_rad"]), out_of_range=str(safety["out_of_range"]),
                        max_step_rad=float(safety["max_step_rad"]))
    ts = [InitTracker()]
    if expert is not None:
        from envs.expert import ExpertTransform, expert_config

        ts.append(ExpertTransform(expert_config(dict(expert))))
    ts.append(guard)
    if state_sizes:
        from egg_agent.modules.mtrnn import STATE_KEYS

        ts.append(TensorDictPrimer({STATE_KEYS[k]: Unbounded(shape=(int(n),)) for k, n in state_sizes.items()},
                                   expand_specs=True))
    return TransformedEnv(base, Compose(*ts))


class EvalPolicy(torch.nn.Module):
    """The checkpoint's policy in eval mode under ``torch.no_grad`` (what the collector calls).

    ``kind``: "model" (the trained policy), "expert" (the scripted expert's command, computed in the env by
    its transform), "hold" (always command the current joint angles; a floor) or "random" (uniform random
    joint targets within ``random_radius`` of home; the random baseline)."""

    def __init__(self, ckpt_path: str | None, kind: str = "model", threads: int = 1, seed: int = 0,
                 random_radius: float = 0.3, home=None, feedback: dict | None = None):
        super().__init__()
        torch.set_num_threads(int(threads))
        self.kind = kind
        self.policy = None
        if kind == "model":
            from egg_agent.modules.policy import load_policy_checkpoint

            self.policy, *_ = load_policy_checkpoint(str(ckpt_path), image_input="image", feedback=feedback)
            self.policy.eval()
        self.gen = torch.Generator().manual_seed(int(seed))
        self.radius = float(random_radius)
        self.home = None if home is None else torch.as_tensor(home, dtype=torch.float32)

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        with torch.no_grad():
            if self.kind == "model":
                return self.policy(td)
            if self.kind == "expert":
                td.set("action", td.get(("expert", "action")).clone())
                return td
            q = td.get(("observation", "joint_angle")).to(torch.float32)
            if self.kind == "hold":
                td.set("action", q.clone())
            else:
                home = self.home if self.home is not None else q
                noise = (torch.rand(q.shape, generator=self.gen) * 2 - 1) * self.radius
                td.set("action", home + noise)
            return td


def make_eval_policy(ckpt_path: str | None, kind: str = "model", threads: int = 1, seed: int = 0,
                     random_radius: float = 0.3, home=None, feedback: dict | None = None) -> EvalPolicy:
    """Policy factory for the collector workers (each loads the checkpoint itself; ``feedback``: the
    ``eval.feedback`` rates that replace the trained ones)."""
    return EvalPolicy(ckpt_path, kind, threads, seed, random_radius, home, feedback)


# --------------------------------------------------------------------------------------------------
# from collector batches to episodes

#: per-step keys kept for the episode arrays (root of the step = what the policy saw and did)
STEP_KEYS = {
    "action": "action",
    "joint_angle": ("observation", "joint_angle"),
    "joint_torque": ("observation", "joint_torque"),
    "tactile": ("observation", "tactile"),
    "turner_tip": ("info", "turner_tip"),
    "attention": ("mtrnn", "attention"),
    "cs": ("mtrnn", "cs"),
    "u_cs": ("mtrnn", "u_cs"),
    "cf": ("mtrnn", "cf"),
    "y_io": ("mtrnn", "y_io"),
    "input": ("mtrnn", "input"),
    "feature_whole": ("observation", "feature", "whole"),
    "feature_trimmed": ("observation", "feature", "trimmed"),
}
NEXT_KEYS = {"command": ("next", "safety", "command"), "safety": ("next", "safety", "event")}
IMAGE_KEY = ("observation", "image", "whole")
TRIM_KEY = ("observation", "image", "trimmed")


class EpisodeAccumulator:
    """Groups the steps of collector batches by ``("episode_info","id")``; an episode is complete at its
    final step (``("next","outcome","final")``)."""

    def __init__(self, keep_images: set[int] | None = None):
        self.steps: dict[int, dict[str, list]] = {}
        self.outcome: dict[int, dict] = {}
        self.keep_images = set(keep_images or ())

    def add(self, batch: TensorDictBase) -> None:
        flat = batch.reshape(-1)
        ids = flat.get(("episode_info", "id")).reshape(-1)
        mask = flat.get(("collector", "mask"), None)
        keys = {n: k for n, k in {**STEP_KEYS, **NEXT_KEYS}.items() if k in flat.keys(True)}
        cols = {n: flat.get(k) for n, k in keys.items()}
        final = flat.get(("next", "outcome", "final")).reshape(-1)
        has_img = IMAGE_KEY in flat.keys(True)
        for i in range(flat.shape[0]):
            eid = int(ids[i])
            if eid == PAD_ID or (mask is not None and not bool(mask.reshape(-1)[i])) or eid in self.outcome:
                continue
            rec = self.steps.setdefault(eid, {})
            for n, col in cols.items():
                rec.setdefault(n, []).append(col[i].clone())
            if has_img and eid in self.keep_images:
                rec.setdefault("image_whole", []).append(flat.get(IMAGE_KEY)[i].clone())
                if TRIM_KEY in flat.keys(True):
                    rec.setdefault("image_trimmed", []).append(flat.get(TRIM_KEY)[i].clone())
            if bool(final[i]):
                nxt = flat.get("next")[i]
                o = nxt.get("outcome")
                self.outcome[eid] = {
                    "success": bool(o.get("success").item()),
                    "reasons": [r for r, b in zip(REASONS, o.get("reasons").tolist()) if b],
                    "end": ENDS[int(o.get("end").item())] if int(o.get("end").item()) >= 0 else None,
                    "max_block_cm": round(float(o.get("max_block_cm").item()), 3),
                    "raw": int(o.get("raw").item()),
                    "burnt": int(o.get("burnt").item()),
                    "pushed_out": int(o.get("pushed_out").item()),
                    "steps": int(o.get("steps").item()),
                    "mean_doneness": round(float(o.get("mean_doneness").item()), 4),
                    "sim_nonfinite_actions": int(o.get("nonfinite_actions").item()),
                }

    def complete(self, ids) -> bool:
        return all(i in self.outcome for i in ids)

    def arrays(self, eid: int) -> dict[str, np.ndarray]:
        rec = self.steps.get(eid, {})
        return {n: torch.stack(v).numpy() for n, v in rec.items() if v}


def episode_record(spec: EpisodeSpec, outcome: dict, arrays: dict) -> dict:
    """One JSON line: the condition, the sim's outcome and the safety events of one episode."""
    ev = arrays.get("safety")
    counts = {e: int(ev[:, j].sum()) for j, e in enumerate(SAFETY_EVENTS)} if ev is not None else {e: 0 for e in SAFETY_EVENTS}
    first = None
    if ev is not None and ev.any():
        t, j = np.argwhere(ev)[0]
        first = {"event": SAFETY_EVENTS[int(j)], "step": int(t)}
    cmd = arrays.get("command")
    rec = {
        **asdict(spec),
        "condition": spec.condition,
        **outcome,
        "safety": counts,
        "safety_first": first,
        "commands_finite": bool(np.isfinite(cmd).all()) if cmd is not None else True,
    }
    att = arrays.get("attention")
    if att is not None:
        rec["attention_mean"] = round(float(att.mean()), 5)
        rec["attention_min"] = round(float(att.min()), 5)
        rec["attention_max"] = round(float(att.max()), 5)
    return rec

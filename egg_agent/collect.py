"""Collection plumbing: scheduled egg envs for TorchRL collectors, episode assembly, dataset writing.

Design (why 2 workers give exactly the episodes 1 worker gives):

* A collection is a *plan*: a list of :class:`EpisodeSpec` (ingredient, heat, trial, seed, mode), each with
  a stable key (``"plain@190#3"``) used by :class:`~egg_agent.data.writer.EpisodeWriter` to resume.
* Each collector worker runs one :class:`ScheduledEggEnv` (a TorchRL ``EnvBase``) with its share of the plan
  (round robin). At every reset it takes its next spec and builds a *fresh* sim env for it
  (``make_egg_env(ingredient, heat, seed, **overrides)``) and a fresh action source (the privileged
  expert, an open-loop replay or random smooth motion) seeded from the spec. An episode is therefore a
  function of its spec alone, whatever worker and whatever position in a schedule it runs at.
* The action source runs inside the env process (it needs the privileged physics) and writes
  ``("expert", "action")`` / ``("expert", "phase")``; the collector's policy is
  :func:`envs.expert.expert_policy` (copies it to ``"action"``). With ``collect.expert.command_noise`` > 0
  the arm executes that command plus correlated noise seeded from the spec (DART): ``"action"`` stays the
  expert's intended command, the observations follow the perturbed motion.
* The env tags every step with ``("collect", "index")`` (the spec's plan index) and the final step with
  ``("collect", "outcome")``; the main process assembles complete episodes by index from the collector's
  fixed-size batches and writes each one as soon as its last step arrives. A worker whose schedule is
  exhausted idles on cheap one-step dummy episodes (index -1, discarded) until the others are done.
* Robustness: a MuJoCo instability (the task's "instability" end), a non-finite observation
  ("nonfinite") or an exception inside the sim/expert ("error") ends that episode with the reason in its
  outcome instead of crashing the collection.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import os
import traceback
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
import torch  # noqa: E402
from tensordict import TensorDict, TensorDictBase  # noqa: E402
from torchrl.data import Bounded, Categorical, Composite, Unbounded  # noqa: E402
from torchrl.envs import EnvBase  # noqa: E402

from envs.expert import PHASE_ID, ExpertConfig, ScriptedExpert, expert_policy  # noqa: E402

#: Outcome failure reasons, bit i of the encoded reason mask (DESIGN.md's list + collection-level ones).
REASONS = ("block", "burn", "raw", "push-out", "torque-limit", "timeout", "instability", "nonfinite", "error")
OUTCOME_FIELDS = ("success", "reason_bits", "max_block_cm", "raw", "burnt", "pushed_out", "steps", "mean_doneness")
MODES = ("expert", "replay", "random")
IDLE = -1
#: second word of the command-noise RNG seed ([episode seed, NOISE_STREAM]): its own stream per episode
NOISE_STREAM = 0xDA27


@dataclass
class EpisodeSpec:
    """One planned episode."""

    index: int
    key: str
    ingredient: str
    heat: float
    trial: int
    seed: int
    mode: str = "expert"
    replay_actions: np.ndarray | None = None
    """[T, 7] joint commands to replay open-loop (mode "replay")."""
    replay_phases: np.ndarray | None = None
    replay_of: str | None = None
    """Key of the recorded episode being replayed."""

    def meta(self) -> dict:
        out = {"key": self.key, "ingredient": self.ingredient, "heat": self.heat, "trial": self.trial,
               "seed": self.seed, "mode": self.mode}
        if self.replay_of is not None:
            out["replay_of"] = self.replay_of
        return out


def condition_key(ingredient: str, heat: float) -> str:
    return f"{ingredient}@{int(heat) if float(heat).is_integer() else heat}"


def episode_key(ingredient: str, heat: float, trial: int, mode: str = "expert") -> str:
    base = f"{condition_key(ingredient, heat)}#{trial}"
    return base if mode == "expert" else f"{mode}:{base}"


def episode_seed(base_seed: int, trial: int, ingredient: str = "", heat: float = 0) -> int:
    """Readable per-episode seeds: ``1000 * base_seed + trial`` (conditions differ by ingredient/heat)."""
    return 1000 * int(base_seed) + int(trial)


def make_plan(ingredients: Sequence[str], heats: Sequence[float], trials: int, base_seed: int = 0,
              mode: str = "expert", first_trial: int = 0) -> list[EpisodeSpec]:
    """The paper's grid: every ingredient x heat x trial (trial-major order: early trials first, so an
    interrupted collection has covered every condition)."""
    plan = []
    for trial in range(first_trial, first_trial + trials):
        for ing in ingredients:
            for heat in heats:
                plan.append(EpisodeSpec(len(plan), episode_key(ing, heat, trial, mode), ing, float(heat), trial,
                                        episode_seed(base_seed, trial, ing, heat), mode))
    return plan


# ----------------------------------------------------------------------------------------------------
# action sources (run inside the env process)


class ReplayActor:
    """Open-loop replay of recorded joint commands (then holds the last one)."""

    def __init__(self, actions: np.ndarray, phases: np.ndarray | None = None):
        self.actions = np.asarray(actions, np.float64)
        self.phases = None if phases is None else np.asarray(phases, np.int64)
        self.t = 0

    def reset(self, physics, seed: int) -> None:
        self.t = 0

    def act(self, physics):
        k = min(self.t, len(self.actions) - 1)
        self.t += 1
        ph = int(self.phases[k]) if self.phases is not None else PHASE_ID["stir"]
        return self.actions[k].copy(), ph


class RandomSmoothActor(ScriptedExpert):
    """Random smooth motion: the expert's motion machinery (Cartesian sweeps + IK, rate limits) with
    random sweep targets and blade turns and no look at the egg; goes home after a random duration."""

    def reset(self, physics, seed: int, home_qpos=None) -> None:
        super().reset(physics, seed, home_qpos)
        lo, hi = self.cfg.random_duration
        self.duration = int(self.rng.integers(lo, hi + 1))
        self.rim_left = 0

    def _next_plan(self, physics) -> None:
        if self.t >= self.duration:
            return self._start_return()
        r = self.radius - self.cfg.reach_margin
        pa = self.centre + r * math.sqrt(self.rng.uniform()) * np.array(self._unit())
        pb = self.centre + r * math.sqrt(self.rng.uniform()) * np.array(self._unit())
        lo, hi = self.window
        self._sweep(pa, pb, float(self.rng.uniform(lo, hi)), "stir",
                    lift_end=float(self.rng.uniform(0.0, self.cfg.flip_lift)) if self.rng.uniform() < 0.3 else None)

    def _unit(self):
        a = self.rng.uniform(0, 2 * math.pi)
        return math.cos(a), math.sin(a)


def make_actor(spec: EpisodeSpec, expert_cfg: ExpertConfig):
    if spec.mode == "expert":
        return ScriptedExpert(expert_cfg)
    if spec.mode == "replay":
        if spec.replay_actions is None:
            raise ValueError(f"{spec.key}: replay without actions")
        return ReplayActor(spec.replay_actions, spec.replay_phases)
    if spec.mode == "random":
        return RandomSmoothActor(expert_cfg)
    raise ValueError(f"unknown collection mode {spec.mode!r}; expected one of {MODES}")


# ----------------------------------------------------------------------------------------------------
# the scheduled env


def encode_outcome(outcome: dict) -> torch.Tensor:
    bits = 0
    for r in outcome.get("reasons", []):
        if r in REASONS:
            bits |= 1 << REASONS.index(r)
    vals = [float(bool(outcome.get("success"))), float(bits), float(outcome.get("max_block_cm", 0.0)),
            float(outcome.get("raw", 0)), float(outcome.get("burnt", 0)), float(outcome.get("pushed_out", 0)),
            float(outcome.get("steps", 0)), float(outcome.get("mean_doneness", 0.0))]
    return torch.tensor(vals, dtype=torch.float32)


def decode_outcome(vec) -> dict:
    v = [float(x) for x in vec]
    bits = int(v[1])
    reasons = [r for i, r in enumerate(REASONS) if bits & (1 << i)]
    return {"success": bool(v[0] > 0.5) and not reasons, "reasons": reasons, "max_block_cm": round(v[2], 3),
            "raw": int(v[3]), "burnt": int(v[4]), "pushed_out": int(v[5]), "steps": int(v[6]),
            "mean_doneness": round(v[7], 4)}


class ScheduledEggEnv(EnvBase):
    """A TorchRL env that plays a schedule of episodes (one fresh sim env + action source per episode)."""

    def __init__(self, schedule: Sequence[EpisodeSpec], env_overrides: dict | None = None,
                 expert_cfg: ExpertConfig | None = None):
        super().__init__(device="cpu", batch_size=torch.Size([]))
        self._ppid = os.getppid()  # a collector worker whose parent died (killed collection) exits
        self.schedule = list(schedule)
        self.pos = 0
        self.env_overrides = dict(env_overrides or {})
        self.expert_cfg = expert_cfg or ExpertConfig()
        self.env = None
        self.actor = None
        self.spec_now: EpisodeSpec | None = None
        self.ended = True
        first = self.schedule[0] if self.schedule else EpisodeSpec(-1, "idle", "plain", 190.0, 0, 0)
        proto = self._make_env(first)
        obs_spec = proto.observation_spec.clone()
        rng = torch.tensor(proto.physics.joint_range(), dtype=torch.float32)
        self._zero_obs = proto.observation_spec.zero()
        proto.close()
        obs_spec["expert"] = Composite(
            action=Bounded(rng[:, 0], rng[:, 1], shape=(7,), dtype=torch.float32),
            phase=Unbounded(shape=(), dtype=torch.int64), shape=())
        obs_spec["collect"] = Composite(
            index=Unbounded(shape=(), dtype=torch.int64),
            outcome=Unbounded(shape=(len(OUTCOME_FIELDS),), dtype=torch.float32), shape=())
        self.observation_spec = obs_spec
        self.action_spec = Bounded(rng[:, 0], rng[:, 1], shape=(7,), dtype=torch.float32)
        self.reward_spec = Unbounded(shape=(1,), dtype=torch.float32)
        self.done_spec = Composite(
            done=Categorical(2, shape=(1,), dtype=torch.bool),
            terminated=Categorical(2, shape=(1,), dtype=torch.bool),
            truncated=Categorical(2, shape=(1,), dtype=torch.bool), shape=())

    def _make_env(self, spec: EpisodeSpec):
        from envs import make_egg_env

        return make_egg_env(spec.ingredient, spec.heat, seed=spec.seed, **self.env_overrides)

    # -- helpers --
    def _pack(self, obs: TensorDictBase, q, phase: int, index: int, outcome: torch.Tensor | None,
              done: bool, terminated: bool, truncated: bool, reward: float = 0.0) -> TensorDict:
        td = TensorDict({}, batch_size=[])
        td.set("observation", obs.get("observation").clone() if "observation" in obs.keys() else obs.clone())
        td.set("success", obs.get("success").clone() if "success" in obs.keys() else torch.zeros(1, dtype=torch.bool))
        td.set(("expert", "action"), torch.as_tensor(np.asarray(q), dtype=torch.float32))
        td.set(("expert", "phase"), torch.tensor(int(phase), dtype=torch.int64))
        td.set(("collect", "index"), torch.tensor(int(index), dtype=torch.int64))
        td.set(("collect", "outcome"), outcome if outcome is not None else torch.zeros(len(OUTCOME_FIELDS)))
        td.set("reward", torch.tensor([reward], dtype=torch.float32))
        td.set("done", torch.tensor([done]))
        td.set("terminated", torch.tensor([terminated]))
        td.set("truncated", torch.tensor([truncated]))
        return td

    def _idle(self) -> TensorDict:
        self.spec_now = None
        self.ended = True
        q = self._last_q if getattr(self, "_last_q", None) is not None else np.zeros(7)
        return self._pack(self._zero_obs, q, PHASE_ID["hold"], IDLE, None, False, False, False).exclude("reward")

    def _finite(self, td: TensorDictBase) -> bool:
        for k in td.keys(include_nested=True, leaves_only=True):
            v = td.get(k)
            if v.is_floating_point() and not torch.isfinite(v).all():
                return False
        return True

    def _executed(self, action: torch.Tensor) -> torch.Tensor:
        """The joint command the arm executes: the recorded one plus the expert's AR(1) command noise
        (``ExpertConfig.command_noise``, DART; the dataset keeps the intended command as "action")."""
        std, corr = float(self.expert_cfg.command_noise), float(self.expert_cfg.command_noise_corr)
        if std <= 0.0:
            return action.clone()
        eps = self._noise_rng.standard_normal(self._noise.shape)
        self._noise = corr * self._noise + math.sqrt(1.0 - corr * corr) * std * eps
        return action + torch.as_tensor(self._noise, dtype=action.dtype)

    # -- EnvBase API --
    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        if self.env is not None:
            self.env.close()
            self.env = None
        if self.pos >= len(self.schedule):
            return self._idle()
        spec = self.schedule[self.pos]
        self.pos += 1
        self.spec_now = spec
        self.ended = False
        self.env = self._make_env(spec)
        self.env.set_seed(spec.seed)
        obs = self.env.reset()
        self.actor = make_actor(spec, self.expert_cfg)
        self.actor.reset(self.env.physics, spec.seed)
        self._noise_rng = np.random.default_rng([int(spec.seed), NOISE_STREAM])
        self._noise = np.zeros(self.action_spec.shape[-1])
        q, phase = self.actor.act(self.env.physics)
        self._last_q = q
        self._last_obs = obs
        return self._pack(obs, q, phase, spec.index, None, False, False, False).exclude("reward")

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        if os.getppid() != self._ppid:  # orphaned worker of a killed collection: stop at once
            os._exit(1)
        spec = self.spec_now
        if spec is None:  # idle: a cheap one-step dummy episode
            return self._pack(self._zero_obs, self._last_q if getattr(self, "_last_q", None) is not None else np.zeros(7),
                              PHASE_ID["hold"], IDLE, None, True, True, False)
        env = self.env
        reason = None
        try:
            td = TensorDict({"action": self._executed(tensordict.get("action"))}, batch_size=[])
            nxt = env.step(td).get("next")
            if not self._finite(nxt.select("observation")):
                reason = "nonfinite"
                nxt = self._last_obs.clone().update(nxt.select("done", "terminated", "truncated", "reward", "success"))
        except Exception as e:  # noqa: BLE001 - one broken episode must not end the collection
            reason = "error"
            self._error = "".join(traceback.format_exception_only(type(e), e)).strip()
            nxt = self._last_obs.clone()
            nxt.set("reward", torch.zeros(1))
            for k in ("done", "terminated", "truncated"):
                nxt.set(k, torch.zeros(1, dtype=torch.bool))
        done = bool(nxt.get("done").item()) or reason is not None
        terminated = bool(nxt.get("terminated").item()) or reason is not None
        truncated = bool(nxt.get("truncated").item()) and reason is None
        outcome_vec = None
        if done:
            try:
                out = dict(env.last_outcome or env.outcome_now())
            except Exception:  # noqa: BLE001
                out = {"success": False, "reasons": []}
            if reason is not None:
                out["success"] = False
                out["reasons"] = list(out.get("reasons", [])) + [reason]
                out["steps"] = int(getattr(env.task, "step_count", 0))
            outcome_vec = encode_outcome(out)
            q, phase = self._last_q, PHASE_ID["hold"]
            self.ended = True
        else:
            try:
                q, phase = self.actor.act(env.physics)
                if not np.all(np.isfinite(q)):
                    raise FloatingPointError("non-finite joint command")
            except Exception as e:  # noqa: BLE001
                self._error = "".join(traceback.format_exception_only(type(e), e)).strip()
                q, phase = self._last_q, PHASE_ID["hold"]
                out = dict(env.outcome_now())
                out["success"] = False
                out["reasons"] = list(out.get("reasons", [])) + ["error"]
                outcome_vec = encode_outcome(out)
                done = terminated = True
                truncated = False
        self._last_q = q
        self._last_obs = nxt.select("observation", "success").clone() if "observation" in nxt.keys() else nxt
        reward = float(nxt.get("reward").item()) if "reward" in nxt.keys() else 0.0
        return self._pack(nxt, q, phase, spec.index, outcome_vec, done, terminated, truncated, reward)

    def _set_seed(self, seed: int | None):
        return seed  # every episode's seed comes from its spec

    def close(self, *, raise_if_closed: bool = True):
        if self.env is not None:
            self.env.close()
            self.env = None
        try:
            super().close(raise_if_closed=raise_if_closed)
        except TypeError:
            super().close()


def make_scheduled_env(schedule: Sequence[EpisodeSpec], env_overrides: dict | None = None,
                       expert_cfg: dict | ExpertConfig | None = None) -> ScheduledEggEnv:
    """Module-level env factory (picklable with ``functools.partial`` for spawned collector workers)."""
    if not isinstance(expert_cfg, ExpertConfig):
        expert_cfg = ExpertConfig().replace(**dict(expert_cfg or {}))
    torch.set_num_threads(1)
    return ScheduledEggEnv(schedule, env_overrides, expert_cfg)


# ----------------------------------------------------------------------------------------------------
# running a plan through TorchRL collectors


EPISODE_KEYS = (("next", "done"), ("next", "terminated"), ("next", "truncated"), "action")


def episode_from_steps(steps: TensorDictBase) -> TensorDict:
    """The schema's episode TensorDict [T] from collector rows of one episode (observations, action, end
    flags, ``expert_phase``)."""
    out = steps.select("observation", *EPISODE_KEYS).clone()
    out.set("expert_phase", steps.get(("expert", "phase")).to(torch.int64).clone())
    return out


def split_schedule(plan: Sequence[EpisodeSpec], workers: int) -> list[list[EpisodeSpec]]:
    return [list(plan[i::workers]) for i in range(workers)]


def run_plan(plan: Sequence[EpisodeSpec], on_episode: Callable[[EpisodeSpec, TensorDict, dict], None],
             workers: int = 1, env_overrides: dict | None = None, expert_cfg: dict | None = None,
             frames_per_worker: int = 32) -> None:
    """Run every spec of ``plan`` through a TorchRL collector (``Collector`` for one worker,
    ``MultiSyncCollector`` across processes otherwise) and call ``on_episode(spec, episode_td, outcome)``
    in the main process for each complete episode, in completion order."""
    from torchrl.collectors import Collector, MultiSyncCollector

    # re-index by position (plans may be concatenated): the env tags steps with this index
    plan = [dataclasses.replace(s, index=i) for i, s in enumerate(plan)]
    if not plan:
        return
    by_index = {s.index: s for s in plan}
    workers = max(1, min(int(workers), len(plan)))
    scheds = split_schedule(plan, workers)
    factories = [functools.partial(make_scheduled_env, sch, dict(env_overrides or {}), dict(expert_cfg or {}))
                 for sch in scheds]
    if workers == 1:
        collector = Collector(factories[0], expert_policy, frames_per_batch=frames_per_worker, total_frames=-1)
    else:
        collector = MultiSyncCollector(factories, expert_policy, frames_per_batch=frames_per_worker * workers,
                                       total_frames=-1, cat_results="stack")
    pending: dict[int, list[TensorDict]] = {}
    remaining = set(by_index)

    def _term(signum, frame):  # SIGTERM: shut the workers down like Ctrl-C does
        raise KeyboardInterrupt

    import signal

    old_term = signal.signal(signal.SIGTERM, _term) if threading_main() else None
    try:
        for batch in collector:
            rows = batch.reshape(-1) if batch.batch_dims > 1 else batch
            # keep each worker's rows in time order: stacked [W, F] flattens worker-major
            idx = rows.get(("collect", "index"))
            done = rows.get(("next", "done")).reshape(-1)
            valid = idx >= 0
            if not valid.any():
                if not remaining:
                    break
                continue
            # contiguous runs per (worker, index): iterate rows in order
            cur_i, start = None, 0
            n = rows.shape[0]
            for r in range(n + 1):
                i = int(idx[r]) if r < n else None
                boundary = r == n or i != cur_i or (r > 0 and bool(done[r - 1]))
                if boundary and cur_i is not None and cur_i >= 0 and r > start:
                    pending.setdefault(cur_i, []).append(rows[start:r].clone())
                    if bool(done[r - 1]):
                        steps = torch.cat(pending.pop(cur_i), 0)
                        outcome = decode_outcome(steps.get(("next", "collect", "outcome"))[-1])
                        on_episode(by_index[cur_i], episode_from_steps(steps), outcome)
                        remaining.discard(cur_i)
                if boundary:
                    cur_i, start = i, r
            if not remaining:
                break
    finally:
        collector.shutdown()
        if old_term is not None:
            signal.signal(signal.SIGTERM, old_term)


def threading_main() -> bool:
    import threading

    return threading.current_thread() is threading.main_thread()


def summarize_outcomes(entries: Iterable[dict]) -> dict:
    """``{"episodes", "success_rate", "by_condition": {"plain@190": {"success", "trials", "failures"}}}``
    from episode metadata entries (each with ingredient, heat, outcome)."""
    by = {}
    n = ok = 0
    for e in entries:
        out = e.get("outcome") or {}
        c = by.setdefault(condition_key(e["ingredient"], e["heat"]), {"success": 0, "trials": 0, "failures": {}})
        c["trials"] += 1
        n += 1
        if out.get("success"):
            c["success"] += 1
            ok += 1
        for r in out.get("reasons", []):
            c["failures"][r] = c["failures"].get(r, 0) + 1
    return {"episodes": n, "success_rate": (ok / n) if n else 0.0, "by_condition": dict(sorted(by.items()))}


__all__ = ["EpisodeSpec", "ScheduledEggEnv", "make_scheduled_env", "make_plan", "run_plan", "episode_key",
           "condition_key", "episode_seed", "encode_outcome", "decode_outcome", "summarize_outcomes",
           "REASONS", "MODES", "ReplayActor", "RandomSmoothActor", "episode_from_steps"]

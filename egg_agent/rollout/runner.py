"""Running a schedule of episodes through TorchRL collectors -- the one loop that collection,
evaluation and checkpoint selection share.

:func:`make_rollout_env` builds a worker's env (``TransformedEnv(ScheduledEggEnv, [InitTracker,
(SafetyGuard), (the policy's state primer)])``); :func:`run_schedule` splits the schedule over ``workers``
(``Collector`` for one, ``MultiSyncCollector`` across spawned processes otherwise) and feeds every batch
to an :class:`EpisodeAccumulator`, which groups the steps by episode id and hands each complete episode
(its steps and decoded outcome) to a callback as soon as its last step arrives.
"""

from __future__ import annotations

import signal
import threading
from collections.abc import Callable, Sequence
from dataclasses import asdict, replace
from functools import partial

import numpy as np
import torch
from tensordict import TensorDictBase

from egg_agent.logs import progress
from egg_agent.rollout.env import ScheduledEggEnv, actor_policy
from egg_agent.rollout.episodes import PAD_ID, EpisodeSpec, decode_outcome, shard


def make_rollout_env(schedule, env_cfg: dict | None = None, *, expert_cfg: dict | None = None,
                     random_duration=(180, 360), command_noise: float = 0.0, command_noise_corr: float = 0.9,
                     end_on_nonfinite: bool = False, safety: dict | None = None, state_sizes: dict | None = None,
                     label_expert: bool = False, beta: float = 0.0, takeover_step: int | None = None,
                     threads: int = 1, scene_measures: bool = False, exit_from: str = "expert"):
    """One worker's env. ``safety``: ``eval.safety`` fields (missing ones take
    :class:`egg_agent.config.SafetyConfig`'s defaults; None: no guard, the actor's commands go to the arm
    as they are); ``state_sizes``: the policy's recurrent state sizes, ``{name: size | shape}`` with the
    names of :func:`egg_agent.policy.registry.state_keys` (a primer carries them)."""
    from torchrl.data import Unbounded
    from torchrl.envs import InitTracker, TransformedEnv
    from torchrl.envs.transforms import Compose, TensorDictPrimer

    torch.set_num_threads(int(threads))
    base = ScheduledEggEnv(schedule, env_cfg, expert_cfg, random_duration=random_duration,
                           command_noise=command_noise, command_noise_corr=command_noise_corr,
                           end_on_nonfinite=end_on_nonfinite, label_expert=label_expert, beta=beta,
                           takeover_step=takeover_step, scene_measures=scene_measures, exit_from=exit_from)
    ts = [InitTracker()]
    if safety is not None:
        from egg_agent.config import SafetyConfig
        from egg_agent.rollout.safety import SafetyGuard

        s = {**asdict(SafetyConfig()), **dict(safety)}
        lo, hi = base.action_spec.space.low, base.action_spec.space.high
        ts.append(SafetyGuard(lo, hi, torque_limit=base.torque_limit, torque_fraction=float(s["torque_fraction"]),
                              margin=float(s["joint_margin_rad"]), out_of_range=str(s["out_of_range"]),
                              max_step_rad=float(s["max_step_rad"])))
    if state_sizes:
        from egg_agent.policy.registry import state_keys

        keys = state_keys()
        shape = lambda n: (int(n),) if isinstance(n, int) else tuple(int(x) for x in n)  # noqa: E731
        ts.append(TensorDictPrimer({keys[k]: Unbounded(shape=shape(n)) for k, n in state_sizes.items()},
                                   expand_specs=True))
    return TransformedEnv(base, Compose(*ts))


def state_sizes(cell) -> dict[str, int]:
    """The sizes of an MTRNN cell's recurrent state (what the env's primer carries between steps)."""
    return {"u_cf": cell.cf_size, "u_cs": cell.cs_size, "y_io": cell.io_dim}


def make_actor_policy():
    """Policy factory of actor episodes (module level: spawned workers unpickle it)."""
    return actor_policy


class EpisodeAccumulator:
    """Groups the steps of collector batches by ``("episode_info", "id")``; an episode is complete at its
    final step (``("next", "outcome", "final")``). ``select(eid)``: the keys kept of an episode's steps
    (None: all); ``on_complete(eid, steps, outcome)``: called once per complete episode, which is then
    dropped (without it the steps are kept for :meth:`steps`)."""

    def __init__(self, select: Callable[[int], Sequence | None] | None = None,
                 on_complete: Callable[[int, TensorDictBase, dict], None] | None = None):
        self.select = select or (lambda eid: None)
        self.on_complete = on_complete
        self.parts: dict[int, list[TensorDictBase]] = {}
        self.outcome: dict[int, dict] = {}

    def add(self, batch: TensorDictBase) -> None:
        flat = batch.reshape(-1)  # a stacked [W, F] batch flattens worker-major: each worker's rows in order
        ids = flat.get(("episode_info", "id")).reshape(-1)
        valid = ids != PAD_ID
        mask = flat.get(("collector", "mask"), None)
        if mask is not None:
            valid &= mask.reshape(-1)
        final = flat.get(("next", "outcome", "final")).reshape(-1)
        seen = []
        for eid in ids[valid].tolist():
            if eid not in seen:
                seen.append(eid)
        for eid in seen:
            if eid in self.outcome:
                continue
            rows = ((ids == eid) & valid).nonzero().reshape(-1)
            keys = self.select(eid)
            part = flat[rows]
            self.parts.setdefault(eid, []).append((part.select(*keys, strict=False) if keys else part).clone())
            ends = rows[final[rows]]
            if len(ends):
                outcome = decode_outcome(flat.get(("next", "outcome"))[int(ends[0])])
                self.outcome[eid] = outcome
                if self.on_complete is not None:
                    self.on_complete(eid, torch.cat(self.parts.pop(eid), 0), outcome)

    def complete(self, ids) -> bool:
        return all(i in self.outcome for i in ids)

    def steps(self, eid: int) -> TensorDictBase | None:
        parts = self.parts.get(eid)
        return torch.cat(parts, 0) if parts else None


def run_schedule(schedule: Sequence[EpisodeSpec], acc: EpisodeAccumulator, *, env_kwargs: dict,
                 policy_factory: Callable = make_actor_policy, workers: int = 1, frames_per_worker: int = 32,
                 threads: int = 1, show_progress: bool = False, desc: str = "rollout") -> EpisodeAccumulator:
    """Play ``schedule`` (episode indices unique: :func:`reindex`) and feed the batches to ``acc`` until
    every episode is complete. ``env_kwargs``: :func:`make_rollout_env`'s keywords."""
    from torchrl.collectors import Collector, MultiSyncCollector

    if len({s.index for s in schedule}) != len(schedule):
        raise ValueError("run_schedule: episode indices must be unique (reindex the schedule)")
    if not schedule:
        return acc
    workers = max(1, min(int(workers), len(schedule)))
    # torchrl's collectors set this process's torch threads (and MultiSyncCollector's shutdown raises them
    # again): restored below, so a trainer that checks its policy in closed loop (train.select, DAgger)
    # keeps its own thread count (two threads on the MTRNN's small matrices ran it ~4x slower here)
    caller_threads = torch.get_num_threads()
    env_fns = [partial(make_rollout_env, s, threads=threads, **env_kwargs) for s in shard(schedule, workers)]
    common = dict(total_frames=-1, split_trajs=False, env_device="cpu", policy_device="cpu", storing_device="cpu",
                  trust_policy=True)
    if workers == 1:
        collector = Collector(env_fns[0], policy_factory=policy_factory, frames_per_batch=int(frames_per_worker),
                              **common)
    else:
        collector = MultiSyncCollector(env_fns, policy_factory=policy_factory,
                                       frames_per_batch=int(frames_per_worker) * workers, num_threads=1,
                                       num_sub_threads=int(threads), cat_results="stack", **common)
    ids = [s.index for s in schedule]
    bar = progress(len(ids), desc, show_progress)

    def _term(signum, frame):  # SIGTERM: shut the workers down as Ctrl-C does
        raise KeyboardInterrupt

    old_term = signal.signal(signal.SIGTERM, _term) if threading.current_thread() is threading.main_thread() else None
    done = 0
    try:
        for batch in collector:
            acc.add(batch)
            n = len(acc.outcome)
            bar.update(n - done)
            done = n
            if acc.complete(ids):
                break
    finally:
        bar.close()
        collector.shutdown()
        torch.set_num_threads(caller_threads)
        if old_term is not None:
            signal.signal(signal.SIGTERM, old_term)
    return acc


def reindex(schedule: Sequence[EpisodeSpec]) -> list[EpisodeSpec]:
    """The specs numbered by position (a plan filtered or concatenated from several)."""
    return [s if s.index == i else replace(s, index=i) for i, s in enumerate(schedule)]


def stack_column(steps: TensorDictBase, key) -> np.ndarray | None:
    """One key of an episode's steps as a numpy array (None if absent)."""
    return steps.get(key).numpy() if steps is not None and key in steps.keys(True) else None

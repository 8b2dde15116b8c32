"""The rollout env: :class:`ScheduledEggEnv`, a TorchRL ``EnvBase`` that plays a schedule of episodes.

Each collector worker owns one and plays its share of a schedule (:func:`~egg_agent.rollout.episodes.shard`):

* at every reset it switches to the next :class:`~egg_agent.rollout.episodes.EpisodeSpec`: the sim env of
  its condition (one :func:`envs.make_egg_env` per condition, cached, reseeded with the episode's seed)
  and, for the modes ``expert`` / ``replay`` / ``random``, a fresh in-env actor
  (:mod:`~egg_agent.rollout.actors`) seeded from the spec, whose command it writes as
  ``("actor", "action")`` / ``("actor", "phase")`` (the collector's policy :func:`actor_policy` sends it);
* every step carries ``("episode_info", ...)`` (id, seed, trial, heat), the turner tip
  ``("info", "turner_tip")`` (with ``scene_measures`` also ``("info", "pan_occlusion")`` and
  ``("info", "doneness")``, docs/sim.md "Scene measures") and, on the final step, the outcome under ``("outcome", ...)``
  (:func:`~egg_agent.rollout.episodes.encode_outcome`), so whole episodes can be rebuilt from the
  collector's batches in the main process (:mod:`~egg_agent.rollout.runner`);
* with ``command_noise`` > 0 (DART demos) the arm executes each command plus an AR(1) perturbation seeded
  from the episode, while ``"action"`` stays the intended command;
* relabelling (DAgger, ``label_expert``): in a ``"policy"`` episode a shadow scripted expert, synced to the
  arm's actual state every step (:meth:`envs.expert.ScriptedExpert.sync`), writes the command it would
  send as ``("actor", "action")``; with probability ``beta`` per step (seeded from the episode), and on
  every step from ``takeover_step`` on, the arm executes that command instead of the policy's; with
  ``exit_from="policy"`` (``train.dagger.exit_from``) the shadow expert's exit is the policy's own exit flag
  ``("exit", "flag")`` of the step before (:meth:`envs.expert.ScriptedExpert.command_exit`), so its labels
  and its phase (the rounds' flag in T[t]) go home when the policy's flag does, and not before;
* robustness: an exception inside the sim or the actor ends that episode with the reason ``error``; with
  ``end_on_nonfinite`` (collection) a non-finite observation ends it with ``nonfinite`` (in evaluation the
  safety guard handles it instead);
* a worker whose share is done plays cheap one-step padding episodes (id ``PAD_ID``, dropped).
"""

from __future__ import annotations

import math
import os
import traceback

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
import torch  # noqa: E402
from tensordict import TensorDict, TensorDictBase  # noqa: E402
from torchrl.data import Bounded, Categorical, Composite, Unbounded  # noqa: E402
from torchrl.envs import EnvBase  # noqa: E402

from egg_agent.policy.exit_flag import FLAG_KEY  # noqa: E402
from egg_agent.rollout.actors import make_actor  # noqa: E402
from egg_agent.rollout.episodes import PAD_ID, REASONS, EpisodeSpec, encode_outcome  # noqa: E402
from envs.expert import PHASE_ID, ExpertConfig, ScriptedExpert  # noqa: E402

#: second word of the command-noise RNG seed ([episode seed, NOISE_STREAM]): its own stream per episode
NOISE_STREAM = 0xDA27
#: the same for the per-step draws of who acts in a DAgger rollout
BETA_STREAM = 0xB37A


def actor_policy(td: TensorDictBase) -> TensorDictBase:
    """The collector policy of actor episodes: send the in-env actor's command."""
    td.set("action", td.get(("actor", "action")).clone())
    return td


class ScheduledEggEnv(EnvBase):
    """Plays a list of episodes of the egg task, one per reset (module docstring).

    ``env_cfg``: :class:`envs.EnvConfig` fields (a dict) shared by all episodes; ``expert_cfg``: the
    in-env actors' :class:`envs.expert.ExpertConfig`; ``random_duration``: the random-motion actor's range
    of steps; ``command_noise`` / ``command_noise_corr``: the DART perturbation of executed commands.
    """

    def __init__(self, schedule, env_cfg: dict | None = None, expert_cfg: ExpertConfig | dict | None = None, *,
                 random_duration=(180, 360), command_noise: float = 0.0, command_noise_corr: float = 0.9,
                 end_on_nonfinite: bool = False, label_expert: bool = False, beta: float = 0.0,
                 takeover_step: int | None = None, scene_measures: bool = False, exit_from: str = "expert",
                 device="cpu"):
        super().__init__(device=device, batch_size=torch.Size([]))
        from envs import EnvConfig

        self._ppid = os.getppid()  # a collector worker whose parent died (killed run) exits
        self.schedule = [s if isinstance(s, EpisodeSpec) else EpisodeSpec(**s) for s in schedule]
        cfg = {k: (tuple(v) if isinstance(v, list) else v) for k, v in dict(env_cfg or {}).items()
               if k not in ("ingredient", "heat")}
        self._base_cfg = EnvConfig().replace(**cfg)
        if not isinstance(expert_cfg, ExpertConfig):
            expert_cfg = ExpertConfig().replace(**dict(expert_cfg or {}))
        self.expert_cfg = expert_cfg
        self.random_duration = tuple(random_duration)
        self.noise_std, self.noise_corr = float(command_noise), float(command_noise_corr)
        self.end_on_nonfinite = bool(end_on_nonfinite)
        self.label_expert, self.beta = bool(label_expert), float(beta)
        if exit_from not in ("expert", "policy"):
            raise ValueError(f"exit_from: 'expert' or 'policy', got {exit_from!r}")
        self.exit_from = exit_from
        self._policy_flag = False
        self.takeover_step = None if takeover_step is None else int(takeover_step)
        self.scene_measures = bool(scene_measures)
        self._envs: dict = {}
        self._next = 0
        self.current: EpisodeSpec | None = None
        self.inner = None
        self.actor = None
        self.shadow = False
        self.t = 0
        self.last_outcome: dict | None = None
        self.error: str | None = None
        first = self.schedule[0] if self.schedule else EpisodeSpec(PAD_ID, "plain", 190.0, 0, 0)
        proto = self._env_for(first.ingredient, first.heat)
        self._zero_obs = proto.observation_spec.zero()
        rng = torch.tensor(proto.physics.joint_range(), dtype=torch.float32)
        obs = proto.observation_spec.clone()
        obs["episode_info"] = Composite(
            id=Unbounded(shape=(1,), dtype=torch.int64), seed=Unbounded(shape=(1,), dtype=torch.int64),
            trial=Unbounded(shape=(1,), dtype=torch.int64), heat=Unbounded(shape=(1,), dtype=torch.float32),
            shape=())
        info = dict(turner_tip=Unbounded(shape=(3,), dtype=torch.float32))
        if self.scene_measures:
            info.update(pan_occlusion=Unbounded(shape=(1,), dtype=torch.float32),
                        doneness=Unbounded(shape=(1,), dtype=torch.float32),
                        raw=Unbounded(shape=(1,), dtype=torch.float32))
        obs["info"] = Composite(**info, shape=())
        obs["actor"] = Composite(action=Bounded(rng[:, 0], rng[:, 1], shape=(7,), dtype=torch.float32),
                                 phase=Unbounded(shape=(), dtype=torch.int64), shape=())
        bool_ = lambda n: Categorical(2, shape=(n,), dtype=torch.bool)  # noqa: E731
        obs["outcome"] = Composite(
            final=bool_(1), success=bool_(1), reasons=bool_(len(REASONS)),
            end=Unbounded(shape=(1,), dtype=torch.int64), max_block_cm=Unbounded(shape=(1,), dtype=torch.float32),
            raw=Unbounded(shape=(1,), dtype=torch.int64), burnt=Unbounded(shape=(1,), dtype=torch.int64),
            pushed_out=Unbounded(shape=(1,), dtype=torch.int64), steps=Unbounded(shape=(1,), dtype=torch.int64),
            mean_doneness=Unbounded(shape=(1,), dtype=torch.float32),
            nonfinite_actions=Unbounded(shape=(1,), dtype=torch.int64),
            home_gap_rad=Unbounded(shape=(1,), dtype=torch.float32), shape=())
        self.inner = proto
        self.observation_spec = obs
        self.action_spec = proto.action_spec.clone()
        self.reward_spec = proto.reward_spec.clone()
        self.done_spec = proto.done_spec.clone()
        self.torque_limit = torch.tensor(self._base_cfg.torque_limit, dtype=torch.float32)
        self._last_q = np.asarray(self._base_cfg.home_qpos, np.float64)

    # -- helpers
    def _env_for(self, ingredient: str, heat: float):
        from envs import make_egg_env

        key = (ingredient, float(heat))
        if key not in self._envs:
            self._envs[key] = make_egg_env(ingredient, heat, seed=0, config=self._base_cfg)
        return self._envs[key]

    def _extras(self, td: TensorDictBase, q, phase: int, outcome: dict | None, pad: bool = False) -> TensorDictBase:
        s = self.current
        td.set(("episode_info", "id"), torch.tensor([PAD_ID if pad else s.index], dtype=torch.int64))
        td.set(("episode_info", "seed"), torch.tensor([0 if pad else s.seed], dtype=torch.int64))
        td.set(("episode_info", "trial"), torch.tensor([0 if pad else s.trial], dtype=torch.int64))
        td.set(("episode_info", "heat"), torch.tensor([0.0 if pad else s.heat], dtype=torch.float32))
        tip = np.zeros(3) if pad else self.inner.physics.turner_tip_pos()
        td.set(("info", "turner_tip"), torch.as_tensor(np.asarray(tip, np.float32)))
        if self.scene_measures:  # Fig. 9's measures (docs/sim.md, "Scene measures")
            ph = self.inner.physics
            occ, done, raw = (0.0, 0.0, 0.0) if pad else (ph.pan_occlusion(), ph.mean_doneness(), float(ph.raw_mask().sum()))
            td.set(("info", "pan_occlusion"), torch.tensor([occ], dtype=torch.float32))
            td.set(("info", "doneness"), torch.tensor([done], dtype=torch.float32))
            td.set(("info", "raw"), torch.tensor([raw], dtype=torch.float32))
        td.set(("actor", "action"), torch.as_tensor(np.asarray(q), dtype=torch.float32))
        td.set(("actor", "phase"), torch.tensor(int(phase), dtype=torch.int64))
        for k, v in encode_outcome(outcome).items():
            td.set(("outcome", k), v)
        return td

    def _pad(self, first: bool) -> TensorDictBase:
        td = self._zero_obs.clone()
        flag = torch.tensor([not first])
        for k in ("done", "terminated"):
            td.set(k, flag.clone())
        td.set("truncated", torch.tensor([False]))
        if not first:
            td.set("reward", torch.zeros(1))
        return self._extras(td, self._last_q, PHASE_ID["hold"], None, pad=True)

    def _act(self, obs: TensorDictBase):
        if self.actor is None:  # a policy episode: the actor entry holds the measured pose
            return obs.get(("observation", "joint_angle")).numpy().astype(np.float64), PHASE_ID["hold"]
        if self.shadow:
            self.actor.sync(self.inner.physics)
            if self.exit_from == "policy":
                self.actor.command_exit(self._policy_flag)
        q, phase = self.actor.act(self.inner.physics)
        if not np.all(np.isfinite(q)):
            raise FloatingPointError("non-finite joint command")
        return q, phase

    def _executed(self, action: torch.Tensor) -> torch.Tensor:
        """The joint command the arm executes: the sent one plus the DART AR(1) perturbation."""
        if self.noise_std <= 0.0:
            return action
        eps = self._noise_rng.standard_normal(self._noise.shape)
        c = self.noise_corr
        self._noise = c * self._noise + math.sqrt(1.0 - c * c) * self.noise_std * eps
        return action + torch.as_tensor(self._noise, dtype=action.dtype)

    def _finite(self, td: TensorDictBase) -> bool:
        return all(bool(torch.isfinite(v).all()) for v in td.values(include_nested=True, leaves_only=True)
                   if v.is_floating_point())

    def _fail(self, err: BaseException) -> None:
        self.error = "".join(traceback.format_exception_only(type(err), err)).strip()

    # -- EnvBase API
    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        if self._next >= len(self.schedule):
            self.current, self.actor = None, None
            return self._pad(first=True)
        spec = self.schedule[self._next]
        self._next += 1
        self.current = spec
        self.inner = self._env_for(spec.ingredient, spec.heat)
        self.inner.set_seed(spec.seed)
        self.last_outcome, self.error = None, None
        td = self.inner._reset()
        self._last_obs = td.select("observation").clone()
        self.shadow = spec.mode == "policy" and self.label_expert
        self.actor = ScriptedExpert(self.expert_cfg) if self.shadow else make_actor(spec, self.expert_cfg,
                                                                                     self.random_duration)
        self.t = 0
        self._policy_flag = False
        self._beta_rng = np.random.default_rng([int(spec.seed), BETA_STREAM])
        if self.actor is not None:
            self.actor.reset(self.inner.physics, spec.rng_seed)
        self._noise_rng = np.random.default_rng([int(spec.seed), NOISE_STREAM])
        self._noise = np.zeros(self.action_spec.shape[-1])
        q, phase = self._act(td)
        self._last_q = q
        return self._extras(td, q, phase, None)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        if os.getppid() != self._ppid:  # orphaned worker of a killed run: stop at once
            os._exit(1)
        if self.current is None:
            return self._pad(first=False)
        env, reason = self.inner, None
        action = tensordict.get("action")
        if self.shadow and self.exit_from == "policy":
            flag = tensordict.get(FLAG_KEY, None)
            if flag is None:
                raise ValueError("exit_from='policy': the policy wrote no exit flag ('exit', 'flag'): "
                                 "train.dagger.exit_from=policy needs model.exit_flag=true")
            self._policy_flag = bool(float(flag.reshape(-1)[0]) > 0.5)
        if self.shadow:  # DAgger: the expert's command instead, with probability beta / after takeover
            take = self._beta_rng.uniform() < self.beta or (self.takeover_step is not None and self.t >= self.takeover_step)
            if take:
                action = torch.as_tensor(self._last_q, dtype=torch.float32)
        self.t += 1
        try:
            td = env._step(TensorDict({"action": self._executed(action)}, batch_size=[]))
            if self.end_on_nonfinite and not self._finite(td.select("observation")):
                reason = "nonfinite"
                td.update(self._last_obs.clone())
        except Exception as err:  # noqa: BLE001 - one broken episode must not end the run
            reason = "error"
            self._fail(err)
            td = self._last_obs.clone()
            td.set("reward", torch.zeros(1))
            td.set("success", torch.zeros(1, dtype=torch.bool))
            for k in ("done", "terminated", "truncated"):
                td.set(k, torch.zeros(1, dtype=torch.bool))
        done = bool(td.get("done").item()) or reason is not None
        q, phase = self._last_q, PHASE_ID["hold"]
        if not done:
            try:
                q, phase = self._act(td)
            except Exception as err:  # noqa: BLE001
                self._fail(err)
                reason, done = "error", True
        outcome = None
        if done:
            outcome = self._outcome(reason)
            if reason is not None:  # the rollout ended it: a termination
                for k, v in (("done", True), ("terminated", True), ("truncated", False)):
                    td.set(k, torch.tensor([v]))
        self._last_q = q
        self._last_obs = td.select("observation").clone()
        return self._extras(td, q, phase, outcome)

    def _outcome(self, reason: str | None) -> dict:
        env = self.inner
        try:
            out = dict(env.last_outcome or env.outcome_now())
        except Exception:  # noqa: BLE001
            out = {"success": False, "reasons": []}
        if reason is not None:
            out["success"] = False
            out["reasons"] = list(out.get("reasons", [])) + [reason]
            out["steps"] = int(getattr(env.task, "step_count", 0))
        self.last_outcome = out
        return out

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

"""DAgger rollouts (Ross et al., 2011) with the privileged scripted expert as the labeller.

The current policy drives the arm (``"policy"`` episodes with its recurrent state, through the safety
guard); a shadow expert synced to the arm's actual state every step says what it would command there
(``("actor", "action")``); with probability ``beta`` per step the arm executes the expert's command
instead (``beta=1``: the expert's own demos, ``0``: the policy alone). Every visited state is stored in
the dataset format with the observations as the policy saw them and the **expert's command as the
action** (so the motor target of Eq. 11 is the expert's), plus the outcome of the rollout. Seeds come from
the DAgger range (:data:`~egg_agent.rollout.episodes.DAGGER_BASE`), apart from demo, validation and test
seeds.

With ``exit_from="policy"`` (``train.dagger.exit_from``; a policy with ``model.exit_flag``) the shadow expert
goes home when the policy's own exit flag is set and never before
(:meth:`envs.expert.ScriptedExpert.command_exit`): its phase, the rounds' flag in T[t], then follows the flag
the policy deploys with (one step behind), so the rounds teach "stir while the flag is unset, go home once
it is" and leave the exit to the detector. Each episode also stores the policy's flag as
``"policy_exit_flag"`` [T].
"""

from __future__ import annotations

from functools import partial
from pathlib import Path

import torch

from egg_agent.logs import note
from egg_agent.rollout.collect import STEP_KEYS, episode_from_steps
from egg_agent.rollout.episodes import DAGGER_BASE, make_schedule, summarize_outcomes
from egg_agent.rollout.evaluate import make_eval_policy
from egg_agent.rollout.runner import EpisodeAccumulator, run_schedule

LABEL_KEY = ("actor", "action")
#: ``exit_from="policy"``: the policy's exit flag per step, stored as this episode key
POLICY_FLAG = "policy_exit_flag"


def dagger_rollouts(checkpoint: str, out_dir: Path, *, ingredients, heats, trials: int, seed_set: int, beta: float,
                    env_cfg: dict, expert_cfg: dict, safety: dict, state_sizes: dict, workers: int = 1,
                    chunk: int = 64, image_size: int | None = None, exit_from: str = "expert") -> dict:
    """Roll out ``checkpoint``'s policy on ``trials`` episodes per condition (seed set ``seed_set`` of the
    DAgger range), relabel every step with the expert, and write them to the dataset ``out_dir``
    (resumable by episode key); ``exit_from``: who decides the relabeller's exit, "expert" (the egg) or
    "policy" (its exit flag; module docstring). Returns the rollouts' outcome summary (how the mixed policy did)."""
    from egg_agent.data.writer import EpisodeWriter
    from egg_agent.policy.exit_flag import FLAG_KEY

    plan = make_schedule(ingredients, heats, trials, seed=seed_set, base=DAGGER_BASE, mode="policy")
    writer = EpisodeWriter(out_dir, image_size=image_size, source="sim",
                           extra={"dagger": {"checkpoint": str(checkpoint), "beta": float(beta), "seed_set": int(seed_set),
                                               "exit_from": exit_from}})
    done = writer.done_keys()
    todo = [s for s in plan if s.key not in done]
    by_index = {s.index: s for s in todo}

    def on_episode(eid, steps, outcome):
        spec = by_index[eid]
        td = episode_from_steps(steps, action_key=LABEL_KEY)
        if exit_from == "policy":
            td.set(POLICY_FLAG, steps.get(FLAG_KEY).reshape(-1).to(torch.float32).clone())
        writer.append(td, {**spec.meta(), "mode": "dagger", "beta": float(beta), "outcome": outcome, "source": "sim"})

    if todo:
        step_keys = [*STEP_KEYS, LABEL_KEY] + ([FLAG_KEY] if exit_from == "policy" else [])
        acc = EpisodeAccumulator(lambda eid: step_keys, on_episode)
        env_kwargs = dict(env_cfg=env_cfg, expert_cfg=dict(expert_cfg), safety=safety, state_sizes=state_sizes,
                          label_expert=True, beta=float(beta), exit_from=exit_from)
        run_schedule(todo, acc, env_kwargs=env_kwargs, workers=workers, frames_per_worker=chunk,
                     policy_factory=partial(make_eval_policy, ckpt_path=str(checkpoint), kind="model", threads=1))
    keys = {s.key for s in plan}
    summary = summarize_outcomes([e for e in writer.meta["episodes"] if e.get("key") in keys])
    note(f"dagger: {len(plan)} rollouts (beta {beta:g}) into {out_dir}: the mixed policy succeeded "
         f"{summary['success_rate']:.0%}")
    return summary

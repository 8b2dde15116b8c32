"""Baselines of the egg task, measured with the same collection machinery as the expert demos.

* **expert**: the privileged scripted expert (``collect.mode=expert``, the default);
* **replay**: open-loop replay of a recorded expert episode's joint commands in a fresh episode of the same
  condition (ingredient, heat) with another seed (``collect.mode=replay collect.replay_from=<expert
  dataset>``). Trial ``t`` of a condition replays the recording of trial ``t+1`` (cyclically) of that
  condition, on seed ``1000*seed + t + collect.replay_seed_offset``, which is never the recording's seed;
* **random**: random smooth motion (``collect.mode=random``): the expert's motion machinery with random
  sweep targets and blade turns, blind to the egg, going home after a random duration.

Command lines (each writes ``summary.json`` with ``success_rate`` and ``by_condition``)::

    python -m egg_agent collect collect.workers=2                          # expert, 32 demos
    python -m egg_agent collect collect.mode=replay collect.replay_from=<run>/dataset collect.workers=2
    python -m egg_agent collect collect.mode=random collect.workers=2 collect.images=false

:func:`replay_plan` / :func:`random_plan` build the plans; :func:`run_baseline` runs one into a dataset
(the ``collect`` command and the bench call it).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from egg_agent.collect import EpisodeSpec, condition_key, episode_key, episode_seed, make_plan
from egg_agent.errors import DataError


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
        by_cond.setdefault(condition_key(e["ingredient"], e["heat"]), []).append(i)
    plan = []
    for trial in range(first_trial, first_trial + trials):
        for ing in ingredients:
            for heat in heats:
                rec = by_cond.get(condition_key(ing, heat))
                if not rec:
                    raise DataError(f"{ds.root}: no expert episode of {condition_key(ing, heat)} to replay "
                                    f"(has {sorted(by_cond)})")
                i = rec[(trial + 1) % len(rec)]
                entry = ds.episodes[i]
                td = ds.load_episode(i, with_features=False)
                seed = episode_seed(base_seed, trial) + seed_offset
                while seed == int(entry.get("seed", -1)):
                    seed += 1
                spec = EpisodeSpec(len(plan), episode_key(ing, heat, trial, "replay"), ing, float(heat), trial, seed,
                                   "replay", replay_actions=np.asarray(td.get("action").numpy(), np.float64),
                                   replay_phases=(td.get("expert_phase").numpy() if "expert_phase" in td.keys() else None),
                                   replay_of=entry.get("key"))
                plan.append(spec)
    return plan


def random_plan(ingredients: Sequence[str], heats: Sequence[float], trials: int, base_seed: int = 0,
                first_trial: int = 0) -> list[EpisodeSpec]:
    return make_plan(ingredients, heats, trials, base_seed, mode="random", first_trial=first_trial)


def expert_plan(ingredients: Sequence[str], heats: Sequence[float], trials: int, base_seed: int = 0,
                first_trial: int = 0) -> list[EpisodeSpec]:
    return make_plan(ingredients, heats, trials, base_seed, mode="expert", first_trial=first_trial)


def run_baseline(mode: str, out_dir, ingredients, heats, trials, *, base_seed: int = 0, workers: int = 1,
                 replay_from=None, env_overrides: dict | None = None, expert_cfg: dict | None = None,
                 images: bool = True, progress: bool = False) -> dict:
    """Run one baseline into the dataset ``out_dir`` (resumable) and return its summary."""
    from egg_agent.commands.collect import collect_plan

    if mode == "expert":
        plan = expert_plan(ingredients, heats, trials, base_seed)
    elif mode == "random":
        plan = random_plan(ingredients, heats, trials, base_seed)
    elif mode == "replay":
        if replay_from is None:
            raise DataError("replay baseline: no expert dataset given (collect.replay_from)")
        plan = replay_plan(replay_from, ingredients, heats, trials, base_seed)
    else:
        raise ValueError(f"unknown baseline {mode!r}")
    return collect_plan(plan, out_dir, workers=workers, env_overrides=env_overrides, expert_cfg=expert_cfg,
                        images=images, show_progress=progress)


__all__ = ["replay_plan", "random_plan", "expert_plan", "run_baseline"]

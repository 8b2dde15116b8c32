"""One episode scheme for collection, evaluation and checkpoint selection (docs/design.md, "Seeds").

* :class:`EpisodeSpec` -- one planned episode: condition (ingredient, heat), trial, sim seed, who acts
  (``mode``) and the seed of the in-env actor. An episode is a function of its spec alone, whatever
  worker and whatever position in a schedule it runs at.
* Seeds: trial ``k`` of seed set ``s`` in a range starting at ``base`` runs the sim seed
  ``base + 1000 * s + k`` (:func:`episode_seed`). Four disjoint ranges: demos ``DEMO_BASE`` (0; seed sets
  0..999, so below 1,000,000), tests ``TEST_BASE`` (``eval.seed_base``, 1,000,000; what ``evaluate``
  reports), validation ``VALIDATION_BASE`` (2,000,000; checkpoint selection in training) and DAgger
  ``DAGGER_BASE`` (3,000,000 + 1000 * (100 * train seed + round); the rollouts the expert relabels).
* :func:`condition_label` -- ``"plain@190"``; :data:`REASONS` -- every failure reason an outcome can hold;
  :func:`encode_outcome` / :func:`decode_outcome` -- the outcome as tensors on the final step of an episode
  and back; :func:`shard` -- the worker split.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
from tensordict import TensorDictBase

#: failure reasons: the sim's (``env.last_outcome["reasons"]``) and the rollout's own ("nonfinite": a
#: non-finite observation ended a demo; "error": an exception in the sim or the actor ended the episode)
REASONS = ("block", "burn", "raw", "push-out", "torque-limit", "timeout", "instability", "nonfinite", "error")
#: how an episode ended (outcome["end"])
ENDS = ("home", "torque-limit", "timeout", "instability")
#: who acts in an episode: an in-env actor (the scripted expert, an open-loop replay, random smooth motion)
#: or the collector's policy (``"policy"``: a trained model or the "hold" floor)
MODES = ("expert", "replay", "random", "policy")
#: each seed set holds at most this many trials (then the next seed set's seeds begin)
TRIALS_PER_SET = 1000
#: the episode id of the padding episodes a worker plays once its share is done (dropped)
PAD_ID = -1

DEMO_BASE = 0
TEST_BASE = 1_000_000
VALIDATION_BASE = 2_000_000
DAGGER_BASE = 3_000_000
#: the evaluation expert's RNG seed is ``seed + ACTOR_SEED_STRIDE * episode index``
ACTOR_SEED_STRIDE = 7919


def condition_label(ingredient: str, heat: float) -> str:
    """``"plain@190"`` (a non-integer heat keeps its decimals: ``"plain@180.5"``)."""
    return f"{ingredient}@{float(heat):g}"


def episode_seed(trial: int, seed: int = 0, base: int = DEMO_BASE) -> int:
    """The sim seed of trial ``trial`` of seed set ``seed`` in the range starting at ``base`` (module doc)."""
    return int(base) + 1000 * int(seed) + int(trial)


@dataclass
class EpisodeSpec:
    """One planned episode (see the module docstring)."""

    index: int
    ingredient: str
    heat: float
    trial: int
    seed: int
    mode: str = "expert"
    #: the in-env actor's RNG seed (None: the sim seed)
    actor_seed: int | None = None
    replay_actions: np.ndarray | None = None
    """[T, 7] joint commands to replay open-loop (mode "replay")."""
    replay_phases: np.ndarray | None = None
    replay_of: str | None = None
    """Key of the recorded episode being replayed."""

    @property
    def condition(self) -> str:
        return condition_label(self.ingredient, self.heat)

    @property
    def key(self) -> str:
        """The dataset key (``"plain@190#3"``; baselines ``"replay:plain@190#3"``) a collection resumes by."""
        base = f"{self.condition}#{self.trial}"
        return base if self.mode == "expert" else f"{self.mode}:{base}"

    @property
    def rng_seed(self) -> int:
        return int(self.seed if self.actor_seed is None else self.actor_seed)

    def meta(self) -> dict:
        """The dataset metadata of the episode."""
        out = {"key": self.key, "ingredient": self.ingredient, "heat": self.heat, "trial": self.trial,
               "seed": self.seed, "mode": self.mode}
        if self.replay_of is not None:
            out["replay_of"] = self.replay_of
        return out

    def record(self) -> dict:
        """The fields of an evaluation record (``episodes.jsonl``)."""
        return {"episode": self.index, "ingredient": self.ingredient, "heat": self.heat, "seed": self.seed,
                "trial": self.trial}


def make_schedule(ingredients: Sequence[str], heats: Sequence[float], trials: int, *, seed: int = 0,
                  base: int = DEMO_BASE, mode: str = "expert", first_trial: int = 0,
                  trial_major: bool = True) -> list[EpisodeSpec]:
    """Every ingredient x heat x trial. ``trial_major`` (collection): early trials first, so an interrupted
    collection has covered every condition; else condition by condition (evaluation, whose in-env expert
    is seeded by the episode's index, :data:`ACTOR_SEED_STRIDE`)."""
    conds = [(str(i), float(h)) for i in ingredients for h in heats]
    trial_ids = range(int(first_trial), int(first_trial) + int(trials))
    pairs = [(c, t) for t in trial_ids for c in conds] if trial_major else [(c, t) for c in conds for t in trial_ids]
    out = []
    for (ing, heat), t in pairs:
        s = episode_seed(t, seed, base)
        out.append(EpisodeSpec(len(out), ing, heat, t, s, mode,
                               actor_seed=None if trial_major else s + ACTOR_SEED_STRIDE * len(out)))
    return out


def shard(schedule: Sequence[EpisodeSpec], workers: int) -> list[list[EpisodeSpec]]:
    """Round-robin split across workers (shards differ by at most one episode)."""
    return [list(schedule[i::workers]) for i in range(workers)]


# --------------------------------------------------------------------------------------------------
# the outcome on the final step of an episode, as tensors (collector batches carry tensors only)

OUTCOME_INTS = ("raw", "burnt", "pushed_out", "steps", "nonfinite_actions")
OUTCOME_FLOATS = ("max_block_cm", "mean_doneness")


def encode_outcome(outcome: dict | None) -> dict[str, torch.Tensor]:
    """``{"final", "success", "reasons" (bool [len(REASONS)]), "end", <counts and sizes>}`` ("final" is False
    and the rest zero on every step but the last)."""
    o = outcome or {}
    reasons = set(o.get("reasons", []))
    end = o.get("end")
    out = {
        "final": torch.tensor([outcome is not None]),
        "success": torch.tensor([bool(o.get("success", False))]),
        "reasons": torch.tensor([r in reasons for r in REASONS]),
        "end": torch.tensor([ENDS.index(end) if end in ENDS else -1], dtype=torch.int64),
    }
    for k in OUTCOME_INTS:
        out[k] = torch.tensor([int(o.get(k, 0))], dtype=torch.int64)
    for k in OUTCOME_FLOATS:
        out[k] = torch.tensor([float(o.get(k, 0.0))], dtype=torch.float32)
    gap = o.get("home_gap_rad")
    out["home_gap_rad"] = torch.tensor([-1.0 if gap is None else float(gap)], dtype=torch.float32)  # -1: never left
    return out


def decode_outcome(o: TensorDictBase) -> dict:
    """The outcome dict of an episode from the ``"outcome"`` entry of its final step."""
    reasons = [r for r, b in zip(REASONS, o.get("reasons").reshape(-1).tolist()) if b]
    end = int(o.get("end").item())
    gap = float(o.get("home_gap_rad").item())
    return {
        "success": bool(o.get("success").item()) and not reasons,
        "reasons": reasons,
        "end": ENDS[end] if end >= 0 else None,
        "max_block_cm": round(float(o.get("max_block_cm").item()), 3),
        "raw": int(o.get("raw").item()),
        "burnt": int(o.get("burnt").item()),
        "pushed_out": int(o.get("pushed_out").item()),
        "steps": int(o.get("steps").item()),
        "mean_doneness": round(float(o.get("mean_doneness").item()), 4),
        "sim_nonfinite_actions": int(o.get("nonfinite_actions").item()),
        "home_gap_rad": None if gap < 0 else round(gap, 4),
    }


def tally_by_condition(rows) -> dict:
    """``{"plain@190": {"success", "trials", "failures": {reason: n}}}`` in first-seen order from
    ``(ingredient, heat, success, reasons)`` rows; a failed episode without a reason counts as "unknown"."""
    by: dict = {}
    for ingredient, heat, success, reasons in rows:
        c = by.setdefault(condition_label(ingredient, heat), {"success": 0, "trials": 0, "failures": {}})
        c["trials"] += 1
        if success:
            c["success"] += 1
        else:
            for r in reasons or ["unknown"]:
                c["failures"][r] = c["failures"].get(r, 0) + 1
    return by


def summarize_outcomes(entries) -> dict:
    """``{"episodes", "success_rate", "by_condition": {"plain@190": {"success", "trials", "failures"}}}``
    from episode entries (each with ingredient, heat, outcome)."""
    entries = list(entries)
    outs = [e.get("outcome") or {} for e in entries]
    by = tally_by_condition((e["ingredient"], e["heat"], bool(o.get("success")), o.get("reasons", []))
                            for e, o in zip(entries, outs))
    n, ok = len(entries), sum(bool(o.get("success")) for o in outs)
    return {"episodes": n, "success_rate": (ok / n) if n else 0.0, "by_condition": dict(sorted(by.items()))}

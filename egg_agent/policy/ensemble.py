"""An ensemble of trained policies acting as one (``eval.ensemble``; not in the paper, issue 18).

The training seeds of one recipe differ more in closed loop than any two recipes measured here (e.g. 3/40
to 17/40); each member's errors are partly its own, so combining their commands might stay nearer the
demonstrated path than any one of them (measured at ``paper_cpu``'s size: it does not, docs/results.md,
"An ensemble of training seeds"). Each step every member reads the same observation, advances its
own recurrent state and predicts a joint command; the ensemble sends the mean of the members' commands
(``mode="mean"``) or the command of the medoid member, the one nearest to all the others (``"medoid"``: a
majority where the members split between two behaviours, e.g. going home and stirring on, which the mean
would mix into neither).

The members' states travel in the env's primer with a member axis after the batch dims (``[*B, K, ...]``
under each of the policy's state keys: :func:`ensemble_state_sizes`), so the collector carries them like
one policy's. The per-step outputs other than the action (the attention map, Cs, ...) are the first
member's.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import torch
from tensordict import TensorDictBase

#: how the members' commands make the ensemble's (``eval.ensemble_mode``)
ENSEMBLE_MODES = ("mean", "medoid")


def ensemble_state_sizes(sizes: Mapping, members: int) -> dict:
    """One policy's state sizes (``{name: size | shape}``) with the member axis in front: ``{name: [K, ...]}``."""
    out = {}
    for name, n in sizes.items():
        shape = [int(n)] if isinstance(n, int) else [int(x) for x in n]
        out[name] = [int(members), *shape]
    return out


class EnsemblePolicy(torch.nn.Module):
    """``members``: composed policies of one architecture (``make_policy``'s); ``state_keys``: the tensordict
    keys of their recurrent state (:func:`egg_agent.policy.registry.state_keys`' values for the members'
    state names). ``action``: the mean of the members' actions (``mode="mean"``) or the medoid member's, the
    action with the least summed distance to the others' (``"medoid"``; a tie goes to the earlier member)."""

    def __init__(self, members: Sequence[torch.nn.Module], state_keys: Sequence[tuple], mode: str = "mean"):
        super().__init__()
        if len(members) < 2:
            raise ValueError(f"EnsemblePolicy: expected at least 2 members, got {len(members)}")
        if mode not in ENSEMBLE_MODES:
            raise ValueError(f"EnsemblePolicy: mode expected one of {list(ENSEMBLE_MODES)}, got {mode!r}")
        self.mode = mode
        self.members = torch.nn.ModuleList(members)
        self.state_keys = [tuple(k) for k in state_keys]

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        axis = td.batch_dims  # the member axis of every state entry
        have = set(td.keys(True, True))
        present = [k for k in self.state_keys if k in have]
        base = td.exclude(*present)
        actions, nexts, first = [], {k: [] for k in self.state_keys}, None
        for k, member in enumerate(self.members):
            sub = base.clone()
            for key in present:
                sub.set(key, td.get(key).select(axis, k))
            sub = member(sub)
            actions.append(sub.get("action"))
            for key in self.state_keys:
                nxt = sub.get(("next", *key), None)
                if nxt is not None:
                    nexts[key].append(nxt)
            first = sub if first is None else first
        for key in first.keys(True, True):  # the first member's per-step outputs (attention, Cs, ...)
            name = key if isinstance(key, tuple) else (key,)
            if name[0] != "next" and key not in have:
                td.set(key, first.get(key))
        td.set("action", combine(torch.stack(actions, 0), self.mode))
        for key, vals in nexts.items():
            if len(vals) == len(self.members):
                td.set(("next", *key), torch.stack(vals, axis))
        return td


def combine(actions: torch.Tensor, mode: str) -> torch.Tensor:
    """The ensemble's action from the members' ``actions`` [K, *B, D]: their mean, or the medoid's."""
    if mode == "mean":
        return actions.mean(0)
    k = actions.shape[0]
    flat = actions.reshape(k, -1, actions.shape[-1]).transpose(0, 1)  # [N, K, D]
    cost = torch.cdist(flat, flat).sum(-1)  # [N, K]: each member's summed distance to the others
    pick = cost.argmin(-1)  # the first of equal minima
    out = flat[torch.arange(flat.shape[0]), pick]
    return out.reshape(actions.shape[1:])

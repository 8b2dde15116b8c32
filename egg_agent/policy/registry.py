"""The ``policy`` group's learning algorithms, one class per algorithm (robomimic's ``algo/`` style):
``mtrnn`` (the paper's model, :mod:`egg_agent.policy.mtrnn`; trained by the trainer's ``fit_mtrnn``),
``act`` (:class:`egg_agent.policy.act.ACTPolicy`) and ``bc_rnn`` (:class:`egg_agent.policy.bc_rnn.BCRNNPolicy`).

An algorithm class other than the MTRNN has: ``training_data(T, target, mask)`` (its samples from the padded
IO sequences of Eq. 5 and their targets), ``epoch_batches(data, batch_size, generator)``, ``make_loss()``
(``loss_fn(batch) -> (loss, metrics)``), ``actor()`` (a step-wise TensorDict module: T[t], ``is_init`` and
its state keys -> ``("policy", "motor")`` and ``("next", state)``), ``state_sizes()`` (the shapes the env's
primer carries) and ``predict_motor(T, mask)`` (the actor's commands over whole sequences).
"""

from __future__ import annotations

from importlib import import_module

from egg_agent.policy.config import POLICY_NAMES, PolicyConfig
from egg_agent.policy.io import Layout

#: algorithm name -> (module, class); the MTRNN is built by :class:`egg_agent.policy.model.EggModel` itself
ALGORITHMS = {"act": ("egg_agent.policy.act", "ACTPolicy"), "bc_rnn": ("egg_agent.policy.bc_rnn", "BCRNNPolicy")}


def policy_class(name: str):
    if name not in ALGORITHMS:
        raise ValueError(f"policy.name: expected one of {list(POLICY_NAMES)}, got {name!r}")
    mod, cls = ALGORITHMS[name]
    return getattr(import_module(mod), cls)


def build_policy_net(policy: PolicyConfig, layout: Layout):
    """The network of ``policy.name`` (not the MTRNN) for an IO layout, with its ``policy.<name>`` settings."""
    return policy_class(policy.name)(getattr(policy, policy.name), layout)


def state_keys() -> dict:
    """Every policy's recurrent-state names -> tensordict keys (what a rollout env's primer carries)."""
    from egg_agent.policy.act import STATE_KEYS as ACT_KEYS
    from egg_agent.policy.bc_rnn import STATE_KEYS as BC_KEYS
    from egg_agent.policy.exit_flag import COUNT_KEY, STEP_KEY
    from egg_agent.policy.mtrnn import STATE_KEYS as MTRNN_KEYS

    return {**MTRNN_KEYS, **ACT_KEYS, **BC_KEYS, "exit_count": COUNT_KEY, "exit_step": STEP_KEY}


def state_sizes_of(model) -> dict:
    """The recurrent state an :class:`~egg_agent.policy.model.EggModel`'s policy carries between steps:
    ``{name: size}`` (MTRNN: ints, as before) or ``{name: shape list}``."""
    if model.policy_name == "mtrnn":
        cell = model.mtrnn.cell
        sizes = {"u_cf": cell.cf_size, "u_cs": cell.cs_size, "y_io": cell.io_dim}
    else:
        sizes = dict(model.net.state_sizes())
    if getattr(model.cfg, "exit_flag", False):  # the exit gate's latch (egg_agent/policy/exit_flag.py)
        sizes["exit_count"] = 1 if model.policy_name == "mtrnn" else [1]
        if model.exit_detector.counts_steps:  # the step count of the detector's time input or deadline
            sizes["exit_step"] = 1 if model.policy_name == "mtrnn" else [1]
    return sizes


def policy_label(name: str, policy: str, attention_kind: str | None = None) -> str:
    """The row label of a run in tables: its experiment ``name``, with ``@policy(<policy>)`` appended
    when the policy is not the MTRNN and the experiment is not named for it (``act_cpu`` stays ``act_cpu``,
    ``paper_cpu`` with ``policy=act`` is ``paper_cpu@policy(act)``), and ``@attention(<kind>)`` for a gate
    variant of ``model.attention_kind`` other than Eq. 4's that the name does not mention (``quickstart``
    with ``attention=sigmoid`` is ``quickstart@attention(sigmoid)``: a row of its own, not pooled)."""
    label = name
    if not (policy in (None, "mtrnn") or name == policy or name.startswith(f"{policy}_")):
        label = f"{name}@policy({policy})"
    if attention_kind not in (None, "paper") and str(attention_kind) not in name:
        label = f"{label}@attention({attention_kind})"
    return label


def policy_name_of(config: dict | None) -> str:
    """The policy of a run's resolved config (a checkpoint's or ``.hydra/config.yaml``'s); "mtrnn" where
    the config has no ``policy`` node (runs from before the group)."""
    node = (config or {}).get("policy") or {}
    return str(node.get("name", "mtrnn"))

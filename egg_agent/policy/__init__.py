"""The paper's model, readable (Method section): CAE (Table I), sensor-modality attention (Eqs. 2-4),
MTRNN (Eqs. 5-10, Table II), the composed policy, and the training loss (Eq. 11).

One concept per file: ``config`` (dataclasses + validation), ``io`` (T[t] layout), ``cae``,
``attention``, ``mtrnn`` (cell + TensorDict module), ``loss``, ``model`` (EggModel, the deployed
policy); the ``policy`` group's other algorithms, one file each: ``act``, ``bc_rnn``, and ``registry``. The speed-ups, tested equal to the readable cell, are in :mod:`egg_agent.policy.fast`. Names below are imported lazily, so ``import egg_agent.policy.config``
(done by the CLI's config schema) stays light.
"""

from importlib import import_module

_EXPORTS = {
    "CAEConfig": "config", "FeedbackConfig": "config", "MTRNNConfig": "config", "ModelConfig": "config",
    "model_config_from_dict": "config", "validate": "config",
    "IO_KEY": "io", "IO_SOURCE_KEYS": "io", "assemble_io": "io", "io_layout": "io", "masked_modality_mse": "io",
    "mtrnn_loss": "loss", "mtrnn_predict": "loss",
    "MTRNN": "mtrnn", "MTRNNCell": "mtrnn", "OUT_KEYS": "mtrnn", "STATE_KEYS": "mtrnn", "plain_sequence": "mtrnn",
    "EggModel": "model", "build_model": "model", "load_policy_checkpoint": "model", "make_io_module": "model",
    "make_policy": "model",
    "PolicyConfig": "config", "ACTConfig": "config", "BCRNNConfig": "config", "POLICY_NAMES": "config",
    "ACTPolicy": "act", "BCRNNPolicy": "bc_rnn", "build_policy_net": "registry", "state_sizes_of": "registry",
}
__all__ = list(_EXPORTS)


def __getattr__(name):
    if name in _EXPORTS:
        return getattr(import_module(f"egg_agent.policy.{_EXPORTS[name]}"), name)
    raise AttributeError(f"module 'egg_agent.policy' has no attribute {name!r}")

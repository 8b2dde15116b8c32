"""Model hyper-parameters (paper, Sec. "Proposed learning model", Tables I-II, Eq. 10).

Plain dataclasses with list defaults (``field(default_factory=...)``) so they work as OmegaConf / Hydra
structured configs. Every size, time constant and feedback rate used by :mod:`egg_agent.policy` comes
from here; :func:`validate` checks value ranges and raises :class:`egg_agent.errors.ConfigError` with one
line naming the offending key.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field, fields, is_dataclass
from typing import Any

from egg_agent.errors import ConfigError
from egg_agent.policy.attention import ATTENTION_KINDS

#: IO modalities in the order they appear in T[t] (Eq. 5: image features, torque, tactile, motor).
MODALITY_ORDER = ["image_whole", "image_trimmed", "torque", "tactile", "motor"]
#: Image modality -> camera view name used in the data keys ("observation", "image"|"feature", view).
IMAGE_VIEWS = {"image_whole": "whole", "image_trimmed": "trimmed"}
#: Widths of the sensor modalities (robot hardware: 7 joints, 4 tactile sensors).
SENSOR_DIMS = {"torque": 7, "tactile": 4, "motor": 7}
#: Supported CAE output activations (see :mod:`egg_agent.policy.cae`).
CAE_OUTPUT_ACTIVATIONS = ["sigmoid", "relu"]
CAE_LATENT_NORMS = ("batch", "none")
#: Where the policy takes image features from: encode the raw images, or read precomputed features.
IMAGE_INPUTS = ["image", "feature"]
#: Weight formats of the deployed policy's big matrices (see :mod:`egg_agent.policy.fast.quant`).
INFERENCE_WEIGHTS = ["fp32", "bf16", "int8"]


@dataclass
class CAEConfig:
    """Table I. ``channels`` are the three stride-2 convolutions; the FC width is 32*(S/8)^2 (8192 at 128)."""

    image_size: int = 128
    channels: list[int] = field(default_factory=lambda: [8, 16, 32])
    kernel: int = 4
    stride: int = 2
    fc_hidden: int = 1000
    mid_whole: int = 20
    mid_trimmed: int = 30
    #: Table I lists ReLU for the last deconvolution; sigmoid keeps reconstructions in [0, 1] like the
    #: normalised images (our default, documented deviation). "relu" reproduces the table literally.
    output_activation: str = "sigmoid"
    #: "batch": batch normalisation of the latent's pre-activation, before its sigmoid (our default,
    #: documented deviation: without it the latent saturates at 1 for every frame within ~25 Adam steps
    #: on the sim's camera, whose frames differ little, and the image features carry nothing); folded into
    #: the FC layer for inference. "none": Table I literally.
    latent_norm: str = "batch"


@dataclass
class MTRNNConfig:
    """Table II: fast context Cf (30 nodes, tau 5), slow context Cs (7 nodes, tau 32)."""

    cf_size: int = 30
    cs_size: int = 7
    tau_cf: float = 5.0
    tau_cs: float = 32.0
    bias: bool = True


@dataclass
class FeedbackConfig:
    """Eq. 10 feedback rate alpha per modality (paper: 0.8 motor, 0.6 the others); image = both views."""

    motor: float = 0.8
    torque: float = 0.6
    tactile: float = 0.6
    image: float = 0.6


@dataclass
class ModelConfig:
    cae: CAEConfig = field(default_factory=CAEConfig)
    mtrnn: MTRNNConfig = field(default_factory=MTRNNConfig)
    feedback: FeedbackConfig = field(default_factory=FeedbackConfig)
    #: Sensor-modality attention (Eqs. 2-4); False is the ``no_attention`` ablation (A == fixed_attention).
    attention: bool = True
    #: With ``attention: false``, the constant value of A on every IO dimension: 1.0 is the paper's
    #: ablation; 0.504 (about sigmoid(1/68), the mean of Eq. 4's A over 68 IO dims) keeps the gate's scale
    #: and removes only its modulation (``const_attention_high_cpu``). Must be 1.0 with attention on.
    fixed_attention: float = 1.0
    #: The gate's form with ``attention: true`` (egg_agent/policy/attention.py; issue 20): "paper" (Eq. 4,
    #: sigmoid(softmax(tanh(u_A))) over the IO dims), "scaled_softmax" (D * softmax(tanh(u_A)): mean 1),
    #: "sigmoid" (sigmoid(u_A): independent gates in (0, 1)), "modality" (one gate per modality, M *
    #: softmax over the M modalities, broadcast over each modality's dims). Must be "paper" with
    #: ``attention: false`` (there is no gate to vary).
    attention_kind: str = "paper"
    #: IO modalities present (subset of MODALITY_ORDER; T[t] always follows MODALITY_ORDER).
    modalities: list[str] = field(default_factory=lambda: list(MODALITY_ORDER))
    #: The exit flag (not in the paper; issue 18; docs/design.md, "The exit flag"): one more IO dimension
    #: e[t] after the motor angles, "the egg is done: go home" -- in training 1 from the expert's way home
    #: on (the demos' ``expert_phase``), at deployment set by the exit detector (a logistic regression from
    #: the frame's CAE features) and latched; its Eq. 10 feedback rate is 0 (the input is never the model's
    #: own prediction). The MTRNN learns the way home as the flag's consequence, the decision is the detector's.
    exit_flag: bool = False
    #: the detector's probability above which a frame counts as "done"
    exit_threshold: float = 0.5
    #: consecutive "done" frames that set the flag; once set it stays set for the episode
    exit_confirm_steps: int = 3
    #: the exit detector also reads the elapsed time t (steps since the episode's start; not in the paper,
    #: issue 18): p[t] = sigmoid(w . f[t] + c t + b). Cooking only advances with time, so t separates a done
    #: egg from a nearly done one that looks alike in the features; its step count is recurrent state.
    exit_detector_time: bool = False
    #: the flag is also set, at the latest, at the step the latest demo went home (not in the paper, issue 18):
    #: a deadline fitted on the demos with the detector (the checkpoint holds it), so a detector that never reads
    #: the egg as done (an egg of a colour the demos never showed) still ends the episode home, not at the time
    #: limit; the step count is recurrent state (as ``exit_detector_time``'s)
    exit_deadline: bool = False
    #: "image": the policy runs the CAE encoders on ("observation","image",view); "feature": it reads
    #: precomputed ("observation","feature",view).
    image_input: str = "image"
    #: Deployment only (``load_policy_checkpoint`` / ``make_policy(..., inference=True)``; never training,
    #: checkpoints stay fp32): format of the big weight matrices of the deployed policy (the CAE encoder
    #: FC layers). "int8" = weight-only int8 per output channel (4x fewer bytes; policy step ~4x faster
    #: at batch 1, feature error ~1e-3, see tests/test_modules_quant.py); "bf16"; "fp32" = unchanged.
    inference_weights: str = "int8"
    #: Only nn.Linear layers with at least this many weights are compressed (the 8,192 x 1,000 FC layers;
    #: the 1,000 x MID FC and the MTRNN matrices are tiny and stay fp32).
    inference_min_numel: int = 65536


#: The learning algorithms of the ``policy`` config group (one class per algorithm, robomimic's algo/
#: style: :mod:`egg_agent.policy.registry`). "mtrnn" is the paper's model (``model.mtrnn``).
POLICY_NAMES = ("mtrnn", "act", "bc_rnn")
BC_RNN_LOSSES = ("l2", "l1")


@dataclass
class ACTConfig:
    """ACT (Zhao et al. 2023, action chunking with transformers) through torchrl's ``ACTModel`` / ``ACTLoss``
    (:mod:`egg_agent.policy.act`), sized for a 2-core CPU (LeRobot: dim 512, 4 encoder / 1 decoder layers,
    chunk 100 at 50 Hz; here 2.5 Hz, so a chunk of 10 steps is 4 s). Input: T[t] (Eq. 5), the MTRNN's
    per-step vector; output: the next ``chunk_size`` joint commands (normalised)."""

    chunk_size: int = 10
    hidden_dim: int = 128
    nheads: int = 4
    #: the CVAE encoder's transformer layers (torchrl's ACTModel has no separate observation encoder)
    num_encoder_layers: int = 2
    num_decoder_layers: int = 1
    latent_dim: int = 32
    dim_feedforward: int = 512
    dropout: float = 0.1
    #: beta of ACTLoss: L1 + kl_weight * KL (ACT: 10)
    kl_weight: float = 10.0
    #: test time: blend the overlapping chunks with ACT's exponential weights w_i = exp(-m i), i = 0 the
    #: oldest prediction (true), or execute each chunk open loop and query every chunk_size steps (false)
    temporal_ensemble: bool = True
    #: m of the temporal ensembling weights (ACT: 0.01)
    ensemble_m: float = 0.01
    #: an epoch is every step once (at paper_cpu's data ~200 minibatches, ~25 s on one EPYC core)
    epochs: int = 50
    batch_size: int = 64
    lr: float = 1e-4
    weight_decay: float = 1e-4


@dataclass
class BCRNNConfig:
    """BC-RNN (Mandlekar et al. 2021, robomimic): an LSTM (torchrl's ``LSTMModule``) over T[t] and an MLP
    head to the next joint command; trained on sequences of ``seq_len`` steps (state zero at their start),
    its state reset every ``seq_len`` steps in rollouts, as robomimic does. Deterministic head, plain
    ``loss`` (l2 or l1); robomimic's GMM head is not used (:mod:`egg_agent.policy.bc_rnn`)."""

    hidden_size: int = 400
    num_layers: int = 2
    seq_len: int = 10
    loss: str = "l2"
    epochs: int = 300
    #: sequences per minibatch (robomimic: 100)
    batch_size: int = 16
    lr: float = 1e-4
    weight_decay: float = 0.0


@dataclass
class PolicyConfig:
    """The ``policy`` group: which learning algorithm the policy stage trains (``mtrnn``: the paper's model,
    settings in ``model``; ``act`` / ``bc_rnn``: their nodes below). The CAEs and features are shared."""

    name: str = "mtrnn"
    act: ACTConfig = field(default_factory=ACTConfig)
    bc_rnn: BCRNNConfig = field(default_factory=BCRNNConfig)


def _positive_int(v) -> bool:
    return not isinstance(v, bool) and isinstance(v, int) and v > 0


def _number(v) -> bool:
    return not isinstance(v, bool) and isinstance(v, (int, float))


def validate_policy(cfg: Any, prefix: str = "policy") -> Any:
    """Range checks of a :class:`PolicyConfig` (or mapping); one-line ConfigError naming the key."""
    name = _get(cfg, "name")
    if name not in POLICY_NAMES:
        _fail(f"{prefix}.name", f"one of {list(POLICY_NAMES)}", name)
    a = _get(cfg, "act")
    for k in ("chunk_size", "hidden_dim", "nheads", "num_encoder_layers", "num_decoder_layers", "latent_dim",
              "dim_feedforward", "epochs", "batch_size"):
        if not _positive_int(_get(a, k)) and not (k == "epochs" and _get(a, k) == 0):
            _fail(f"{prefix}.act.{k}", "a positive integer", _get(a, k))
    if _get(a, "hidden_dim") % _get(a, "nheads") or _get(a, "hidden_dim") % 2:
        _fail(f"{prefix}.act.hidden_dim", f"an even multiple of policy.act.nheads ({_get(a, 'nheads')})", _get(a, "hidden_dim"))
    if not _number(_get(a, "dropout")) or not 0.0 <= _get(a, "dropout") < 1.0:
        _fail(f"{prefix}.act.dropout", "a number in [0, 1)", _get(a, "dropout"))
    for k in ("kl_weight", "ensemble_m", "weight_decay"):
        if not _number(_get(a, k)) or _get(a, k) < 0:
            _fail(f"{prefix}.act.{k}", "a number >= 0", _get(a, k))
    if _get(a, "ensemble_m") * (_get(a, "chunk_size") - 1) > 50:
        _fail(f"{prefix}.act.ensemble_m", "m * (chunk_size - 1) <= 50 (the weights exp(-m i) underflow)", _get(a, "ensemble_m"))
    if not isinstance(_get(a, "temporal_ensemble"), bool):
        _fail(f"{prefix}.act.temporal_ensemble", "true or false", _get(a, "temporal_ensemble"))
    b = _get(cfg, "bc_rnn")
    for k in ("hidden_size", "num_layers", "seq_len", "batch_size"):
        if not _positive_int(_get(b, k)):
            _fail(f"{prefix}.bc_rnn.{k}", "a positive integer", _get(b, k))
    if not (_positive_int(_get(b, "epochs")) or _get(b, "epochs") == 0):
        _fail(f"{prefix}.bc_rnn.epochs", "an integer >= 0", _get(b, "epochs"))
    if _get(b, "loss") not in BC_RNN_LOSSES:
        _fail(f"{prefix}.bc_rnn.loss", f"one of {list(BC_RNN_LOSSES)}", _get(b, "loss"))
    for node, where in ((a, "act"), (b, "bc_rnn")):
        if not _number(_get(node, "lr")) or _get(node, "lr") <= 0:
            _fail(f"{prefix}.{where}.lr", "a positive number", _get(node, "lr"))
        if not _number(_get(node, "weight_decay")) or _get(node, "weight_decay") < 0:
            _fail(f"{prefix}.{where}.weight_decay", "a number >= 0", _get(node, "weight_decay"))
    return cfg


def policy_config_from_dict(data: Any) -> PolicyConfig:
    """A validated :class:`PolicyConfig` from a checkpoint's ``config["policy"]`` (None or missing: the
    MTRNN, as every checkpoint from before the ``policy`` group)."""
    if data is None:
        return PolicyConfig()
    if isinstance(data, PolicyConfig):
        return validate_policy(data)
    return validate_policy(_from_mapping(PolicyConfig, _plain_mapping(data, "policy"), "policy"))


def _fail(key: str, expected: str, got: Any) -> None:
    raise ConfigError(f"{key}: expected {expected}, got {got!r}")


def _has(cfg: Any, name: str) -> bool:
    return name in cfg if isinstance(cfg, Mapping) else hasattr(cfg, name)


def _get(cfg: Any, name: str) -> Any:
    return cfg[name] if isinstance(cfg, Mapping) else getattr(cfg, name)


def validate(cfg: Any, prefix: str = "model") -> Any:
    """Check a :class:`ModelConfig` (or an equivalent mapping / OmegaConf node); return it unchanged.

    Raises ``ConfigError("model.feedback.motor: expected a value in [0, 1], got 1.5")`` and the like.
    """
    fb = _get(cfg, "feedback")
    for name in ("motor", "torque", "tactile", "image"):
        v = _get(fb, name)
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not 0.0 <= float(v) <= 1.0:
            _fail(f"{prefix}.feedback.{name}", "a value in [0, 1]", v)
    m = _get(cfg, "mtrnn")
    for name in ("cf_size", "cs_size"):
        v = _get(m, name)
        if isinstance(v, bool) or not isinstance(v, int) or v <= 0:
            _fail(f"{prefix}.mtrnn.{name}", "a positive integer", v)
    for name in ("tau_cf", "tau_cs"):
        v = _get(m, name)
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not float(v) >= 1.0:
            _fail(f"{prefix}.mtrnn.{name}", "a time constant >= 1", v)
    c = _get(cfg, "cae")
    for name in ("image_size", "kernel", "stride", "fc_hidden", "mid_whole", "mid_trimmed"):
        v = _get(c, name)
        if isinstance(v, bool) or not isinstance(v, int) or v <= 0:
            _fail(f"{prefix}.cae.{name}", "a positive integer", v)
    if _get(c, "stride") != 2:
        _fail(f"{prefix}.cae.stride", "2 (Table I: stride-2 convolutions)", _get(c, "stride"))
    ch = list(_get(c, "channels"))
    if not ch or any(isinstance(v, bool) or not isinstance(v, int) or v <= 0 for v in ch):
        _fail(f"{prefix}.cae.channels", "a non-empty list of positive integers", ch)
    size = _get(c, "image_size")
    if size % (2 ** len(ch)) != 0:
        _fail(f"{prefix}.cae.image_size", f"a multiple of {2 ** len(ch)} ({len(ch)} stride-2 layers)", size)
    if _get(c, "output_activation") not in CAE_OUTPUT_ACTIVATIONS:
        _fail(f"{prefix}.cae.output_activation", f"one of {CAE_OUTPUT_ACTIVATIONS}", _get(c, "output_activation"))
    if _get(c, "latent_norm") not in CAE_LATENT_NORMS:
        _fail(f"{prefix}.cae.latent_norm", f"one of {CAE_LATENT_NORMS}", _get(c, "latent_norm"))
    mods = list(_get(cfg, "modalities"))
    if not mods:
        _fail(f"{prefix}.modalities", f"a non-empty subset of {MODALITY_ORDER}", mods)
    for mod in mods:
        if mod not in MODALITY_ORDER:
            _fail(f"{prefix}.modalities", f"names from {MODALITY_ORDER}", mod)
    if len(set(mods)) != len(mods):
        _fail(f"{prefix}.modalities", "no duplicates", mods)
    if "motor" not in mods:
        _fail(f"{prefix}.modalities", "a list containing 'motor' (the action is the predicted motor angles)", mods)
    if not isinstance(_get(cfg, "attention"), bool):
        _fail(f"{prefix}.attention", "a boolean", _get(cfg, "attention"))
    v = _get(cfg, "fixed_attention")
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not 0.0 < float(v) <= 1.0:
        _fail(f"{prefix}.fixed_attention", "a number in (0, 1]", v)
    if _get(cfg, "attention") and float(v) != 1.0:
        _fail(f"{prefix}.fixed_attention", "1.0 with attention on (it is the constant A of attention: false)", v)
    kind = _get(cfg, "attention_kind") if _has(cfg, "attention_kind") else "paper"
    if kind not in ATTENTION_KINDS:
        _fail(f"{prefix}.attention_kind", f"one of {list(ATTENTION_KINDS)}", kind)
    if not _get(cfg, "attention") and kind != "paper":
        _fail(f"{prefix}.attention_kind", "'paper' with attention: false (no gate, A is the constant "
              "fixed_attention; set attention: true for a gate variant)", kind)
    if _get(cfg, "image_input") not in IMAGE_INPUTS:
        _fail(f"{prefix}.image_input", f"one of {IMAGE_INPUTS}", _get(cfg, "image_input"))
    if _get(cfg, "inference_weights") not in INFERENCE_WEIGHTS:
        _fail(f"{prefix}.inference_weights", f"one of {INFERENCE_WEIGHTS}", _get(cfg, "inference_weights"))
    v = _get(cfg, "inference_min_numel")
    if isinstance(v, bool) or not isinstance(v, int) or v < 0:
        _fail(f"{prefix}.inference_min_numel", "an integer >= 0", v)
    if _has(cfg, "exit_flag"):
        if not isinstance(_get(cfg, "exit_flag"), bool):
            _fail(f"{prefix}.exit_flag", "a boolean", _get(cfg, "exit_flag"))
        v = _get(cfg, "exit_threshold")
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not 0.0 < float(v) < 1.0:
            _fail(f"{prefix}.exit_threshold", "a probability in (0, 1)", v)
        v = _get(cfg, "exit_confirm_steps")
        if isinstance(v, bool) or not isinstance(v, int) or v < 1:
            _fail(f"{prefix}.exit_confirm_steps", "an integer >= 1", v)
        if _has(cfg, "exit_detector_time") and not isinstance(_get(cfg, "exit_detector_time"), bool):
            _fail(f"{prefix}.exit_detector_time", "a boolean", _get(cfg, "exit_detector_time"))
        if _has(cfg, "exit_deadline") and not isinstance(_get(cfg, "exit_deadline"), bool):
            _fail(f"{prefix}.exit_deadline", "a boolean", _get(cfg, "exit_deadline"))
        if _get(cfg, "exit_flag") and not any(m in IMAGE_VIEWS for m in mods):
            _fail(f"{prefix}.exit_flag", "false without an image modality (the exit detector reads the CAE features)", True)
    return cfg


def _from_mapping(cls, data: Mapping, prefix: str):
    kwargs = {}
    known = {f.name: f for f in fields(cls)}
    for k, v in data.items():
        if k not in known:
            _fail(f"{prefix}.{k}", f"one of the keys {sorted(known)}", k)
        sub = _SUB.get((cls, k))
        kwargs[k] = _from_mapping(sub, v, f"{prefix}.{k}") if sub is not None and isinstance(v, Mapping) else v
        if isinstance(kwargs[k], tuple):
            kwargs[k] = list(kwargs[k])
    return cls(**kwargs)


_SUB = {(ModelConfig, "cae"): CAEConfig, (ModelConfig, "mtrnn"): MTRNNConfig, (ModelConfig, "feedback"): FeedbackConfig,
        (PolicyConfig, "act"): ACTConfig, (PolicyConfig, "bc_rnn"): BCRNNConfig}


def model_config_from_dict(data: Any) -> ModelConfig:
    """Build a validated :class:`ModelConfig` from a plain dict / OmegaConf node / ModelConfig.

    Used to rebuild the model from a checkpoint's ``"config"`` entry.
    """
    if isinstance(data, ModelConfig):
        return validate(data)
    if is_dataclass(data):
        from dataclasses import asdict

        data = asdict(data)
    return validate(_from_mapping(ModelConfig, _plain_mapping(data, "model"), "model"))


def _plain_mapping(data: Any, where: str) -> Mapping:
    """``data`` as a plain mapping (an OmegaConf node resolved to containers); a one-line error naming
    ``where`` if it is not one."""
    try:
        from omegaconf import DictConfig, OmegaConf

        if isinstance(data, DictConfig):
            data = OmegaConf.to_container(data, resolve=True)
    except ImportError:  # pragma: no cover
        pass
    if not isinstance(data, Mapping):
        _fail(where, "a mapping", type(data).__name__)
    return data

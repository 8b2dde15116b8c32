"""The behaviour-cloning policy (paper, Fig. "proposed learning model"), composed from config.

    normalise sensors -> CAE encoders -> assemble T[t] (Eq. 5) -> MTRNN (Eqs. 2-10) -> action

The action is the predicted motor angles y_IO^Mot[t] (the prediction of the next joint angles),
de-normalised to radians with the dataset's min-max statistics -- the target angles sent to the
impedance-controlled arm.

Keys: sensors ``("observation", "joint_angle"|"joint_torque"|"tactile")`` -> ``("normalized", modality)``;
images ``("observation", "image", view)`` -> ``("observation", "feature", view)``; T[t] at
``("mtrnn", "input")``; MTRNN outputs under ``("mtrnn", ...)``; ``"action"`` float32 [7] rad.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Mapping

import torch
from tensordict.nn import TensorDictModule, TensorDictModuleBase, TensorDictSequential
from torch import nn

from egg_agent.data.normalize import SENSOR_KEYS, Normalizer
from egg_agent.policy.cae import CAE, DeployedEncoders, make_encoder_module
from egg_agent.policy.config import (
    IMAGE_VIEWS,
    ModelConfig,
    PolicyConfig,
    model_config_from_dict,
    policy_config_from_dict,
    validate,
)
from egg_agent.policy.io import IO_KEY, IO_SOURCE_KEYS, Layout, assemble_io, feedback_vector, io_layout
from egg_agent.policy.mtrnn import MTRNN, OUT_KEYS, MTRNNCell

ACTION_KEY = "action"


class EggModel(nn.Module):
    """All trainable parts: ``cae_whole`` / ``cae_trimmed`` (when those modalities are enabled) and the
    policy network: ``mtrnn`` (the :class:`~egg_agent.policy.mtrnn.MTRNN` tensordict module; the default,
    ``policy`` None or ``policy.name == "mtrnn"``) or, for another ``policy.name``, that algorithm's
    network under its name (``act``, ``bc_rnn``: :mod:`egg_agent.policy.registry`). Its ``state_dict()``
    is the checkpoint's ``"model"`` entry."""

    def __init__(self, cfg: ModelConfig, policy: PolicyConfig | None = None):
        super().__init__()
        validate(cfg)
        self.cfg = cfg
        self.layout = io_layout(cfg)
        self.caes = nn.ModuleDict(
            {IMAGE_VIEWS[m]: CAE(cfg.cae, cfg.cae.mid_whole if m == "image_whole" else cfg.cae.mid_trimmed)
             for m, _, _ in self.layout if m in IMAGE_VIEWS}
        )
        self.policy_name = "mtrnn" if policy is None else str(policy.name)
        if getattr(cfg, "exit_flag", False):  # model.exit_flag: the exit detector (egg_agent/policy/exit_flag.py)
            from egg_agent.policy.exit_flag import ExitDetector

            self.exit_detector = ExitDetector(sum(b - a for m, a, b in self.layout if m in IMAGE_VIEWS),
                                              time=bool(getattr(cfg, "exit_detector_time", False)),
                                              deadline=bool(getattr(cfg, "exit_deadline", False)))
        if self.policy_name == "mtrnn":
            self.mtrnn = MTRNN(MTRNNCell.from_config(self.layout, cfg))
        else:
            from egg_agent.policy.registry import build_policy_net

            setattr(self, self.policy_name, build_policy_net(policy, self.layout))

    @property
    def net(self) -> nn.Module:
        """The policy network (``mtrnn``, ``act`` or ``bc_rnn``)."""
        return getattr(self, self.policy_name)


def build_model(cfg: ModelConfig, policy: PolicyConfig | None = None) -> EggModel:
    return EggModel(cfg, policy)


def _normalize_terms(normalizer: Normalizer, modality: str):
    """``(mn, scale, offset)`` with ``normalize(m, x) == (x - mn) * scale + offset``, probed in float64
    through the normaliser's public API (constant dimensions: scale 0, offset mid-range)."""
    mn = normalizer.stats[modality][0].to(torch.float64)
    offset = normalizer.normalize(modality, mn)
    scale = normalizer.normalize(modality, mn + 1.0) - offset
    return mn.float(), scale.float(), offset.float()


def _denormalize_terms(normalizer: Normalizer, modality: str):
    """``(lo, scale, mn)`` with ``denormalize(m, y) == (y - lo) * scale + mn`` (probed in float64)."""
    lo = torch.full_like(normalizer.stats[modality][0], normalizer.ranges[modality][0], dtype=torch.float64)
    mn = normalizer.denormalize(modality, lo)
    scale = normalizer.denormalize(modality, lo + 1.0) - mn
    return lo.float(), scale.float(), mn.float()


class NormalizeSensors(TensorDictModuleBase):
    """Min-max normalisation of the sensor modalities (paper, "Task setting"): raw -> ("normalized", m);
    the normaliser's map evaluated as (x - min) * scale + lo (two tensor ops per modality). ``clip``: values
    outside the training range are clamped to the target interval (``data.out_of_range=clip``, so a policy
    trained that way reads its sensors at deployment as its held-out log was read; docs/design.md, "Real
    robot log format")."""

    def __init__(self, normalizer: Normalizer, modalities, clip: bool = False):
        super().__init__()
        self.normalizer = normalizer
        self.clip = bool(clip)
        self.modalities = [m for m in modalities if m in SENSOR_KEYS]
        missing = [m for m in self.modalities if m not in normalizer.stats]
        if missing:
            raise ValueError(f"normalizer: no statistics for modalities {missing}")
        self.in_keys = [SENSOR_KEYS[m] for m in self.modalities]
        self.out_keys = [IO_SOURCE_KEYS[m] for m in self.modalities]
        self._terms = {m: _normalize_terms(normalizer, m) for m in self.modalities}

    def forward(self, td):
        for m, src, dst in zip(self.modalities, self.in_keys, self.out_keys):
            x = td.get(src).to(torch.float32)
            mn, scale, offset = (v.to(x.device) for v in self._terms[m])
            y = torch.addcmul(offset, x - mn, scale)
            if self.clip:
                y = y.clamp(*self.normalizer.ranges[m])
            td.set(dst, y)
        return td


class AssembleIO(TensorDictModuleBase):
    """T[t] (Eq. 5) from the modality blocks -> ``("mtrnn", "input")`` (see :func:`assemble_io`)."""

    def __init__(self, layout: Layout):
        super().__init__()
        self.layout = layout
        self.in_keys = [IO_SOURCE_KEYS[m] for m, _, _ in layout]
        self.out_keys = [IO_KEY]

    def forward(self, td):
        td.set(IO_KEY, assemble_io(td, self.layout))
        return td


class MotorAction(nn.Module):
    """Predicted (normalised) motor angles y_IO^Mot -> radians (the inverse min-max map)."""

    def __init__(self, normalizer: Normalizer, layout: Layout):
        super().__init__()
        self.normalizer = normalizer
        (self.start, self.stop), = [(a, b) for m, a, b in layout if m == "motor"]
        self._terms = _denormalize_terms(normalizer, "motor")

    def forward(self, y_io):
        lo, scale, mn = (v.to(y_io.device) for v in self._terms)
        return torch.addcmul(mn, y_io[..., self.start:self.stop] - lo, scale)


def make_io_module(cfg: ModelConfig, normalizer: Normalizer, model: EggModel | None = None,
                   image_input: str | None = None, inference: bool = False,
                   inference_weights: str | None = None, clip: bool = False,
                   exit_source: str = "detector", exit_oracle: float | None = None) -> TensorDictSequential:
    """normalise -> (CAE encoders) -> T[t]: the part of the policy in front of the MTRNN.

    Training can run it on a [B, T] tensordict of demonstrations to get T (``("mtrnn", "input")``).
    ``image_input`` ("image" | "feature", default ``cfg.image_input``): encode
    ``("observation","image",view)`` with the model's CAEs, or read precomputed
    ``("observation","feature",view)``.

    ``inference=True`` (deployment only; the result has no trainable encoder): the views are encoded by
    one :class:`~egg_agent.policy.cae.DeployedEncoders` whose big FC weights are compressed to
    ``inference_weights`` (default ``cfg.inference_weights``, see :mod:`egg_agent.policy.fast.quant`).
    ``clip``: sensor values outside the training range are clamped to it (:class:`NormalizeSensors`).
    ``exit_source`` (``model.exit_flag`` only): where the exit flag comes from -- "detector" (the policy:
    :class:`~egg_agent.policy.exit_flag.ExitGate` on the features) or "phase" (training: the demos'
    ``expert_phase``, :class:`~egg_agent.policy.exit_flag.PhaseFlag`); ``exit_oracle`` (a diagnostic,
    ``eval.exit_oracle``): the gate counts a frame as done where the sim's mean doneness ``("info",
    "doneness")`` is >= it, in place of the detector.
    """
    image_input = cfg.image_input if image_input is None else image_input
    layout = io_layout(cfg)
    parts: list[TensorDictModuleBase] = [NormalizeSensors(normalizer, [m for m, _, _ in layout], clip=clip)]
    if image_input == "image":
        views = [IMAGE_VIEWS[m] for m, _, _ in layout if m in IMAGE_VIEWS]
        if views and model is None:
            raise ValueError("make_io_module: image_input='image' needs the model (its CAEs)")
        for v in views:  # the policy encodes frame by frame: batch-norm running statistics (latent_norm)
            model.caes[v].eval()
        if views and inference:
            mode = cfg.inference_weights if inference_weights is None else inference_weights
            parts.append(DeployedEncoders({v: model.caes[v] for v in views}, mode, int(cfg.inference_min_numel)))
        else:
            parts.extend(make_encoder_module(model.caes[v], v) for v in views)
    elif image_input != "feature":
        raise ValueError(f"image_input: expected 'image' or 'feature', got {image_input!r}")
    if getattr(cfg, "exit_flag", False):
        from egg_agent.policy.exit_flag import ExitGate, PhaseFlag

        if exit_source == "phase":
            parts.append(PhaseFlag())
        elif exit_source == "detector":
            if model is None:
                raise ValueError("make_io_module: model.exit_flag needs the model (its exit detector)")
            views = [IMAGE_VIEWS[m] for m, _, _ in layout if m in IMAGE_VIEWS]
            parts.append(ExitGate(model.exit_detector, views, cfg.exit_threshold, cfg.exit_confirm_steps, exit_oracle))
        else:
            raise ValueError(f"exit_source: expected 'detector' or 'phase', got {exit_source!r}")
    parts.append(AssembleIO(layout))
    return TensorDictSequential(*parts)


def make_policy(cfg: ModelConfig, normalizer: Normalizer, model: EggModel | None = None,
                image_input: str | None = None, inference: bool = False,
                inference_weights: str | None = None, clip: bool = False,
                exit_oracle: float | None = None) -> TensorDictSequential:
    """The full policy (a new :class:`EggModel` from ``cfg`` when ``model`` is None).

    Writes ``"action"`` (radians) and the MTRNN outputs/state keys; needs ``"is_init"`` (InitTracker)
    and the MTRNN primer on the env (``torchrl.modules.utils.get_primers_from_module(policy)``).

    ``inference=False`` (default): the training composition, every weight the model's own fp32
    parameter. ``inference=True``: the deployed policy -- fused encoders with the big FC weights
    compressed to ``inference_weights`` (default ``cfg.inference_weights``: "int8"); the MTRNN is the
    model's own (fp32, shared) and ``model`` is left unchanged. Inference only: do not train it.
    """
    model = build_model(cfg) if model is None else model
    io = make_io_module(cfg, normalizer, model, image_input, inference, inference_weights, clip, exit_oracle=exit_oracle)
    if model.policy_name != "mtrnn":  # another algorithm: its actor writes the normalised motor command
        from egg_agent.policy.act import MOTOR_KEY

        act = TensorDictModule(MotorAction(normalizer, [("motor", 0, model.net.action_dim)]), in_keys=[MOTOR_KEY],
                               out_keys=[ACTION_KEY])
        return TensorDictSequential(io, model.net.actor(), act)
    act = TensorDictModule(MotorAction(normalizer, model.layout), in_keys=[OUT_KEYS["y_io"]], out_keys=[ACTION_KEY])
    return TensorDictSequential(io, model.mtrnn, act)


def checkpoint_model_config(ckpt: Mapping):
    """The model config a checkpoint was trained with (``config["model"]``, or ``config`` itself if it has
    no "model" key); a checkpoint from before ``model.cae.latent_norm`` had no latent batch norm."""
    conf = ckpt["config"]
    if isinstance(conf, str):
        conf = json.loads(conf)
    conf = dict(conf["model"] if "model" in conf else conf)
    if isinstance(conf.get("cae"), Mapping) and "latent_norm" not in conf["cae"]:
        conf["cae"] = {**conf["cae"], "latent_norm": "none"}
    return model_config_from_dict(conf)


def checkpoint_out_of_range(ckpt: Mapping) -> str:
    """The ``data.out_of_range`` a checkpoint was trained with ("keep" where its config has none)."""
    conf = ckpt["config"]
    if isinstance(conf, str):
        conf = json.loads(conf)
    return str((conf.get("data") or {}).get("out_of_range", "keep"))


def checkpoint_policy_config(ckpt: Mapping) -> PolicyConfig | None:
    """The ``policy`` node a checkpoint was trained with (None: the MTRNN; checkpoints from before the
    ``policy`` group have none)."""
    conf = ckpt["config"]
    if isinstance(conf, str):
        conf = json.loads(conf)
    node = conf.get("policy") if isinstance(conf, Mapping) else None
    if node is None or node.get("name", "mtrnn") == "mtrnn":
        return None
    return policy_config_from_dict(node)


def with_feedback(model_cfg, overrides: Mapping[str, float] | None):
    """``model_cfg`` with some of Eq. 10's feedback rates replaced (``{"image": 0.8}``; the other
    modalities keep theirs). Unknown modality names are a one-line ValueError."""
    if not overrides:
        return model_cfg
    fb = model_cfg.feedback
    unknown = sorted(set(overrides) - {f.name for f in dataclasses.fields(fb)})
    if unknown:
        raise ValueError(f"feedback: unknown modality {unknown[0]!r} (expected motor, torque, tactile or image)")
    return dataclasses.replace(model_cfg, feedback=dataclasses.replace(fb, **{k: float(v) for k, v in overrides.items()}))


def load_policy_checkpoint(path_or_ckpt, image_input: str | None = None, map_location="cpu",
                           inference: bool = True, inference_weights: str | None = None,
                           feedback: Mapping[str, float] | None = None, out_of_range: str | None = None,
                           exit_threshold: float | None = None, exit_oracle: float | None = None):
    """``(policy, model, model_cfg, normalizer)`` from a checkpoint file or an already loaded dict.

    The policy is the deployed one (``make_policy(..., inference=True)``: big CAE FC weights compressed
    to ``inference_weights``, default ``model_cfg.inference_weights`` = "int8"; ``inference=False`` or
    ``inference_weights="fp32"`` for the uncompressed policy). ``model`` is always the checkpoint's
    fp32 model (e.g. for CAE reconstructions or further training).

    Checkpoint format (lead's contract): ``{"model": EggModel.state_dict() (or the policy's), "normalizer":
    Normalizer.state_dict(), "config": <resolved config as a dict or JSON string>, ...}``; the model
    config is ``config["model"]`` (or ``config`` itself if it has no "model" key). Files are loaded with
    ``torch.load(weights_only=True, mmap=True)`` (nothing is unpickled; tensors the policy never reads --
    the CAE decoders, optimiser state -- are never paged in) and the model is built on the meta device
    and takes the loaded tensors without copies (``load_state_dict(assign=True)``).

    ``feedback`` replaces some of the trained feedback rates (Eq. 10's alpha, see :func:`with_feedback`):
    the returned ``model_cfg`` and the MTRNN cell's ``alpha`` then carry the new rates.

    A model trained with ``data.out_of_range=clip`` clamps its sensor inputs to the training range
    (:class:`NormalizeSensors`), as its held-out data were read; ``out_of_range`` ("keep" | "clip") replaces
    the trained choice (``eval.out_of_range``). ``exit_threshold`` / ``exit_oracle`` (``model.exit_flag``
    models only; ``eval.exit_threshold`` / ``eval.exit_oracle``): the exit gate's threshold in place of the
    trained one / the privileged doneness rule in place of the detector (:func:`make_io_module`).
    """
    ckpt = path_or_ckpt
    if not isinstance(ckpt, Mapping):
        ckpt = torch.load(ckpt, map_location=map_location, weights_only=True, mmap=True)
    model_cfg = checkpoint_model_config(ckpt)
    clip = (out_of_range or checkpoint_out_of_range(ckpt)) == "clip"
    policy_cfg = checkpoint_policy_config(ckpt)
    if feedback and policy_cfg is not None:
        raise ValueError(f"feedback: the checkpoint's policy is {policy_cfg.name}; Eq. 10's feedback rates are the MTRNN's")
    if (exit_threshold is not None or exit_oracle is not None) and not model_cfg.exit_flag:
        raise ValueError("eval.exit_threshold / eval.exit_oracle: the checkpoint's model has no exit flag (model.exit_flag)")
    if exit_threshold is not None:
        model_cfg = dataclasses.replace(model_cfg, exit_threshold=float(exit_threshold))
    normalizer = Normalizer.from_state_dict(ckpt["normalizer"])
    with torch.device("meta"):
        model = build_model(model_cfg, policy_cfg)
    if policy_cfg is not None:  # small; built on the CPU so its non-persistent buffers (ACT's positions) are real
        from egg_agent.policy.registry import build_policy_net

        setattr(model, policy_cfg.name, build_policy_net(policy_cfg, model.layout))
    sd = ckpt["model"]
    if set(sd) == set(model.state_dict()):
        model.load_state_dict(sd, assign=True)
        policy = None
    else:  # a state_dict of the (training-composition) policy (it shares the model's parameters)
        policy = make_policy(model_cfg, normalizer, model, image_input, clip=clip)
        policy.load_state_dict(sd, assign=True)
    if feedback:
        model_cfg = with_feedback(model_cfg, feedback)
        cell = model.mtrnn.cell
        cell.alpha = feedback_vector(cell.layout, model_cfg.feedback).to(cell.alpha.dtype)
    model.eval()
    if inference or policy is None:
        policy = make_policy(model_cfg, normalizer, model, image_input, inference=inference,
                             inference_weights=inference_weights, clip=clip, exit_oracle=exit_oracle)
    return policy, model, model_cfg, normalizer

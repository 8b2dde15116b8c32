"""Training (``python -m egg_agent train``): CAEs, then features, then the MTRNN policy (stages from ``train.stages``).

Reads top to bottom like one of TorchRL's sota-implementations:

1. open the training data (``data.paths``: sim demo datasets and/or real robot logs, one format);
2. fit the paper's min-max normalisation on it (or take it from the checkpoint being resumed);
3. ``cae``: train one CAE per image view on MSE reconstruction (Eq. 1) with Adam; PNG grid;
4. ``features``: encode every frame once with the trained encoders (stored in the run's data cache);
5. ``mtrnn``: the policy stage. The MTRNN (``policy=mtrnn``, the default): BPTT over whole episodes
   (padding masked) or slices, Eq. 11, Adam; another ``policy`` (``act``, ``bc_rnn``): that algorithm's
   own samples and loss on the same IO vectors and targets (:meth:`Trainer.stage_policy`);
6. the next-step prediction error (feedback rates as configured) of the model and of the "hold" and
   "linear" predictors on the training data (``summary.json`` -> ``next_step_mse``), and with
   ``data.eval_dirs`` on the held-out logs too (also ``eval_mse``).

Checkpoints (``<run dir>/checkpoints/last.pt`` every ``train.checkpoint_every`` epochs -- in the CAE
stage every ``train.cae_checkpoint_every`` if set --, ``final.pt`` at the end) hold the model, the
optimiser, RNG states, the normaliser and the resolved config;
``train.resume=<run dir>`` continues from the last one and reaches the same losses as a run that was
never stopped.
"""

from __future__ import annotations

import json
import os
import random
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch
from omegaconf import DictConfig

from egg_agent import atomic
from egg_agent.config import to_container
from egg_agent.data import EggDataset, dataset_from_config
from egg_agent.data.normalize import Normalizer
from egg_agent.errors import ConfigError, DataError
from egg_agent.logs import make_logger, note, progress
from egg_agent.policy.cae import to_unit_float
from egg_agent.policy.config import IMAGE_VIEWS, model_config_from_dict, policy_config_from_dict
from egg_agent.policy.fast.bptt import fused_supported
from egg_agent.policy.io import IO_KEY, drop_modalities, io_layout, masked_modality_mse
from egg_agent.policy.loss import mtrnn_loss, mtrnn_predict
from egg_agent.policy.model import EggModel, build_model, checkpoint_model_config, make_io_module
from egg_agent.training import checkpoint as ckpt_io

SENSOR_MODALITIES = ("torque", "tactile", "motor")


# --------------------------------------------------------------------------------------------------
# factories


def seed_everything(seed: int) -> torch.Generator:
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)
    return torch.Generator().manual_seed(seed)


def make_model_config(cfg: DictConfig, ds: EggDataset):
    """The model config with the modalities the data provides (a configured modality the data lacks is
    dropped with a note; the IO layout follows)."""
    model_cfg = model_config_from_dict(cfg.model)
    present = ds.modalities
    dropped = [m for m in model_cfg.modalities if m not in present]
    if dropped:
        note(f"note: the training data has no {', '.join(dropped)}: the model is built without them")
    model_cfg.modalities = [m for m in model_cfg.modalities if m in present]
    if "motor" not in model_cfg.modalities:
        raise DataError(f"{ds.root}: the data has no joint angles (motor), which the policy predicts")
    if model_cfg.exit_flag and not ds.has_key("expert_phase"):
        raise ConfigError(f"model.exit_flag: the demos in {ds.root} have no expert_phase (sim demos of `collect` "
                          "have; real logs do not), which sets the flag in training")
    info = ds.modality_info
    for m in model_cfg.modalities:
        if m in IMAGE_VIEWS and not info[m].get("images") and info[m].get("dim") is not None:
            want = model_cfg.cae.mid_whole if m == "image_whole" else model_cfg.cae.mid_trimmed
            if info[m]["dim"] != want:
                raise DataError(f"{ds.root}: precomputed {IMAGE_VIEWS[m]} features have {info[m]['dim']} dims, "
                                f"model.cae.mid_{IMAGE_VIEWS[m]} is {want}")
    return model_cfg


def open_data(cfg: DictConfig, which: str, run_dir: Path) -> EggDataset:
    """Build/open a dataset from ``data.paths`` (``which="train"``) or ``data.eval_dirs`` ("eval"); derived
    data (CAE features, normaliser) of this run goes to the run dir, so parallel runs never share it."""
    data = cfg.data
    if which == "train" and not cfg.data.paths:
        data = cfg.data.copy()
        data.paths = [str(demo_dataset(cfg))]
    built = dataset_from_config(data, which)
    ds = EggDataset(built.root, cache_dir=run_dir / "data_cache" / which)
    for n in ds.notes:
        note(f"note: {n}")
    return ds


def demo_dataset(cfg: DictConfig) -> Path:
    """The sim demo set for ``data.paths: []``: the ``collect`` command's work for the run's ``collect`` and
    ``env`` config with ``data.demo_seed``, in ``outputs/datasets/demos-<hash>``. Collected once and shared:
    concurrent runs (a multirun) wait on a file lock, later runs reuse it, an interrupted one resumes."""
    import fcntl
    import hashlib

    from egg_agent.rollout.collect import collect_dataset

    sub = cfg.copy()
    sub.seed = int(cfg.data.demo_seed)
    key_cfg = {k: v for k, v in to_container(sub.collect).items() if k not in ("progress", "workers", "out", "frames_per_worker")}
    key = hashlib.sha1(json.dumps({"collect": key_cfg, "env": to_container(sub.env), "seed": sub.seed},
                                  sort_keys=True).encode()).hexdigest()[:12]
    out = (Path.cwd() / "outputs" / "datasets" / f"demos-{key}").resolve()
    out.parent.mkdir(parents=True, exist_ok=True)
    with open(out.parent / f".demos-{key}.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        note(f"demo set: {out} (data.paths is empty: collecting the `collect` config's demos where missing)")
        s = collect_dataset(sub, out)
        note(f"demo set: {s['episodes']} episodes, expert success rate {s['success_rate']:.0%}")
    return out


# --------------------------------------------------------------------------------------------------
# the training state, checkpointed


def cae_optimizer(params, lr: float) -> torch.optim.Adam:
    """Adam for a CAE (Eq. 1), the fused single-kernel update where torch has it: the same maths as the
    per-parameter loop, which spent 43% of a 128-px training step walking the two 8,192 x 1,000 FC
    layers' moments (docs/results.md, "CAE training speed")."""
    try:
        return torch.optim.Adam(params, lr=lr, fused=True)
    except (RuntimeError, TypeError):  # a torch or device without the fused CPU kernel
        return torch.optim.Adam(params, lr=lr)


def cae_train_step(cae, opt: torch.optim.Optimizer, frames: torch.Tensor) -> float:
    """One Adam step of Eq. 1 (MSE, mean instead of sum) on a batch of frames (uint8 or [0, 1] floats);
    returns the batch loss."""
    x = to_unit_float(frames)
    recon, _ = cae(x)
    loss = torch.nn.functional.mse_loss(recon, x)
    opt.zero_grad(set_to_none=True)
    loss.backward()
    opt.step()
    return float(loss.detach())


def cae_batches(n: int, batch_size: int) -> list[tuple[int, int]]:
    """``[(start, stop), ...]`` covering ``range(n)`` in batches of ``batch_size``; a last batch of a single
    frame is merged into the one before (the CAE's latent batch norm cannot train on one sample)."""
    bounds = [(i, min(i + batch_size, n)) for i in range(0, n, batch_size)]
    if len(bounds) > 1 and bounds[-1][1] - bounds[-1][0] == 1:
        bounds[-2:] = [(bounds[-2][0], n)]
    return bounds


class Trainer:
    def __init__(self, cfg: DictConfig, run_dir: Path, ds: EggDataset, model: EggModel, model_cfg,
                 norm: Normalizer, generator: torch.Generator, resume: dict | None):
        self.cfg, self.run_dir, self.ds, self.model, self.model_cfg = cfg, run_dir, ds, model, model_cfg
        self.norm, self.gen = norm, generator
        self.logger = make_logger(cfg.train.logger, run_dir, cfg.name)
        self.done: list[str] = list(resume["done_stages"]) if resume else []
        self.history: dict = json.loads(resume["history"]) if resume else {}
        self.epochs: dict = json.loads(resume["epochs"]) if resume else {}
        self.resume = resume
        #: the MTRNN weights of the best validation epoch so far (``train.val_fraction``), else None
        self.val_best: dict | None = dict(resume["val_best"]) if resume and resume.get("val_best") else None
        #: ``train.exit_relabel``'s rollout frames so far ({"features": [N, F], "labels": [N]}), else None
        self.exit_frames: dict | None = dict(resume["exit_frames"]) if resume and resume.get("exit_frames") else None
        #: the policy stage's name in checkpoints, histories and summaries: the algorithm's ("mtrnn", "act", ...)
        self.policy_stage = model.policy_name
        full = to_container(cfg)
        full["model"] = asdict(model_cfg)  # the model as built (modalities the data provides)
        self.config_json = json.dumps(full)

    def _resume_point(self, stage: str):
        """(first epoch, optimiser state) for ``stage`` when resuming into it, else (0, None)."""
        r = self.resume
        if r is None or r["stage"] != stage or stage in self.done:
            return 0, None
        ckpt_io.set_rng_state(r["rng"], self.gen)
        return int(r["epoch"]), r["optim"]

    def save(self, stage: str, epoch: int, optim_state: dict, final: bool = False) -> Path:
        path = self.run_dir / "checkpoints" / ("final.pt" if final else "last.pt")
        return ckpt_io.save(
            path, stage=stage, epoch=int(epoch), done_stages=list(self.done), model=self.model.state_dict(),
            optim=optim_state, rng=ckpt_io.rng_state(self.gen), normalizer=self.norm.state_dict(),
            config=self.config_json, history=json.dumps(self.history), epochs=json.dumps(self.epochs),
            **({"val_best": self.val_best} if self.val_best is not None else {}),
            **({"exit_frames": self.exit_frames} if self.exit_frames is not None else {}),
        )

    def keep_copy(self, path: Path, name: str) -> Path:
        """An atomic copy of the checkpoint ``path`` as ``checkpoints/<name>`` (``best.pt``, ``round_<k>.pt``)."""
        out = self.run_dir / "checkpoints" / name
        atomic.copy_file(path, out)
        return out

    def log(self, stage: str, epoch: int, metrics: dict) -> None:
        h = self.history.setdefault(stage, {})
        for k, v in metrics.items():
            h.setdefault(k, []).append(float(v))
            self.logger.log_scalar(f"{stage}/{k}", float(v), step=epoch)

    # -- stage: cae -------------------------------------------------------------------------------
    def image_views(self) -> list[str]:
        """Views the model uses whose images are in the data (a view with only precomputed features has
        no CAE to train)."""
        info = self.ds.modality_info
        return [IMAGE_VIEWS[m] for m in self.model_cfg.modalities if m in IMAGE_VIEWS and info[m].get("images")]

    def frames(self, view: str, datasets: list[EggDataset] | None = None) -> torch.Tensor:
        """Every frame of ``view`` in ``datasets`` (default: the training data), episodes one after another."""
        key = ("observation", "image", view)
        return torch.cat([d.load_episode(i, with_features=False).get(key).contiguous()
                          for d in (datasets or [self.ds]) for i in range(len(d))])

    def cae_epoch(self, cae, opt, X: torch.Tensor, n: int) -> float:
        """One CAE epoch (Eq. 1) on a fresh random ``n`` of the frames ``X``; the mean loss."""
        perm = torch.randperm(X.shape[0], generator=self.gen)[:n]
        total = 0.0
        for i, j in cae_batches(perm.shape[0], self.cfg.train.cae_batch_size):
            total += cae_train_step(cae, opt, X[perm[i:j]]) * (j - i)
        return total / perm.shape[0]

    def stage_cae(self) -> None:
        t = self.cfg.train
        views = self.image_views()
        if not views:
            note("note: stage cae skipped: the data has no images (the model uses precomputed features)")
            return
        frames = {v: self.frames(v) for v in views}
        per_epoch = {v: -(-X.shape[0] // t.cae_frame_stride) for v, X in frames.items()}  # 1/k of the frames
        n_epoch = min(per_epoch.values())
        if n_epoch < 2 and self.model_cfg.cae.latent_norm == "batch":
            raise ConfigError(f"train.cae_frame_stride: {t.cae_frame_stride} leaves {n_epoch} frame per CAE epoch; "
                              "the latent batch norm (model.cae.latent_norm=batch) needs at least 2")
        opts = {v: cae_optimizer(self.model.caes[v].parameters(), t.cae_lr) for v in views}
        start, optim_state = self._resume_point("cae")
        if optim_state:
            for v in views:
                opts[v].load_state_dict(optim_state[v])
        log_every = t.log_every if t.cae_log_every is None else t.cae_log_every
        checkpoint_every = t.checkpoint_every if t.cae_checkpoint_every is None else t.cae_checkpoint_every
        bar = progress(t.cae_epochs - start, "cae", t.progress)
        for epoch in range(start, t.cae_epochs):
            metrics = {}
            for v in views:  # this epoch's 1/k of the frames
                metrics[v] = self.cae_epoch(self.model.caes[v].train(), opts[v], frames[v], per_epoch[v])
            self.epochs["cae"] = epoch + 1
            if (epoch + 1) % log_every == 0 or epoch + 1 == t.cae_epochs:
                self.log("cae", epoch + 1, metrics)
            bar.update(1)
            bar.set_postfix({k: f"{x:.4f}" for k, x in metrics.items()})
            if (epoch + 1) % checkpoint_every == 0 and epoch + 1 < t.cae_epochs:
                self.save("cae", epoch + 1, {v: o.state_dict() for v, o in opts.items()})
        bar.close()
        for v in views:
            write_reconstruction_grid(self.model.caes[v], frames[v], t.grid_images, self.run_dir / f"cae_{v}.png")
        self.done.append("cae")
        self.save("features", 0, {})

    # -- stage: features --------------------------------------------------------------------------
    def stage_features(self) -> None:
        self.encode_features(self.ds)
        if "features" not in self.done:
            self.done.append("features")
            self.save("mtrnn", 0, {})

    # -- stage: mtrnn -----------------------------------------------------------------------------
    def io_sequences(self, ds: EggDataset) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Whole episodes: T [B, Tmax, D] (normalised, Eq. 5: the inputs), the targets [B, Tmax, D] (T, with
        the motor part of step t+1 the command of step t when ``train.motor_target="action"``) and the
        valid-step mask [B, Tmax]."""
        views = [IMAGE_VIEWS[m] for m in self.model_cfg.modalities if m in IMAGE_VIEWS]
        keys = [("observation", "joint_angle")]
        keys += [k for m, k in (("torque", ("observation", "joint_torque")), ("tactile", ("observation", "tactile")))
                 if m in self.model_cfg.modalities]
        keys += [("observation", "feature", v) for v in views]
        by_action = self.cfg.train.motor_target == "action" and "motor" in self.model_cfg.modalities
        if by_action and not ds.has_key("action"):
            raise DataError(f"{ds.root}: train.motor_target=action needs the 'action' of every step (the data have "
                            "none: use train.motor_target=joint_angle)")
        exit_flag = bool(self.model_cfg.exit_flag)  # model.exit_flag: the flag from the expert's phase
        if exit_flag and not ds.has_key("expert_phase"):
            raise DataError(f"{ds.root}: model.exit_flag needs the expert's phase of every step (expert_phase)")
        td, mask = ds.padded_episodes(keys=keys + (["action"] if by_action else []) + (["expert_phase"] if exit_flag else []))
        # data.out_of_range=clip: sensor values outside the training range (the demos' min-max) are clamped
        # to it, as the deployed policy reads them: DAgger rounds hold the policy's own states, with torque
        # and touch up to ~80x the demos' range (the blade pressed into the wall), whose tanh outputs
        # (Eq. 9) cannot reach them and whose errors would swamp Eq. 11
        io = make_io_module(self.model_cfg, self.norm, self.model, image_input="feature",
                            clip=str(self.cfg.data.out_of_range) == "clip", exit_source="phase")
        with torch.no_grad():
            T = io(td.clone()).get(IO_KEY).contiguous()
            target = T
            if by_action:
                cmd = td.clone().set(("observation", "joint_angle"), td.get("action"))
                (_, a, b), = [m for m in io_layout(self.model_cfg) if m[0] == "motor"]
                target = T.clone()
                target[:, 1:, a:b] = io(cmd).get(IO_KEY)[:, :-1, a:b]
        return T, target, mask

    def demo_sequences(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The demos' ``io_sequences``, each extended by ``train.end_hold_steps`` held last steps."""
        return hold_end(*self.io_sequences(self.ds), int(self.cfg.train.end_hold_steps))

    def stage_mtrnn(self) -> None:
        t = self.cfg.train
        if self.image_views() and "features" not in self.done:
            raise ConfigError("train.stages: the mtrnn stage needs image features: add 'features' (and 'cae')")
        if self.policy_stage != "mtrnn":
            return self.stage_policy()
        if self.model_cfg.exit_flag and "exit_relabel" not in self.history:
            self.fit_exit_detector()
        T, target, mask = self.demo_sequences()
        opt = torch.optim.Adam(self.model.mtrnn.parameters(), lr=t.lr, weight_decay=float(t.weight_decay))
        start, optim_state = self._resume_point("mtrnn")
        if optim_state:
            opt.load_state_dict(optim_state["mtrnn"])
        val = None
        if float(t.val_fraction) > 0:
            val = validation_window(mask, float(t.val_fraction))
            mask = mask & ~val
            note(f"validation: the last {t.val_fraction:g} of every training episode ({int(val.sum())} of "
                 f"{int(val.sum() + mask.sum())} steps) is left out of training; early stopping on its next-step error")
        self.fit_mtrnn("mtrnn", T, target, mask, opt, start, t.mtrnn_epochs, val=(T, target, val) if val is not None else None,
                       step_weights=self.phase_step_weights())
        if val is not None:  # early stopping: the weights of the best validation epoch
            self.model.mtrnn.load_state_dict({k[len("mtrnn."):]: v for k, v in self.val_best.items()})
            b = self.history["validation_best"]
            note(f"validation: the MTRNN takes epoch {b['epoch'][-1]:.0f}'s weights (validation error "
                 f"{b['total'][-1]:.5f}; last epoch {self.history['validation']['total'][-1]:.5f})")
        self.done.append("mtrnn")

    def fit_mtrnn(self, stage: str, T, target, mask, opt, start: int, epochs: int, offset: int = 0,
                  val=None, step_weights: torch.Tensor | None = None) -> None:
        """BPTT epochs ``start..epochs`` of Eq. 11 on the padded sequences (inputs ``T``, ``target``, ``mask``),
        logged and checkpointed as ``stage`` (``offset``: epochs done before, for the log's step axis).
        ``val``: ``(T, target, window)`` of ``train.val_fraction`` (the window's steps are not in ``mask``):
        its next-step error every ``train.val_every`` epochs, the best weights kept in :attr:`val_best`.
        ``step_weights``: per-step weights [B, L] of the predictions (:meth:`phase_step_weights`)."""
        t, d = self.cfg.train, self.cfg.data
        D = T.shape[-1]
        impl = "fast" if t.fused else "plain"
        if t.fused and not fused_supported(self.model.mtrnn.cell):
            note(f"note: train.fused: the fused BPTT kernels implement Eq. 4's gate only; "
                 f"model.attention_kind={self.model_cfg.attention_kind} trains on the readable cell (plain BPTT)")
        drop = {str(k): float(v) for k, v in (t.modality_dropout or {}).items() if float(v) > 0}
        layout = io_layout(self.model_cfg)
        batch = min(int(d.batch_episodes), T.shape[0]) if d.slice_len == 0 else int(d.batch_episodes)
        bar = progress(epochs - start, stage, t.progress)
        self.model.mtrnn.train()
        both_seq = torch.cat([T, target], -1)  # inputs and targets sliced together into minibatches
        if step_weights is not None:  # ... and the step weights, as one more column
            both_seq = torch.cat([both_seq, step_weights.to(both_seq.dtype).unsqueeze(-1)], -1)
        weights = self.loss_weights()
        sigma = self.input_noise()
        for epoch in range(start, epochs):
            sums, n = {}, 0
            for both, mb in self.batches(both_seq, mask, batch):
                xb, tb = both[..., :D], both[..., D:2 * D]
                wb = both[..., 2 * D] if step_weights is not None else None
                if sigma is not None:  # inputs only: the targets stay clean
                    xb = xb + sigma * torch.randn(xb.shape, generator=self.gen)
                if drop:  # masked-modality training: whole modalities of a sequence's inputs dropped
                    xb, _ = drop_modalities(xb, layout, drop, self.gen)
                loss, per = mtrnn_loss(self.model.mtrnn, tb, mb, impl=impl, inputs=xb, weights=weights, step_weights=wb)
                opt.zero_grad(set_to_none=True)
                loss.backward()
                if t.grad_clip > 0:
                    torch.nn.utils.clip_grad_norm_(self.model.mtrnn.parameters(), t.grad_clip)
                opt.step()
                w = int(mb.sum())
                for k, v in per.items():
                    sums[k] = sums.get(k, 0.0) + float(v) * w
                n += w
            metrics = {k: v / max(n, 1) for k, v in sums.items()}
            if not np.isfinite(metrics["total"]):
                raise DataError(f"{stage}: the loss became non-finite at epoch {epoch + 1} (lower train.lr?)")
            self.epochs[stage] = epoch + 1
            if (epoch + 1) % t.log_every == 0 or epoch + 1 == epochs:
                self.log(stage, offset + epoch + 1, metrics)
            bar.update(1)
            bar.set_postfix(loss=f"{metrics['total']:.5f}")
            if val is not None and ((epoch + 1) % t.val_every == 0 or epoch + 1 == epochs):
                self.validate(epoch + 1, *val)  # before the checkpoint: a resumed run starts after this epoch
                self.model.mtrnn.train()
            if (epoch + 1) % t.checkpoint_every == 0 and epoch + 1 < epochs:
                self.save(stage, epoch + 1, {"mtrnn": opt.state_dict()})
            if self.selects(stage) and ((offset + epoch + 1) % t.select.every == 0 or epoch + 1 == epochs):
                self.select_checkpoint(stage, epoch + 1, opt)
                self.model.mtrnn.train()
        bar.close()

    # -- early stopping on a validation window (train.val_fraction) ---------------------------------
    @torch.no_grad()
    def validate(self, epoch: int, T, target, window) -> None:
        """The next-step error on the validation ``window`` (the model run over whole episodes from their
        start, clean inputs, eval mode; scored on the steps t+1 in the window): the curve goes to the
        history (``validation``), the best epoch's MTRNN weights to :attr:`val_best` (saved with every
        checkpoint, so a resumed run keeps them)."""
        self.model.mtrnn.eval()
        y = mtrnn_predict(self.model.mtrnn, T, impl="fast" if self.cfg.train.fused else "plain")
        per = masked_modality_mse(y[:, :-1], target[:, 1:], window[:, 1:], io_layout(self.model_cfg))
        if "validation_hold" not in self.history:  # the "hold" predictor on the same steps, for reference
            hold = masked_modality_mse(T[:, :-1], target[:, 1:], window[:, 1:], io_layout(self.model_cfg))
            self.history["validation_hold"] = {k: [float(v)] for k, v in hold.items()}
        curve = self.history.setdefault("validation", {})
        for k, v in (("epoch", float(epoch)), *((k, float(v)) for k, v in per.items())):
            curve.setdefault(k, []).append(v)
        best = self.history.setdefault("validation_best", {})
        if not best or curve["total"][-1] < best["total"][-1]:
            for k in curve:
                best[k] = [curve[k][-1]]
            self.val_best = {f"mtrnn.{k}": v.detach().clone() for k, v in self.model.mtrnn.state_dict().items()}

    def input_noise(self) -> torch.Tensor | float | None:
        """The std of the training input noise: ``train.input_noise`` (a number), or with
        ``train.input_noise_by_modality`` a per-IO-dimension vector [D]; None where it is all 0 (off)."""
        t = self.cfg.train
        by = dict(t.input_noise_by_modality or {})
        if not by:
            return float(t.input_noise) if t.input_noise > 0 else None
        vec = torch.full((io_layout(self.model_cfg)[-1][2],), float(t.input_noise))
        for m, a, b in io_layout(self.model_cfg):
            vec[a:b] = float(by.get(m, by.get("image", t.input_noise) if m.startswith("image_") else t.input_noise))
        return vec if bool((vec > 0).any()) else None

    # -- the policy stage of another algorithm (policy=act | bc_rnn) --------------------------------
    def stage_policy(self) -> None:
        """The policy stage of ``policy.name`` (:mod:`egg_agent.policy.registry`): its samples from the same
        IO vectors T[t] and targets as the MTRNN's (``io_sequences``), its loss, AdamW with ``policy.<name>``'s
        ``lr`` / ``weight_decay``, ``policy.<name>.epochs`` epochs; ``train.input_noise``, ``grad_clip``,
        checkpoints, logging and ``train.select`` as for the MTRNN."""
        name = self.policy_stage
        pc = self.cfg.policy[name]
        if self.model_cfg.exit_flag and "exit_relabel" not in self.history:  # the flag is in T[t] for any policy
            self.fit_exit_detector()
        T, target, mask = self.demo_sequences()
        net = self.model.net
        data = net.training_data(T, target, mask)
        opt = torch.optim.AdamW(net.parameters(), lr=float(pc.lr), weight_decay=float(pc.weight_decay))
        start, optim_state = self._resume_point(name)
        if optim_state:
            opt.load_state_dict(optim_state[name])
        self.fit_policy(name, data, opt, start, int(pc.epochs), int(pc.batch_size))
        self.done.append(name)

    def fit_policy(self, stage: str, data: dict, opt, start: int, epochs: int, batch_size: int) -> None:
        """Epochs ``start..epochs`` of the policy network's own loss on ``data`` (its ``training_data``)."""
        t = self.cfg.train
        net = self.model.net
        loss_fn = net.make_loss()
        bar = progress(epochs - start, stage, t.progress)
        for epoch in range(start, epochs):
            net.train()
            metrics = policy_epoch(net, loss_fn, data, opt, batch_size, self.gen, float(t.input_noise), float(t.grad_clip))
            if not np.isfinite(metrics["total"]):
                raise DataError(f"{stage}: the loss became non-finite at epoch {epoch + 1} (lower policy.{stage}.lr?)")
            self.epochs[stage] = epoch + 1
            if (epoch + 1) % t.log_every == 0 or epoch + 1 == epochs:
                self.log(stage, epoch + 1, metrics)
            bar.update(1)
            bar.set_postfix(loss=f"{metrics['total']:.5f}")
            if (epoch + 1) % t.checkpoint_every == 0 and epoch + 1 < epochs:  # dagger's optimiser: under "mtrnn"
                self.save(stage, epoch + 1, {"mtrnn" if stage == "dagger" else stage: opt.state_dict()})
            if self.selects(stage) and ((epoch + 1) % t.select.every == 0 or epoch + 1 == epochs):
                self.select_checkpoint(stage, epoch + 1, opt)
        bar.close()

    # -- rollout-based checkpoint selection ---------------------------------------------------------
    def selects(self, stage: str) -> bool:
        """Whether ``train.select`` checks the policy in ``stage`` ("dagger", or the policy stage: "policy" in
        ``train.select.stages``)."""
        sel = self.cfg.train.select
        return bool(sel.every) and ("dagger" if stage == "dagger" else "policy") in sel.stages

    def selection_epoch(self) -> float:
        """The epoch axis of ``train.select``'s curve: the policy stage's epochs + the DAgger stage's."""
        return float(self.epochs.get(self.policy_stage, 0) + self.epochs.get("dagger", 0))

    def selected_now(self) -> bool:
        """Whether ``train.select`` has already checked the current weights (its curve ends at this epoch)."""
        epochs = self.history.get("selection", {}).get("epoch", [])
        return bool(epochs) and epochs[-1] == self.selection_epoch()

    def select_checkpoint(self, stage: str, epoch: int, opt) -> None:
        """``train.select``: the current policy closed loop on the validation seeds; the best so far is
        ``checkpoints/best.pt``. The curve (success and egg-state means per check) goes to the history."""
        from egg_agent.policy.registry import state_sizes_of
        from egg_agent.rollout.episodes import VALIDATION_BASE, make_schedule
        from egg_agent.rollout.evaluate import EGG_STATE_FIELDS, egg_state_means, env_config_for, run_episodes

        sel = self.cfg.train.select
        optim_state = {"mtrnn" if stage == "dagger" else stage: opt.state_dict()}
        path = self.save(stage, epoch, optim_state)
        sizes = state_sizes_of(self.model)
        schedule = make_schedule(list(self.cfg.collect.ingredients), [float(h) for h in self.cfg.collect.heats],
                                 int(sel.trials), seed=int(self.cfg.seed), base=VALIDATION_BASE, mode="policy")
        acc = run_episodes(schedule, env_config_for(self.cfg, self.model_cfg),
                           dict(ckpt_path=str(path), kind="model", threads=1), int(sel.workers), 64, sizes,
                           to_container(self.cfg.eval.safety))
        outs = [acc.outcome[s.index] for s in schedule]
        rate = sum(bool(o["success"]) for o in outs) / len(outs)
        egg = egg_state_means(outs)
        bad = sum(o["raw"] + o["burnt"] + o["pushed_out"] for o in outs) / len(outs)
        curve = self.history.setdefault("selection", {})
        for k, v in (("epoch", self.selection_epoch()),
                     ("success_rate", rate), ("bad_particles", bad),
                     *((f"egg_{k}", float(egg[k])) for k in EGG_STATE_FIELDS)):
            curve.setdefault(k, []).append(v)
        best = self.history.setdefault("selection_best", {})
        better = not best or (rate, -bad) > (best["success_rate"][-1], -best["bad_particles"][-1])
        if better:
            for k in ("epoch", "success_rate", "bad_particles"):
                best[k] = [curve[k][-1]]
        # saved again with this check in its history: a run resumed from here keeps the check and the best
        path = self.save(stage, epoch, optim_state)
        if better:
            self.keep_copy(path, "best.pt")
        note(f"select: {stage} epoch {epoch}: validation success {rate:.0%} (bad particles {bad:.1f}); "
             f"best {best['success_rate'][-1]:.0%} at epoch {best['epoch'][-1]:.0f}")

    def demo_exit_data(self):
        """The demos' padded CAE features (``("observation", "feature", view)`` [B, L, F_view]), their mask
        [B, L], the expert's phases [B, L] and the exit detector's ``(label, use)``
        (:func:`~egg_agent.policy.exit_flag.detector_labels`), read once."""
        from egg_agent.policy.exit_flag import detector_labels

        keys = [("observation", "feature", v) for v in self.image_views()]
        td, mask = self.ds.padded_episodes(keys=["expert_phase"] + keys)
        phases = td.get("expert_phase")
        label, use = detector_labels(phases, mask, int(self.cfg.train.exit_lead_steps))
        return td.select(*keys), mask, phases, label, use

    def demo_exit_frames(self, data=None) -> tuple[torch.Tensor, torch.Tensor]:
        """The exit detector's demo frames: its inputs [N, F (+1)] (the CAE features, with
        ``model.exit_detector_time`` the step) of the frames before each way home and their labels [N] (from
        :meth:`demo_exit_data`, or ``data`` already read)."""
        from egg_agent.policy.exit_flag import detector_inputs

        feats, _, _, label, use = self.demo_exit_data() if data is None else data
        f = torch.cat([feats.get(("observation", "feature", v)).to(torch.float32) for v in self.image_views()], -1)
        steps = torch.arange(f.shape[1]).expand(f.shape[:2])
        return detector_inputs(f, steps, bool(self.model_cfg.exit_detector_time))[use], label[use]

    def exit_relabel_rounds_done(self) -> int:
        """How many ``train.exit_relabel`` rounds this run has done (its history's entries)."""
        return len(self.history.get("exit_relabel", {}).get("episodes", []))

    def relabel_exit_detector(self) -> dict:
        """``train.exit_relabel``, one round: the trained policy closed loop on validation seeds (scene
        measures on; round r runs trials ``100 + r * trials ..``); its frames before its flag is set, labelled
        done by the sim (``rule``: mean doneness >= ``doneness``, or no raw particle in the pan), join the
        demos' and the earlier rounds' (kept in the checkpoints as ``exit_frames``: DAgger's aggregation) and
        the detector is refitted. The rollouts' outcome and the refit are appended to the history
        (``exit_relabel``, one entry per round); the checkpoints that follow hold the refitted detector. Runs after the stages:
        ``train.resume=<a finished run> train.exit_relabel.trials=N`` applies it to a trained policy without
        retraining anything, and a run resumed with more ``rounds`` goes on from its last round."""
        from egg_agent.policy.exit_flag import fit_exit_detector, rollout_exit_frames
        from egg_agent.policy.registry import state_sizes_of
        from egg_agent.rollout.episodes import VALIDATION_BASE, make_schedule
        from egg_agent.rollout.evaluate import env_config_for, episode_arrays, run_episodes

        r = self.cfg.train.exit_relabel
        rnd = self.exit_relabel_rounds_done()
        path = self.save("done", 0, {})
        schedule = make_schedule(list(self.cfg.collect.ingredients), [float(h) for h in self.cfg.collect.heats],
                                 int(r.trials), seed=int(self.cfg.seed), base=VALIDATION_BASE, mode="policy",
                                 first_trial=100 + rnd * int(r.trials))
        rule = f"mean doneness >= {float(r.doneness):g}" if r.rule == "doneness" else "no raw particle in the pan"
        note(f"exit relabel: round {rnd + 1}: {len(schedule)} closed-loop episodes on validation seeds "
             f"({schedule[0].seed}..{schedule[-1].seed}), frames labelled by {rule}")
        acc = run_episodes(schedule, env_config_for(self.cfg, self.model_cfg),
                           dict(ckpt_path=str(path), kind="model", threads=1), int(r.workers), 64,
                           state_sizes_of(self.model), to_container(self.cfg.eval.safety), scene_measures=True)
        frames = [rollout_exit_frames(episode_arrays(acc, s.index), self.image_views(), str(r.rule), float(r.doneness),
                                      bool(self.model_cfg.exit_detector_time)) for s in schedule]
        roll_f, roll_y = torch.cat([f for f, _ in frames]), torch.cat([y for _, y in frames])
        if self.exit_frames is not None:  # the earlier rounds' frames
            self.exit_frames = {"features": torch.cat([self.exit_frames["features"], roll_f]),
                                "labels": torch.cat([self.exit_frames["labels"], roll_y])}
        else:
            self.exit_frames = {"features": roll_f, "labels": roll_y}
        demo_f, demo_y = self.demo_exit_frames()
        fit = fit_exit_detector(self.model.exit_detector, torch.cat([demo_f, self.exit_frames["features"]]),
                                torch.cat([demo_y, self.exit_frames["labels"]]))
        outs = [acc.outcome[s.index] for s in schedule]
        stats = {"round": rnd + 1, "episodes": len(schedule),
                 "success_rate": sum(bool(o["success"]) for o in outs) / len(outs),
                 "home": sum(o["end"] == "home" for o in outs), "rollout_frames": int(roll_y.numel()),
                 "rollout_positives": int(roll_y.sum()), **{f"refit_{k}": v for k, v in fit.items()}}
        hist = self.history.setdefault("exit_relabel", {})
        for key, v in stats.items():
            hist.setdefault(key, []).append(v)
        self.save("done", 0, {})  # a run stopped after this round resumes at the next
        note(f"exit relabel: round {rnd + 1}: the policy succeeded {stats['success_rate']:.0%} before it "
             f"({stats['home']} home); {stats['rollout_positives']} of {stats['rollout_frames']} of its frames "
             f"done; detector refitted on {fit['frames']} frames (training accuracy {fit['train_accuracy']:.3f})")
        return stats

    def fit_exit_detector(self) -> dict:
        """``model.exit_flag``: fit the exit detector on the demos' CAE features (the frames before each way
        home; positive its last ``train.exit_lead_steps``: :func:`~egg_agent.policy.exit_flag.detector_labels`)
        and record the fit, and per demo the step the fitted gate would set the flag at against the step the
        expert went home at, in the history (``exit_detector``); with ``model.exit_deadline`` the deadline, the
        latest step at which a demo began its way home (``deadline_step``). Deterministic, so a resumed run refits
        the same."""
        from egg_agent.policy.exit_flag import (
            COUNT_KEY,
            FLAG_KEY,
            STEP_KEY,
            ExitGate,
            fit_exit_detector,
            phase_flag,
        )

        data = self.demo_exit_data()
        feats, mask, phases, _, _ = data
        try:
            fit = fit_exit_detector(self.model.exit_detector, *self.demo_exit_frames(data))
        except ValueError as err:
            raise DataError(f"{self.ds.root}: {err} (model.exit_flag: the demos must go home)") from None
        home = phase_flag(phases)[..., 0].bool() & mask
        home_at = torch.where(home.any(1), home.float().argmax(1), torch.full((mask.shape[0],), -1))
        if self.model.exit_detector.deadline is not None:  # model.exit_deadline: the demos' latest way home
            fit["deadline_step"] = int(home_at.max())
            self.model.exit_detector.deadline.fill_(float(fit["deadline_step"]))
        # per demo: where the deployed gate (threshold, confirmation, latch) sets the flag on the demo's own frames
        gate = ExitGate(self.model.exit_detector, self.image_views(), float(self.model_cfg.exit_threshold),
                        int(self.model_cfg.exit_confirm_steps))
        flags, state = [], {}
        with torch.no_grad():
            for t in range(mask.shape[1]):
                step = feats[:, t].clone().set("is_init", torch.full((mask.shape[0], 1), t == 0))
                for key, v in state.items():
                    step.set(key, v)
                gate(step)
                state = {key: step.get(("next", *key)) for key in (COUNT_KEY, STEP_KEY) if ("next", *key) in step.keys(True)}
                flags.append(step.get(FLAG_KEY)[:, 0].bool())
        on = torch.stack(flags, 1) & mask
        set_at = torch.where(on.any(1), on.float().argmax(1), torch.full((mask.shape[0],), -1))
        both = (set_at >= 0) & (home_at >= 0)
        fit.update({"demos": int(mask.shape[0]), "demos_flag_set": int((set_at >= 0).sum()),
                    "lead_steps": int(self.cfg.train.exit_lead_steps),
                    "flag_minus_home_step_mean": round(float((set_at - home_at)[both].float().mean()), 2) if both.any() else None,
                    "flag_before_home_minus_lead": int(((home_at - set_at) > int(self.cfg.train.exit_lead_steps))[both].sum())})
        self.history["exit_detector"] = {k: [v] for k, v in fit.items() if v is not None}  # {metric: [floats]}
        note(f"exit detector: {fit['positives']} of {fit['frames']} frames positive, training accuracy "
             f"{fit['train_accuracy']:.3f}; on the demos' own frames the flag is set in {fit['demos_flag_set']} of "
             f"{fit['demos']}, {fit['flag_minus_home_step_mean']} steps from the expert's way home on average"
             + (f"; deadline at step {fit['deadline_step']}" if "deadline_step" in fit else ""))
        return fit

    def phase_step_weights(self) -> torch.Tensor | None:
        """``train.phase_weights`` as per-step weights [B, L] of the demos' padded sequences (the expert's
        phase at each step; the held steps of ``train.end_hold_steps`` take their episode's last step's); None
        where none is set."""
        w = {str(k): float(v) for k, v in (self.cfg.train.phase_weights or {}).items()}
        if not w:
            return None
        from envs.expert import PHASES

        if not self.ds.has_key("expert_phase"):
            raise ConfigError(f"train.phase_weights: the demos in {self.ds.root} have no expert_phase (sim demos "
                              "of `collect` have; real logs do not)")
        td, mask = self.ds.padded_episodes(keys=["expert_phase"])
        table = torch.tensor([w.get(name, 1.0) for name in PHASES])
        steps = (table[td.get("expert_phase").clamp(0, len(PHASES) - 1)] * mask).unsqueeze(-1)
        return hold_end(steps, steps, mask, int(self.cfg.train.end_hold_steps))[0][..., 0]  # as demo_sequences

    def loss_weights(self) -> torch.Tensor | None:
        """``train.loss_weights`` as a per-IO-dimension vector [D] (None: none set, Eq. 11 as written)."""
        w = dict(self.cfg.train.loss_weights or {})
        if not w:
            return None
        layout = io_layout(self.model_cfg)
        vec = torch.ones(layout[-1][2])
        for m, a, b in layout:
            vec[a:b] = float(w.get(m, w.get("image", 1.0) if m.startswith("image_") else 1.0))
        return vec

    # -- stage: dagger ----------------------------------------------------------------------------
    def stage_dagger(self) -> None:
        """``train.dagger``: rounds of rollouts of the current policy relabelled by the scripted expert
        (:mod:`egg_agent.rollout.dagger`), each followed by ``dagger.epochs`` epochs of the policy (the MTRNN,
        or the ``policy`` group's other algorithm with its own loss) on the demos + every round so far (the
        aggregate; the optimiser and the normaliser carry on). Round r's data is
        ``<run dir>/dagger/round_<r>``; a resumed run reuses the rounds already on disk."""
        from egg_agent.policy.registry import state_sizes_of
        from egg_agent.rollout.dagger import dagger_rollouts
        from egg_agent.rollout.evaluate import env_config_for

        t, dg = self.cfg.train, self.cfg.train.dagger
        if int(dg.rounds) == 0:
            note("note: stage dagger skipped: train.dagger.rounds is 0")
            return
        mtrnn = self.policy_stage == "mtrnn"
        if self.policy_stage not in self.done:
            raise ConfigError("train.stages: the dagger stage needs a trained " + ("MTRNN" if mtrnn else "policy")
                              + ": add 'mtrnn' before it")
        if any(e.get("source") != "sim" for e in self.ds.episodes):
            raise ConfigError("train.dagger: DAgger needs the sim's expert; the training data are not sim demos")
        env_cfg = env_config_for(self.cfg, self.model_cfg)
        sizes = state_sizes_of(self.model)
        demos = self.demo_sequences()
        rounds, round_sets, history = [], [], self.history.setdefault("dagger_rounds", {})
        if mtrnn:
            opt = torch.optim.Adam(self.model.mtrnn.parameters(), lr=t.lr, weight_decay=float(t.weight_decay))
        else:
            pc = self.cfg.policy[self.policy_stage]
            opt = torch.optim.AdamW(self.model.net.parameters(), lr=float(pc.lr), weight_decay=float(pc.weight_decay))
        epoch, optim_state = self._resume_point("dagger")
        start_round, epoch0 = divmod(epoch, int(dg.epochs))
        if optim_state:
            opt.load_state_dict(optim_state["mtrnn"])
        if self.selects("dagger") and epoch == 0 and not self.selected_now():
            # round 0's policy (the policy stage's) is a candidate too: a run resumed from a policy-stage
            # checkpoint (round_0.pt) has not checked it, and DAgger rounds can make the policy worse
            self.select_checkpoint("dagger", 0, opt)
        for k in range(int(dg.rounds)):
            beta = float(dg.beta[min(k, len(dg.beta) - 1)])
            folder = self.run_dir / "dagger" / f"round_{k}"
            if k >= start_round:  # the rollouts of this round (resumable: episodes on disk are kept)
                policy_ckpt = self.save("dagger", k * int(dg.epochs) + (epoch0 if k == start_round else 0),
                                        {"mtrnn": opt.state_dict()})
                if k > start_round or epoch0 == 0:  # the policy that rolls out round k, for the ladder's rows
                    self.keep_copy(policy_ckpt, f"round_{k}.pt")
                summ = dagger_rollouts(str(policy_ckpt), folder, ingredients=list(self.cfg.collect.ingredients),
                                       heats=[float(h) for h in self.cfg.collect.heats], trials=int(dg.trials),
                                       seed_set=100 * int(self.cfg.seed) + k, beta=beta, env_cfg=env_cfg,
                                       expert_cfg=to_container(self.cfg.collect.expert),
                                       safety=to_container(self.cfg.eval.safety), state_sizes=sizes,
                                       workers=int(dg.workers), image_size=int(env_cfg.get("image_size", 128)),
                                       exit_from=str(dg.exit_from))
                for key, value in (("beta", beta), ("rollout_success", float(summ["success_rate"]))):
                    h = history.setdefault(key, [])
                    h[k:] = [value]
            ds = EggDataset(folder, cache_dir=self.run_dir / "data_cache" / f"dagger_{k}")
            round_sets.append(ds)
            if k >= start_round and int(dg.cae_epochs) > 0 and self.image_views():
                # the CAEs learn the frames of the states the policy reaches, then every feature is re-encoded
                self.refresh_caes([self.ds, *round_sets], int(dg.cae_epochs), k)
                self.encode_features(self.ds)
                if self.model_cfg.exit_flag:  # the detector reads the features: refit it on the new ones
                    self.fit_exit_detector()
                demos = self.demo_sequences()
                for d_ in round_sets[:-1]:
                    self.encode_features(d_)
                rounds = [self.io_sequences(d_) for d_ in round_sets[:-1]]
            self.encode_features(ds)
            rounds.append(self.io_sequences(ds))
            if k < start_round:
                continue
            T, target, mask = cat_padded([demos, *rounds])
            first = epoch0 if k == start_round else 0
            torch.set_num_threads(int(t.threads))
            if mtrnn:
                self.fit_mtrnn("dagger", T, target, mask, opt, k * int(dg.epochs) + first, (k + 1) * int(dg.epochs))
            else:
                self.fit_policy("dagger", self.model.net.training_data(T, target, mask), opt,
                                k * int(dg.epochs) + first, (k + 1) * int(dg.epochs), int(pc.batch_size))
        self.done.append("dagger")

    def refresh_caes(self, datasets: list[EggDataset], epochs: int, round_k: int) -> None:
        """``train.dagger.cae_epochs``: ``epochs`` more epochs of Eq. 1 for every view's CAE on the frames of
        ``datasets`` (the demos and the DAgger rounds so far: the frames of the states the policy reaches,
        which the demos' frames do not show), each epoch on a fresh 1/``train.cae_frame_stride`` of them, with
        a fresh (fused) Adam at ``train.cae_lr``; the losses go to the history as ``dagger_cae_<round>`` and
        the last epoch's to ``summary.json`` → ``dagger.cae_loss[round]``. The caller re-encodes the features."""
        t = self.cfg.train
        default_threads = torch.get_num_threads()
        torch.set_num_threads(int(t.cae_threads) or (os.cpu_count() or default_threads))
        try:
            for v in self.image_views():
                X = self.frames(v, datasets)
                cae = self.model.caes[v].train()
                opt = cae_optimizer(cae.parameters(), t.cae_lr)
                for epoch in range(epochs):
                    loss = self.cae_epoch(cae, opt, X, -(-X.shape[0] // t.cae_frame_stride))
                    self.log(f"dagger_cae_{round_k}", epoch + 1, {v: loss})
                cae.eval()
                last = self.history.setdefault("dagger_rounds", {}).setdefault("cae_loss", [])
                last[round_k:] = [{**(last[round_k] if round_k < len(last) else {}), v: loss}]
        finally:
            torch.set_num_threads(default_threads)

    def batches(self, T: torch.Tensor, mask: torch.Tensor, batch: int):
        """Minibatches of one epoch: whole episodes (``data.slice_len == 0``), or random slices of
        ``data.slice_len`` steps (as many as cover the data once); the order comes from the run's generator."""
        L = int(self.cfg.data.slice_len)
        B = T.shape[0]
        if L == 0:
            perm = torch.randperm(B, generator=self.gen) if batch < B else torch.arange(B)
            for i in range(0, B, batch):
                idx = perm[i:i + batch]
                yield T[idx], mask[idx]
            return
        lengths = mask.sum(1)
        n_slices = max(1, int(lengths.sum()) // L)
        ep = torch.multinomial(lengths.float(), n_slices, replacement=True, generator=self.gen)
        starts = (torch.rand(n_slices, generator=self.gen) * (lengths[ep] - 1).clamp_min(1)).long()
        for i in range(0, n_slices, batch):
            e, s = ep[i:i + batch], starts[i:i + batch]
            idx = (s[:, None] + torch.arange(L)[None]).clamp_max(T.shape[1] - 1)
            xb = T[e[:, None], idx]
            mb = mask[e[:, None], idx] & (s[:, None] + torch.arange(L)[None] < T.shape[1])
            yield xb, mb

    # -- next-step error of the model and of two trivial predictors --------------------------------
    @torch.no_grad()
    def next_step_mse(self, ds: EggDataset) -> dict:
        """Eq. 11's next-step error on ``ds`` (normalised units, clean inputs, eval mode), for the model and
        for two predictors that know nothing: "hold" (T[t+1] = T[t], no motion) and "linear" (T[t+1] =
        2 T[t] - T[t-1], the last step repeated; hold at t = 0). All three are scored against the same
        targets on the same steps, so a model that does not beat them has learnt no more than continuity.
        Returns ``{"model" | "hold" | "linear": {"total", "motor", "torque", "tactile", "image"}}`` (None for a
        modality the model does not use)."""
        T, target, mask = self.io_sequences(ds)
        layout = io_layout(self.model_cfg)
        if self.policy_stage == "mtrnn":
            self.model.mtrnn.eval()
            model_pred = mtrnn_predict(self.model.mtrnn, T, impl="fast" if self.cfg.train.fused else "plain")
        else:  # another policy predicts the motor command only: its other modalities are those of "hold"
            (_, a, b), = [m for m in layout if m[0] == "motor"]
            model_pred = T.clone()
            model_pred[..., a:b] = self.model.net.predict_motor(T, mask)
        preds = {
            "model": model_pred,
            "hold": T,
            "linear": torch.cat([T[:, :1], 2 * T[:, 1:] - T[:, :-1]], 1),
        }
        valid = mask[:, 1:] & mask[:, :-1]
        out = {}
        for name, y in preds.items():
            per = masked_modality_mse(y[:, :-1], target[:, 1:], valid, layout)
            out[name] = {k: (float(per[k]) if k in per else None) for k in ("total", "motor", "torque", "tactile", "image")}
        if self.policy_stage != "mtrnn":
            out["model"] = {k: (v if k == "motor" else None) for k, v in out["model"].items()}
        return out

    def held_out(self, run_dir: Path) -> EggDataset:
        """The ``data.eval_dirs`` data, with the image features of the trained CAEs."""
        ds = open_data(self.cfg, "eval", run_dir)
        info = ds.modality_info
        missing = [m for m in self.model_cfg.modalities if m not in info]
        if missing:
            raise DataError(f"data.eval_dirs: the held-out data lack {missing}, which the model uses")
        self.encode_features(ds)
        return ds

    @torch.no_grad()
    def encode_features(self, ds: EggDataset, chunk: int = 256) -> None:
        """Encode every frame of ``ds`` once with the trained CAE encoders (views the model uses and ``ds``
        has images of) and store the features in ``ds``'s cache (the run's own)."""
        views = [v for v in self.image_views() if ds.modality_info[f"image_{v}"].get("images")]
        for v in views:
            cae = self.model.caes[v].eval()
            feats = []
            for i in range(len(ds)):
                x = ds.load_episode(i, with_features=False).get(("observation", "image", v))
                feats.append(torch.cat([cae.encode(to_unit_float(x[j:j + chunk])) for j in range(0, x.shape[0], chunk)]))
            ds.add_features(v, feats)


def validation_window(mask: torch.Tensor, fraction: float) -> torch.Tensor:
    """``train.val_fraction``: bool [B, T], True on the last ``ceil(fraction * n)`` valid steps of every
    episode (n its length; at least 2 steps, and at least 2 left to train on)."""
    lengths = mask.sum(1)
    n_val = torch.clamp(torch.ceil(lengths.double() * fraction).long(), min=2)
    if bool((lengths - n_val < 2).any()):
        raise ConfigError(f"train.val_fraction: {fraction:g} leaves fewer than 2 training steps in an episode "
                          f"of {int(lengths.min())} steps")
    steps = torch.arange(mask.shape[1])[None]
    return mask & (steps >= (lengths - n_val)[:, None])


def policy_epoch(net, loss_fn, data: dict, opt, batch_size: int, generator: torch.Generator,
                 input_noise: float = 0.0, grad_clip: float = 0.0) -> dict:
    """One epoch of a policy network other than the MTRNN (its ``epoch_batches`` and ``make_loss``): Gaussian
    noise of std ``input_noise`` on the inputs (``batch["obs"]``, the targets clean), the optimiser step,
    ``grad_clip``. Returns the sample-weighted means of the loss's metrics."""
    sums, n = {}, 0
    for batch in net.epoch_batches(data, batch_size, generator):
        if input_noise > 0:
            batch = {**batch, "obs": batch["obs"] + input_noise * torch.randn(batch["obs"].shape, generator=generator)}
        loss, metrics = loss_fn(batch)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        if grad_clip > 0:
            torch.nn.utils.clip_grad_norm_(net.parameters(), grad_clip)
        opt.step()
        w = int(batch["obs"].shape[0])
        for k, v in metrics.items():
            sums[k] = sums.get(k, 0.0) + float(v) * w
        n += w
    return {k: v / max(n, 1) for k, v in sums.items()}


def hold_end(T: torch.Tensor, target: torch.Tensor, mask: torch.Tensor, n: int
             ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``train.end_hold_steps``: every sequence of padded episodes (``T``, ``target`` [B, L, D], ``mask``
    [B, L], real steps first) extended by ``n`` valid steps repeating its last real step's input and target
    (time padded to the longest; n = 0: unchanged)."""
    if n <= 0:
        return T, target, mask
    lengths = mask.sum(1)
    L = int(lengths.max()) + n
    out_T, out_target = T.new_zeros(T.shape[0], L, T.shape[2]), target.new_zeros(target.shape[0], L, target.shape[2])
    out_mask = torch.zeros(mask.shape[0], L, dtype=torch.bool)
    for b, m in enumerate(lengths.tolist()):
        out_T[b, :m], out_target[b, :m] = T[b, :m], target[b, :m]
        out_T[b, m:m + n], out_target[b, m:m + n] = T[b, m - 1], target[b, m - 1]
        out_mask[b, :m + n] = True
    return out_T, out_target, out_mask


def cat_padded(parts) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Concatenate ``(T, target, mask)`` triples of padded episodes [B_i, T_i, D] along B, padding time to
    the longest (mask False there)."""
    Tmax = max(p[0].shape[1] for p in parts)

    def pad(x):
        extra = Tmax - x.shape[1]
        return x if extra == 0 else torch.cat([x, x.new_zeros((x.shape[0], extra, *x.shape[2:]))], 1)

    return tuple(torch.cat([pad(p[i]) for p in parts], 0) for i in range(3))


def load_trained_caes(trainer: Trainer, source: str) -> str:
    """``train.cae_from``: put the CAEs of a finished run into ``trainer``'s model and mark its ``cae``
    stage done (its CAE loss history and epoch count come along, so the run's summary tells them).
    Returns the checkpoint file read."""
    src = ckpt_io.load(source)
    if "cae" not in src["done_stages"]:
        raise ConfigError(f"train.cae_from: {src['path']} has not finished its cae stage "
                          f"(done: {list(src['done_stages']) or 'none'})")
    theirs = asdict(checkpoint_model_config(src).cae)
    ours = asdict(trainer.model_cfg.cae)
    diff = sorted(k for k in ours if ours[k] != theirs[k])  # the same dataclass: the same keys
    if diff:
        raise ConfigError(f"train.cae_from: {src['path']} was trained with other model.cae settings ("
                          + ", ".join(f"{k}: {theirs[k]} there, {ours[k]} here" for k in diff) + ")")
    state = {k[len("caes."):]: v for k, v in src["model"].items() if k.startswith("caes.")}
    try:
        trainer.model.caes.load_state_dict(state)
    except RuntimeError as err:
        raise ConfigError(f"train.cae_from: the CAEs of {src['path']} do not fit this model "
                          f"({str(err).splitlines()[0]})") from None
    trainer.done.append("cae")
    trainer.epochs["cae"] = int(json.loads(src["epochs"]).get("cae", 0))
    history = json.loads(src["history"])
    if "cae" in history:
        trainer.history["cae"] = history["cae"]
    note(f"CAEs from {src['path']} ({trainer.epochs['cae']} epochs): stage cae skipped")
    return str(src["path"])


def write_reconstruction_grid(cae, frames: torch.Tensor, n: int, path: Path) -> None:
    """A PNG: ``n`` input frames (top row) above their CAE reconstructions (bottom row)."""
    import cv2

    from egg_agent.atomic import atomic_path

    idx = torch.linspace(0, frames.shape[0] - 1, min(n, frames.shape[0])).long()
    with torch.no_grad():
        x = to_unit_float(frames[idx])
        recon, _ = cae.eval()(x)
    top = torch.cat(list(x), -1)
    bottom = torch.cat(list(recon.clamp(0, 1)), -1)
    img = (torch.cat([top, bottom], -2).permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)
    with atomic_path(path, suffix=".png") as tmp:
        if not cv2.imwrite(str(tmp), cv2.cvtColor(img, cv2.COLOR_RGB2BGR)):
            raise OSError(f"{path}: could not write the PNG")


# --------------------------------------------------------------------------------------------------


def refit_changed_detector(trainer: Trainer) -> None:
    """Fit an exit detector of another form than the resumed checkpoint's on the demos."""
    note("exit detector: of another form than the checkpoint's (model.exit_detector_time, model.exit_deadline): "
         "fitted on the demos")
    trainer.fit_exit_detector()


def train(cfg: DictConfig, run_dir: Path) -> dict:
    """The ``train`` command's work (module docstring); returns the summary."""
    t = cfg.train
    resume = ckpt_io.load(t.resume) if t.resume else None
    gen = seed_everything(int(cfg.seed))
    t0 = time.time()

    ds = open_data(cfg, "train", run_dir)
    model_cfg = make_model_config(cfg, ds)
    norm = Normalizer.from_state_dict(resume["normalizer"]) if resume else ds.fit_normalizer(cfg.data.norm)
    policy_cfg = policy_config_from_dict(cfg.get("policy"))
    model = build_model(model_cfg, None if policy_cfg.name == "mtrnn" else policy_cfg)
    detector_changed = False
    if resume:
        state = dict(resume["model"])
        if model_cfg.exit_flag:  # a detector of another form (exit_detector_time, exit_deadline) is fitted again below
            mine = {k: v for k, v in model.state_dict().items() if k.startswith("exit_detector.")}
            detector_changed = (any(k not in state or state[k].shape != v.shape for k, v in mine.items())
                                or any(k.startswith("exit_detector.") and k not in mine for k in state))
            if detector_changed:
                state = {k: v for k, v in state.items() if not k.startswith("exit_detector.")} | mine
        try:
            model.load_state_dict(state)
        except RuntimeError as err:
            raise ConfigError(f"train.resume: the checkpoint {resume['path']} does not match this model "
                              f"({str(err).splitlines()[0]})") from None
        note(f"resuming from {resume['path']} (stage {resume['stage']}, epoch {resume['epoch']})")

    trainer = Trainer(cfg, run_dir, ds, model, model_cfg, norm, gen, resume)
    if detector_changed and (trainer.exit_relabel_rounds_done() or trainer.exit_frames is not None):
        raise ConfigError(f"train.resume: {resume['path']} holds relabelling rounds of an exit detector of another "
                          "form (model.exit_detector_time, model.exit_deadline): resume the run before its rounds")
    cae_from = None
    if t.cae_from and resume:
        note("note: train.cae_from is ignored when resuming (the checkpoint holds the CAEs)")
    elif t.cae_from:
        cae_from = load_trained_caes(trainer, t.cae_from)
    stages = [s for s in ("cae", "features", "mtrnn", "dagger") if s in t.stages]
    default_threads = torch.get_num_threads()
    # a detector of another form on a run whose policy stage is done (that stage fits it when it runs): fitted
    # once the features are encoded, before anything rolls the policy out (DAgger, the relabelling)
    refit_detector = detector_changed and trainer.policy_stage in trainer.done
    for stage in stages:
        done_as = trainer.policy_stage if stage == "mtrnn" else stage  # the policy stage is done as its algorithm
        if done_as in trainer.done and not (stage == "features" and trainer.image_views()):
            continue
        if refit_detector and stage == "dagger":
            refit_changed_detector(trainer)
            refit_detector = False
        torch.set_num_threads(int(t.threads) if stage in ("mtrnn", "dagger") else int(t.cae_threads) or default_threads)
        getattr(trainer, f"stage_{stage}")()
    if refit_detector:
        refit_changed_detector(trainer)
    if model_cfg.exit_flag and int(t.exit_relabel.trials) > 0 and trainer.policy_stage in trainer.done:
        if 0 < trainer.exit_relabel_rounds_done() < int(t.exit_relabel.rounds) and trainer.exit_frames is None:
            raise ConfigError(f"train.exit_relabel.rounds: {t.resume} holds no rollout frames of its earlier "
                              "round(s) (relabelled before rounds existed): start the rounds from the run before it")
        while trainer.exit_relabel_rounds_done() < int(t.exit_relabel.rounds):  # also on a finished run resumed with it
            trainer.relabel_exit_detector()
    final = trainer.save("done", 0, {}, final=True)
    trainer.save("done", 0, {})

    summary = {
        "name": cfg.name,
        "seed": int(cfg.seed),
        "stages": stages,
        "policy": trainer.policy_stage,
        "epochs": {(trainer.policy_stage if s == "mtrnn" else s): int(trainer.epochs.get(trainer.policy_stage if s == "mtrnn" else s, 0))
                   for s in ("cae", "mtrnn", "dagger") if s in stages},
        "final_loss": {s: {k: v[-1] for k, v in h.items()} for s, h in trainer.history.items()
                       if s not in ("dagger_rounds", "selection", "selection_best", "validation", "validation_best",
                                 "validation_hold", "exit_detector", "exit_relabel")},
        "checkpoint": str(final),
        "cae_from": cae_from,  # the checkpoint whose CAEs this run started from (train.cae_from)
        "modalities": model_cfg.modalities,
        "io_dim": io_layout(model_cfg)[-1][2],
        "episodes": len(ds),
        "steps": ds.num_steps,
        "dataset": str(ds.root),
        "notes": ds.notes,
        "wall_s": round(time.time() - t0, 2),
    }
    if "selection" in trainer.history:  # the curve and the chosen checkpoint (train.select)
        b = trainer.history["selection_best"]
        summary["selection"] = {"curve": trainer.history["selection"],
                                "chosen": {"epoch": int(b["epoch"][-1]), "success_rate": b["success_rate"][-1],
                                           "checkpoint": str(run_dir / "checkpoints" / "best.pt")}}
    if "validation" in trainer.history:  # train.val_fraction: the curve and the epoch whose weights were kept
        summary["validation"] = {"fraction": float(t.val_fraction), "curve": trainer.history["validation"],
                                 "chosen": {k: v[-1] for k, v in trainer.history["validation_best"].items()},
                                 "hold": {k: v[-1] for k, v in trainer.history["validation_hold"].items()}}
        summary["validation"]["chosen"]["epoch"] = int(summary["validation"]["chosen"]["epoch"])
    if "exit_detector" in trainer.history:  # model.exit_flag: the detector's fit on the demos
        summary["exit_detector"] = {k: v[-1] for k, v in trainer.history["exit_detector"].items()}
    if "exit_relabel" in trainer.history:  # train.exit_relabel: the last round's rollouts and refit, and by round
        xr = trainer.history["exit_relabel"]
        summary["exit_relabel"] = {**{k: v[-1] for k, v in xr.items()}, "by_round": xr}
    if "dagger_rounds" in trainer.history:  # per round: its beta and how the mixed policy did in its rollouts
        summary["dagger"] = trainer.history["dagger_rounds"]
    next_step = {}
    if trainer.policy_stage in trainer.done:
        next_step["train"] = trainer.next_step_mse(ds)
    if cfg.data.eval_dirs:
        held = trainer.held_out(run_dir)
        next_step["eval"] = trainer.next_step_mse(held)
        summary["eval_mse"] = next_step["eval"]["model"]
        summary["eval_notes"] = held.notes  # e.g. how many held-out values data.out_of_range=clip clipped
    if next_step:
        summary["next_step_mse"] = next_step
    return summary

"""The Hydra schema: structured configs (dataclasses in Hydra's ConfigStore) for every command.

Each area keeps its own configuration beside its code (LeRobot style): the sim's ``EnvConfig`` in
``envs/config.py``, the policy's ``ModelConfig`` in ``egg_agent/policy/config.py``, the data's
``DataConfig`` in ``egg_agent/data/config.py``. This module composes them with the command-level nodes
(train, collect, eval, report, bench) into ``EggConfig``, registered as ``egg_schema`` and placed first in
``conf/config.yaml``'s defaults, so a wrong type or an unknown key fails at composition time. Value
ranges that a type cannot express are checked by :func:`validate`.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, List, Optional

from hydra.core.config_store import ConfigStore
from omegaconf import DictConfig, OmegaConf

from egg_agent.data.config import DataConfig, validate_data_config
from egg_agent.errors import ConfigError
from egg_agent.policy.config import ModelConfig, PolicyConfig
from envs.config import EnvConfig

STAGES = ("cae", "features", "mtrnn", "dagger")
MOTOR_TARGETS = ("action", "joint_angle")
"""Values of ``train.motor_target``."""
LOGGERS = ("csv", "tensorboard")
LOSS_WEIGHT_KEYS = ("motor", "torque", "tactile", "image", "image_whole", "image_trimmed")
#: scene measures the `probe` command reads (egg_agent/analysis/probes.py: their widths)
PROBE_TARGETS = ("doneness", "turner_tip")
#: ``train.exit_relabel.rule``: what labels a rollout frame done (egg_agent/policy/exit_flag.py, rollout_exit_frames)
EXIT_RELABEL_RULES = ("doneness", "no_raw")


@dataclass
class ExitRelabelConfig:
    """``train.exit_relabel`` (``model.exit_flag`` only; not in the paper, off by default): after the mtrnn
    stage the trained policy runs closed loop on validation seeds (``2,000,000 + 1000 * seed + 100 + trial``:
    apart from ``train.select``'s, the demo and the test seeds) with the scene measures on; each frame it sees
    before its flag is set is labelled by the privileged rule "the egg's mean doneness >= ``doneness``" (the
    expert goes home at about 0.99), and the exit detector is refitted on the demos' frames and these. The
    detector then learns the egg on the policy's own frames, which the demos' frames do not show
    (DAgger's idea applied to the exit decision alone; the MTRNN is not retrained). ``rounds`` > 1 repeats
    it with the refitted detector deciding the exit, aggregating every round's frames (DAgger's rounds):
    round r (from 0) runs trials ``100 + r * trials ..``, so each round sees episodes of its own."""

    #: episodes per condition of collect.ingredients x collect.heats (0: off)
    trials: int = 0
    workers: int = 2
    doneness: float = 0.99
    #: relabelling rounds (each refit on the demos' frames and all rounds' rollout frames so far)
    rounds: int = 1
    #: what labels a frame done: "doneness" (the egg's mean doneness >= ``doneness``) or "no_raw" (no raw
    #: particle left in the pan: the outcome's own raw test, which the expert waits for before going home)
    rule: str = "doneness"


@dataclass
class SelectConfig:
    """``train.select``: rollout-based checkpoint selection (robomimic's practice; not in the paper, off by
    default). Every ``every`` MTRNN (and DAgger) epochs the current policy runs closed loop on validation
    seeds (``2,000,000 + 1000 * seed + trial``, apart from demo and test seeds: ``evaluate``'s episodes with
    ``eval.seed_base=2000000 eval.seed=<seed>``), ``trials`` episodes per condition of
    ``collect.ingredients`` x ``collect.heats``; the best success rate (ties: the fewest raw + burnt +
    pushed-out particles) is kept as ``checkpoints/best.pt``, which ``evaluate`` then uses."""

    every: int = 0
    trials: int = 1
    workers: int = 2
    #: the stages whose policies are candidates: "policy" (the MTRNN, ACT or BC-RNN stage) and "dagger"
    #: (the policy the DAgger stage starts from, then every ``every`` epochs and each round's end); e.g.
    #: [dagger] with ``every`` = ``train.dagger.epochs``: the candidates are exactly rounds 0..R
    stages: list[str] = field(default_factory=lambda: ["policy", "dagger"])


@dataclass
class DaggerConfig:
    """``train.dagger``: DAgger rounds after the policy stage (Ross et al. 2011; not in the paper, off by
    default). Each round rolls out the current policy with a shadow scripted expert (executing the
    expert's command with probability ``beta`` per step), stores every visited state labelled with the
    expert's command, and trains the policy (MTRNN, ACT or BC-RNN) ``epochs`` more epochs on the demos +
    every round so far."""

    rounds: int = 0
    #: beta per round (the last value repeats for later rounds)
    beta: list[float] = field(default_factory=lambda: [0.5, 0.25, 0.0])
    #: rollouts per condition (``collect.ingredients`` x ``collect.heats``) per round
    trials: int = 2
    epochs: int = 1000
    workers: int = 2
    #: after each round's rollouts, this many more CAE epochs (Eq. 1) on the demos' and every round's frames
    #: so far, then every feature re-encoded (0 = off: the CAEs stay as trained on the demos)
    cae_epochs: int = 0
    #: who decides the relabelling expert's exit: "expert" (the egg, as in its demos) or "policy" (the
    #: policy's own exit flag, ``model.exit_flag`` only: the rounds' flag in T[t] then follows the flag the
    #: policy deploys with; :mod:`egg_agent.rollout.dagger`)
    exit_from: str = "expert"


@dataclass
class TrainConfig:
    """Training stages (paper: CAE 1,500 epochs; MTRNN 20,000 epochs, Adam lr 1e-3)."""

    stages: list[str] = field(default_factory=lambda: ["cae", "features", "mtrnn"])
    cae_epochs: int = 1500
    cae_lr: float = 1e-3
    cae_batch_size: int = 32
    #: each CAE epoch trains on a fresh random 1/k of the frames (1: all; consecutive 0.4 s frames are
    #: near-duplicates, so k > 1 buys epochs of varied data for the time of one full pass)
    cae_frame_stride: int = 1
    mtrnn_epochs: int = 20000
    lr: float = 1e-3
    #: std of Gaussian noise added to the MTRNN's inputs T[t] in training (normalised units; 0 = off), the
    #: targets T[t+1] stay clean: a policy that has seen perturbed inputs drifts less in closed loop
    input_noise: float = 0.0
    #: masked-modality training (not in the paper; {} = off; issue 20): modality -> probability that a
    #: training sequence (a minibatch row: a whole episode, or a slice with data.slice_len) has that whole
    #: modality of its inputs T[t] dropped (set to 0 in normalised units, as the ``zero`` sensor fault of
    #: ``eval.faults`` does); keys image_whole, image_trimmed, torque, tactile, motor; the targets stay clean
    modality_dropout: dict[str, float] = field(default_factory=dict)
    #: per-modality std of that input noise (not in the paper; {} = ``input_noise`` everywhere): keys as
    #: ``loss_weights`` (motor, torque, tactile, image, image_whole / image_trimmed), values >= 0; a modality
    #: not named keeps ``input_noise`` (e.g. {torque: 0.3, tactile: 0.3}: lean less on the sensors whose
    #: baseline drifts between recordings, as the paper's real held-out log's torque and tactile do)
    input_noise_by_modality: dict[str, float] = field(default_factory=dict)
    #: what the motor part of the target T[t+1] is: "action" (the joint command sent at step t: the sim
    #: expert's targets; in the paper's real logs the next step's angles, so the same as "joint_angle"
    #: there) or "joint_angle" (the measured angles at t+1, Eq. 11 read literally). The policy's motor
    #: prediction is sent as the next command; the sim's position servos lag behind their command, so
    #: a policy trained on measured angles under-drives the arm (its strokes shrink and slow down)
    motor_target: str = "action"
    #: per-modality weights of Eq. 11's squared errors (not in the paper; {} = all 1): keys motor, torque,
    #: tactile, image (both views) or image_whole / image_trimmed, values >= 0 (e.g. {image: 0.1}: eipl's
    #: weighting, so 50 image dims do not outweigh 7 joints)
    loss_weights: dict[str, float] = field(default_factory=dict)
    #: per-step weights of Eq. 11 by the scripted expert's phase (not in the paper; {} = all 1): keys from
    #: envs.expert.PHASES (approach rim stir flip return hold), values >= 0; the prediction made at step t is
    #: weighted by the expert's phase at t, and the loss is the weighted mean. E.g. {return: 10}: the exit
    #: (~10 of a demo's ~340 steps) weighs as much as ~100 steps of stirring. Sim demos only (their
    #: "expert_phase"); the mtrnn stage only
    phase_weights: dict[str, float] = field(default_factory=dict)
    #: ``model.exit_flag``'s detector (egg_agent/policy/exit_flag.py): positive are a demo's last
    #: ``exit_lead_steps`` frames before its way home, negative its earlier frames (the way home is left out)
    exit_lead_steps: int = 10
    exit_relabel: ExitRelabelConfig = field(default_factory=ExitRelabelConfig)
    #: clip the global gradient norm (0 = off)
    grad_clip: float = 0.0
    #: hold at the end (not in the paper; 0 = off): every demo is extended by this many steps that repeat its
    #: last step (inputs and targets), as eipl pads its sequences with the last value; the sim's demos end
    #: once the arm has held home for env.home_hold_steps (5) steps. Meant to make the policy settle at home;
    #: on dart_cpu it did not (docs/results.md, dart_hold_cpu). The policy stage's and the DAgger stage's
    #: demos only (not DAgger's rollouts, not the next-step error's sequences)
    end_hold_steps: int = 0
    #: early stopping on a validation window (not in the paper; 0 = off): the last ``val_fraction`` of every
    #: training episode's steps is left out of the MTRNN's gradient steps; every ``val_every`` epochs the
    #: next-step error (Eq. 11, clean inputs, feedback as configured) on that window is measured, and at the
    #: end of the mtrnn stage the MTRNN takes the weights of the epoch with the lowest one. For real logs,
    #: where one log is all the data and no sim rollouts can select (``train.select``)
    val_fraction: float = 0.0
    val_every: int = 250
    #: Adam's L2 weight decay of the MTRNN's parameters (not in the paper; 0 = off): for little data
    weight_decay: float = 0.0
    #: write a checkpoint every N epochs of a stage (and always at the end of a stage)
    checkpoint_every: int = 500
    log_every: int = 10
    #: the same two for the CAE stage, whose epochs take minutes, not milliseconds (null: as above)
    cae_checkpoint_every: Optional[int] = None
    cae_log_every: Optional[int] = None
    logger: str = "csv"
    #: a previous run dir (or a checkpoint file) to continue from
    resume: Optional[str] = None
    #: a finished train run (dir or checkpoint) whose trained CAEs this run starts from: its ``cae``
    #: stage is skipped (the features are encoded with them). For ablations that differ only after the
    #: CAE (``no_attention``, feedback rates): the runs then differ only in what they ablate. Needs the
    #: same ``model.cae`` settings; ignored when resuming (the checkpoint holds the CAEs)
    cae_from: Optional[str] = None
    #: torch intra-op threads for the MTRNN stage (1 is fastest for its small matrices here)
    threads: int = 1
    #: torch intra-op threads for the CAE and features stages (0: torch's default, all cores)
    cae_threads: int = 0
    #: use the fused BPTT implementation (identical losses to the plain one, much faster)
    fused: bool = True
    #: number of CAE reconstruction pairs in the PNG grid
    grid_images: int = 8
    dagger: DaggerConfig = field(default_factory=DaggerConfig)
    select: SelectConfig = field(default_factory=SelectConfig)
    progress: bool = True


@dataclass
class CollectConfig:
    """Scripted-expert demonstrations (paper: 4 mixtures x 2 heats x 4 trials = 32 demos).

    ``mode``: ``expert`` (the privileged scripted expert), ``replay`` (open-loop replay of the joint
    commands of the expert episodes in ``replay_from``, each in a fresh episode of the same condition with
    another seed) or ``random`` (random smooth motion); see :mod:`egg_agent.rollout.collect`."""

    ingredients: list[str] = field(default_factory=lambda: ["plain", "seaweed", "corn", "sausage"])
    heats: list[int] = field(default_factory=lambda: [180, 190])
    trials: int = 4
    #: first trial number (episode seed = 1000 * seed + trial)
    first_trial: int = 0
    workers: int = 1
    #: output dataset folder (default: <run dir>/dataset); an existing one is resumed
    out: Optional[str] = None
    progress: bool = True
    #: envs.expert.ExpertConfig overrides, e.g. collect.expert.speed=0.02
    expert: dict[str, Any] = field(default_factory=dict)
    mode: str = "expert"
    #: replay mode: the expert dataset whose episodes are replayed
    replay_from: Optional[str] = None
    #: replay mode: offset added to the trial's seed so a replay never runs on its recording's seed
    replay_seed_offset: int = 500
    #: collector polling granularity (env steps per worker per collector batch)
    frames_per_worker: int = 32
    #: store the images (False: sensors only; much smaller datasets, e.g. for baselines)
    images: bool = True
    #: random mode: range of steps before the random motion goes home
    random_duration: list[int] = field(default_factory=lambda: [180, 360])
    #: demos with recoveries (DART, Laskey et al. 2017; 0: off): std (rad) of a perturbation added to every
    #: joint command as the arm executes it; the demo records the intended command, the arm and every
    #: sensor follow the perturbed one, so the demos show the expert correcting small errors
    command_noise: float = 0.0
    #: step-to-step correlation of that perturbation (AR(1) per joint; 0: white)
    command_noise_corr: float = 0.9
    #: also store the scene per step under "scene" (the egg's mean doneness, the pan's occluded fraction, the
    #: blade tip's position): the targets of the `probe` command; one segmentation render more per step
    scene_measures: bool = False


@dataclass
class SafetyConfig:
    """Rollout safety guard (:class:`egg_agent.rollout.safety.SafetyGuard`), the ``eval.safety`` node."""

    #: a prediction outside the joint limits: "hold" the last safe command or "clip" it to the limits
    out_of_range: str = "hold"
    #: shrink the joint limits by this much (rad) before checking
    joint_margin_rad: float = 0.0
    #: hold the last safe command when |torque| exceeds this fraction of the env's safety limit
    torque_fraction: float = 1.0
    #: joint-velocity limit: the largest change of a joint's command per control step (rad; 0 = none). The
    #: scripted expert's largest step is 0.10 rad; a bigger predicted step is cut to this ("rate-limit")
    max_step_rad: float = 0.15


@dataclass
class EvalFeedbackConfig:
    """``eval.feedback``: Eq. 10's feedback rates used in the rollouts, per modality; null (the default)
    keeps the rate the checkpoint was trained with. A test-time probe of how much the trained policy leans
    on its own predictions (e.g. ``eval.feedback.image=0.8`` on a model trained at 0.9)."""

    motor: Optional[float] = None
    torque: Optional[float] = None
    tactile: Optional[float] = None
    image: Optional[float] = None


@dataclass
class EvalConfig:
    """Closed-loop evaluation (paper: 5 trials per condition).

    Seeds: trial k of every condition runs the sim seed ``seed_base + 1000 * seed + k`` (the same seeds
    for every condition and every checkpoint: paired comparisons across ablations). ``collect`` uses
    seeds below ``seed_base`` for the demos, so evaluation never replays a training episode.
    """

    checkpoint: Optional[str] = None
    #: with a train run dir as ``checkpoint``: "selected" (``checkpoints/best.pt`` where ``train.select``
    #: chose one, else the final one) or "final"
    checkpoint_choice: str = "selected"
    #: more train runs (or checkpoint files) of ``checkpoint``'s experiment whose policies act with it as one
    #: ensemble: each keeps its own recurrent state and ``ensemble_mode`` makes the joint command of theirs
    #: (not in the paper; labelled ``<experiment>@ensemble(<K>)``, its training seeds joined as ``0+1+2``)
    ensemble: list[str] = field(default_factory=list)
    #: how the ensemble's members' joint commands make its own: "mean" or "medoid" (the member nearest to all
    #: the others, so a split between two behaviours goes to the majority; row ``@ensemble(<K>,medoid)``)
    ensemble_mode: str = "mean"
    ingredients: list[str] = field(default_factory=lambda: ["plain", "seaweed", "corn", "sausage"])
    heats: list[int] = field(default_factory=lambda: [180, 190])
    trials: int = 5
    workers: int = 1
    figures: bool = True
    video: bool = False
    progress: bool = True
    #: evaluation seed set (see the seed scheme above)
    seed: int = 0
    seed_base: int = 1_000_000
    #: "model" (the checkpoint's policy); baselines: "expert" (the scripted expert, ``collect.expert``),
    #: "random" (random smooth motion, ``collect.random_duration``), "hold" (keep the current pose)
    policy: str = "model"
    #: env steps per worker per collector batch
    chunk_steps: int = 64
    #: torch threads per collector worker
    threads: int = 1
    #: save per-step arrays (attention, Cs, commands, turner tip...) of the first N trials of each condition
    arrays_per_condition: int = 2
    #: head-camera frames kept for the video (the first N episodes); 0 with video=false
    video_episodes: int = 1
    video_fps: float = 10.0
    #: a collect dataset to take demo turner-tip trajectories from (figure); null: none
    demo_dataset: Optional[str] = None
    safety: SafetyConfig = field(default_factory=SafetyConfig)
    feedback: EvalFeedbackConfig = field(default_factory=EvalFeedbackConfig)
    #: the policy's sensor values outside its training range at deployment: null (as trained, the checkpoint's
    #: ``data.out_of_range``), "keep" or "clip" (clamped to the demos' min-max, as ``data.out_of_range=clip``
    #: reads them; not in the paper). A policy trained on demos alone has the same weights either way (the demos
    #: lie in their own range), so this is the deployment half of that choice; an override labels the run
    #: ``<experiment>@eval.out_of_range(<value>)``
    out_of_range: Optional[str] = None
    #: the relabeller's check (DAgger): the policy drives the first N steps, then a scripted expert synced to
    #: the arm's actual state takes over for the rest of the episode (null: off)
    takeover_step: Optional[int] = None
    #: ``model.exit_flag`` checkpoints only (egg_agent/policy/exit_flag.py): the exit detector's threshold in
    #: place of the trained ``model.exit_threshold`` (null: as trained; a row of its own,
    #: ``<experiment>@eval.exit_threshold(<v>)``), for choosing it on validation seeds
    exit_threshold: Optional[float] = None
    #: a diagnostic, privileged (null: off): a frame counts as "done" where the sim's mean doneness (the scene
    #: measure) is >= this, in place of the detector (the confirmation and the latch as deployed): what the
    #: policy does when the exit is read right. Turns on eval.scene_measures; row ``<experiment>@exit_oracle(<v>)``
    exit_oracle: Optional[float] = None
    #: sensor faults on what the policy reads (not in the paper, issue 20; [] = none): a list of
    #: ``{modality, kind, start, duration, std, delay, region}`` (egg_agent/rollout/faults.py: modality
    #: image_whole|image_trimmed|torque|tactile|motor; kind zero|freeze|noise|delay|occlude; start 0, duration
    #: null = to the end, std (noise, normalised units), delay 1 (steps), region [0.25, 0.75, 0.25, 0.75]
    #: (occlude: [row0, row1, col0, col1] fractions of the frame) by default), all applied in every policy
    #: episode; the run is labelled ``<experiment>@faults(<label>)`` and ``report`` puts it in the robustness
    #: table. Baselines (expert / random / hold) ignore them. Checked by faults.parse_faults (one-line
    #: errors naming ``eval.faults[i].field``)
    faults: list[Any] = field(default_factory=list)
    #: per-step scene measures in the episode arrays, for the where-the-attention-goes figure (Fig. 9):
    #: ``pan_occlusion`` (the fraction of the pan the arm and turner hide in the head camera; a segmentation
    #: render per step, docs/sim.md) and ``doneness`` (the mean doneness of the egg); off: nothing extra runs
    scene_measures: bool = False


@dataclass
class ReportConfig:
    """``report``: aggregate train/evaluate runs (multirun dirs or run dirs) into tables and figures."""

    path: Optional[str] = None
    figures: bool = True
    #: evaluate train runs that have a checkpoint but no evaluation (with the ``eval`` node's settings)
    evaluate: bool = True
    #: where the report goes (default: <report run dir>)
    out: Optional[str] = None
    #: a markdown file with a ``<!-- results:begin -->`` / ``<!-- results:end -->`` block: ``report.path`` is
    #: then a results folder (``results/``: one folder of evaluate summaries per row) whose table is
    #: written into that block (egg_agent/analysis/results.py); nothing is evaluated
    results_md: Optional[str] = None


@dataclass
class ProbeConfig:
    """``probe``: linear probes from the policy's inputs to the scene (:mod:`egg_agent.analysis.probes`): do the
    CAE features (and torque, touch, joint angles) carry the egg's doneness and the blade's position, on
    the demos' frames and on the policy's own?"""

    #: a train run dir or checkpoint file: its CAEs encode the demo frames (as the deployed policy does)
    checkpoint: Optional[str] = None
    #: datasets collected with collect.scene_measures=true (the probes are fitted on them)
    demos: list[str] = field(default_factory=list)
    #: evaluate run dirs of that checkpoint with eval.scene_measures=true (the policy's own frames; may be empty)
    rollouts: list[str] = field(default_factory=list)
    #: scene measures to read: doneness (the egg's mean doneness) and/or turner_tip (the blade tip, x y z)
    targets: list[str] = field(default_factory=lambda: ["doneness", "turner_tip"])
    #: ridge regularisation (on standardised inputs) and the demos' episode-wise cross-validation folds
    alpha: float = 1.0
    folds: int = 4
    #: a step shows a done egg where its true doneness is at least this (the probe's read of done eggs)
    done_threshold: float = 0.95
    #: the by-ending means (how an episode ended: home, timeout, ...) are over its last this many steps
    end_steps: int = 20


@dataclass
class BenchPoliciesConfig:
    """``bench.by_policy``: the ``policy`` group's algorithms measured alike on the same synthetic data
    (:mod:`egg_agent.analysis.bench_policies`), each in its own child process."""

    enabled: bool = True
    policies: list[str] = field(default_factory=lambda: ["mtrnn", "act", "bc_rnn"])
    episodes: int = 32
    steps: int = 300
    epochs: int = 2
    policy_steps: int = 200


@dataclass
class BenchConfig:
    policy_steps: int = 200
    rss_steps: int = 1000
    mtrnn_episodes: int = 32
    mtrnn_steps: int = 500
    #: repeats of the epoch timing (best of)
    mtrnn_epochs: int = 3
    #: extra MTRNN kernels to time, each compiler flags appended to the defaults (e.g. "-march=x86-64-v3":
    #: the AVX2 build on an AVX-512 machine); reported under mtrnn_epoch_s.by_build
    mtrnn_builds: List[str] = field(default_factory=list)
    #: CAE training throughput (cae_frames_per_s): image size, batch, timed steps (best of 3 rounds)
    cae_image_size: int = 128
    cae_batch: int = 32
    cae_steps: int = 4
    sim: bool = True
    #: steps of the sim episode (None: the env's default episode length)
    sim_steps: Optional[int] = None
    by_policy: BenchPoliciesConfig = field(default_factory=BenchPoliciesConfig)


@dataclass
class EggConfig:
    command: str = "train"
    #: experiment name (set by conf/experiment/*.yaml); the report groups runs by it
    name: str = "default"
    seed: int = 0
    env: EnvConfig = field(default_factory=EnvConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    #: the learning algorithm of the policy stage (the ``policy`` group: mtrnn | act | bc_rnn)
    policy: PolicyConfig = field(default_factory=PolicyConfig)
    data: DataConfig = field(default_factory=DataConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    collect: CollectConfig = field(default_factory=CollectConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)
    report: ReportConfig = field(default_factory=ReportConfig)
    probe: ProbeConfig = field(default_factory=ProbeConfig)
    bench: BenchConfig = field(default_factory=BenchConfig)


def repo_root() -> Path:
    return Path(__file__).resolve().parents[1]


def shared_path(rel: str = "") -> str:
    """``${egg.shared:real_logs/x}``: a path under the project's ``shared/`` folder (beside the checkout;
    ``EGG_AGENT_SHARED`` overrides)."""
    base = Path(os.environ.get("EGG_AGENT_SHARED", repo_root().parent / "shared"))
    return str((base / rel).resolve())


def register() -> None:
    ConfigStore.instance().store(name="egg_schema", node=EggConfig)
    if not OmegaConf.has_resolver("egg.shared"):
        OmegaConf.register_new_resolver("egg.shared", shared_path)


def feedback_overrides(eval_cfg: DictConfig) -> dict[str, float]:
    """The rates set in ``eval.feedback`` (``{modality: alpha}``; empty: the checkpoint's rates)."""
    return {str(k): float(v) for k, v in (eval_cfg.get("feedback") or {}).items() if v is not None}


def _check(cond: bool, key: str, expected: str, found) -> None:
    if not cond:
        raise ConfigError(f"{key}: expected {expected}, got {found!r}")


def _validate_expert(overrides) -> None:
    """``collect.expert``: names and types of :class:`envs.expert.ExpertConfig` fields."""
    import dataclasses

    from envs.expert import STROKE_PATTERNS, ExpertConfig

    defaults = ExpertConfig()
    choices = {"rim_direction": ((-1, 0, 1), "-1, 0 (drawn) or 1"),
               "stroke_pattern": (STROKE_PATTERNS, f"one of {list(STROKE_PATTERNS)}")}
    names = sorted(f.name for f in dataclasses.fields(ExpertConfig))
    number = lambda v: isinstance(v, (int, float)) and not isinstance(v, bool)  # noqa: E731
    overrides = OmegaConf.to_container(overrides, resolve=True) if OmegaConf.is_config(overrides) else dict(overrides or {})
    for key, value in overrides.items():
        _check(key in names, "collect.expert", f"fields of envs.expert.ExpertConfig ({', '.join(names)})", key)
        default, where = getattr(defaults, key), f"collect.expert.{key}"
        if isinstance(default, tuple):
            ok = isinstance(value, (list, tuple)) and len(value) == len(default) and all(map(number, value))
            _check(ok, where, f"a list of {len(default)} numbers", value)
        elif isinstance(default, bool):
            _check(isinstance(value, bool), where, "true or false", value)
        elif isinstance(default, str):
            _check(isinstance(value, str), where, "a string", value)
        else:
            _check(number(value), where, "a number", value)
        if key in choices:
            _check(value in choices[key][0], where, choices[key][1], value)


def validate(cfg: DictConfig) -> None:
    """Range checks the schema's types cannot express; raises ConfigError naming the key."""
    from egg_agent.policy.config import POLICY_NAMES, validate_policy
    from egg_agent.policy.config import validate as validate_model

    t = cfg.train
    for s in t.stages:
        _check(s in STAGES, "train.stages", f"a subset of {list(STAGES)}", s)
    for key in ("cae_epochs", "mtrnn_epochs", "checkpoint_every", "log_every", "threads", "cae_batch_size",
                "cae_frame_stride"):
        _check(t[key] >= (0 if key.endswith("epochs") else 1), f"train.{key}", "a positive integer", t[key])
    for key in ("cae_checkpoint_every", "cae_log_every"):
        _check(t[key] is None or t[key] >= 1, f"train.{key}", "a positive integer or null", t[key])
    _check(t.cae_threads >= 0, "train.cae_threads", "an integer >= 0 (0: all cores)", t.cae_threads)
    _check(t.input_noise >= 0, "train.input_noise", "a number >= 0 (0: off)", t.input_noise)
    for k, v in (t.input_noise_by_modality or {}).items():
        _check(k in LOSS_WEIGHT_KEYS, "train.input_noise_by_modality", f"keys from {list(LOSS_WEIGHT_KEYS)}", k)
        _check(v >= 0, f"train.input_noise_by_modality.{k}", "a number >= 0", v)
    _check(0 <= t.val_fraction < 0.5, "train.val_fraction", "a number in [0, 0.5) (0: off)", t.val_fraction)
    _check(t.val_every >= 1, "train.val_every", "a positive integer", t.val_every)
    _check(t.weight_decay >= 0, "train.weight_decay", "a number >= 0 (0: off)", t.weight_decay)
    _check(t.motor_target in MOTOR_TARGETS, "train.motor_target", f"one of {list(MOTOR_TARGETS)}", t.motor_target)
    for key in ("lr", "cae_lr"):
        _check(t[key] > 0, f"train.{key}", "a positive number", t[key])
    _check(t.logger in LOGGERS, "train.logger", f"one of {list(LOGGERS)}", t.logger)
    pr = cfg.probe
    for tg in pr.targets:
        _check(tg in PROBE_TARGETS, "probe.targets", f"a subset of {list(PROBE_TARGETS)}", tg)
    _check(pr.alpha > 0, "probe.alpha", "a positive number", pr.alpha)
    _check(pr.folds >= 2, "probe.folds", "an integer >= 2", pr.folds)
    _check(pr.end_steps >= 1, "probe.end_steps", "a positive integer", pr.end_steps)
    _check(0 < pr.done_threshold <= 1, "probe.done_threshold", "a number in (0, 1]", pr.done_threshold)
    bc = cfg.bench
    _check(bc.cae_image_size >= 8 and bc.cae_image_size % 8 == 0, "bench.cae_image_size",
           "a positive multiple of 8", bc.cae_image_size)
    _check(bc.cae_batch >= 2, "bench.cae_batch", "an integer >= 2 (the latent batch norm)", bc.cae_batch)
    _check(bc.cae_steps >= 1, "bench.cae_steps", "a positive integer", bc.cae_steps)
    from envs.expert import PHASES

    for k, v in (t.phase_weights or {}).items():
        _check(k in PHASES, "train.phase_weights", f"keys from {list(PHASES)}", k)
        _check(v >= 0, f"train.phase_weights.{k}", "a number >= 0", v)
    _check(not (t.phase_weights and "dagger" in t.stages and t.dagger.rounds > 0), "train.phase_weights",
           "{} with train.dagger (the mtrnn stage's demos only, for now)", dict(t.phase_weights or {}))
    _check(t.end_hold_steps >= 0, "train.end_hold_steps", "an integer >= 0 (0 = off)", t.end_hold_steps)
    _check(t.exit_lead_steps >= 1, "train.exit_lead_steps", "a positive integer", t.exit_lead_steps)
    xr = t.exit_relabel
    _check(xr.trials >= 0, "train.exit_relabel.trials", "an integer >= 0 (0: off)", xr.trials)
    _check(xr.workers >= 1, "train.exit_relabel.workers", "a positive integer", xr.workers)
    _check(0.0 < xr.doneness <= 1.0, "train.exit_relabel.doneness", "a doneness in (0, 1]", xr.doneness)
    _check(xr.rounds >= 1 and 100 + xr.rounds * xr.trials <= 1000, "train.exit_relabel.rounds",
           "a positive integer with 100 + rounds * trials <= 1000 (the validation seeds of one training seed)",
           xr.rounds)
    _check(xr.rule in EXIT_RELABEL_RULES, "train.exit_relabel.rule", f"one of {list(EXIT_RELABEL_RULES)}", xr.rule)
    _check(not (xr.trials and not cfg.model.exit_flag), "train.exit_relabel.trials",
           "0 without model.exit_flag (it refits the exit detector)", xr.trials)
    for k, v in (t.loss_weights or {}).items():
        _check(k in LOSS_WEIGHT_KEYS, "train.loss_weights", f"keys from {list(LOSS_WEIGHT_KEYS)}", k)
        _check(v >= 0, f"train.loss_weights.{k}", "a number >= 0", v)
    from egg_agent.policy.config import MODALITY_ORDER

    for k, v in (t.modality_dropout or {}).items():
        _check(k in MODALITY_ORDER, "train.modality_dropout", f"keys from {MODALITY_ORDER}", k)
        _check(not isinstance(v, bool) and 0.0 <= v <= 1.0, f"train.modality_dropout.{k}", "a probability in [0, 1]", v)
        _check(k in cfg.model.modalities, f"train.modality_dropout.{k}",
               f"a modality of the model (model.modalities: {list(cfg.model.modalities)})", k)
    dg = t.dagger
    _check(dg.rounds >= 0, "train.dagger.rounds", "an integer >= 0 (0: off)", dg.rounds)
    _check(len(dg.beta) >= 1 and all(0.0 <= b <= 1.0 for b in dg.beta), "train.dagger.beta",
           "a non-empty list of numbers in [0, 1]", list(dg.beta))
    for key in ("trials", "epochs", "workers"):
        _check(dg[key] >= 1, f"train.dagger.{key}", "an integer >= 1", dg[key])
    _check(dg.cae_epochs >= 0, "train.dagger.cae_epochs", "an integer >= 0 (0: off)", dg.cae_epochs)
    _check(dg.exit_from in ("expert", "policy"), "train.dagger.exit_from", "'expert' or 'policy'", dg.exit_from)
    _check(dg.exit_from == "expert" or cfg.model.exit_flag, "train.dagger.exit_from",
           "'expert' without model.exit_flag (the policy has no exit flag to follow)", dg.exit_from)
    _check(t.select.every >= 0, "train.select.every", "an integer >= 0 (0: off)", t.select.every)
    for key in ("trials", "workers"):
        _check(t.select[key] >= 1, f"train.select.{key}", "an integer >= 1", t.select[key])
    _check(len(t.select.stages) >= 1 and all(s in ("policy", "dagger") for s in t.select.stages),
           "train.select.stages", "a non-empty list of 'policy' and 'dagger'", list(t.select.stages))
    _check(not t.select.every or "policy" in t.select.stages or "dagger" in t.stages, "train.select.stages",
           "'policy' among them where train.stages has no dagger stage (nothing would be selected)",
           list(t.select.stages))
    c = cfg.collect
    _check(c.trials >= 1, "collect.trials", "an integer >= 1", c.trials)
    _check(c.workers >= 1, "collect.workers", "an integer >= 1", c.workers)
    _check(c.mode in ("expert", "replay", "random"), "collect.mode", "one of ['expert', 'replay', 'random']", c.mode)
    _check(c.frames_per_worker >= 1, "collect.frames_per_worker", "an integer >= 1", c.frames_per_worker)
    _check(c.command_noise >= 0, "collect.command_noise", "a number >= 0 (rad)", c.command_noise)
    _check(0 <= c.command_noise_corr < 1, "collect.command_noise_corr", "a number in [0, 1)", c.command_noise_corr)
    _check(len(c.random_duration) == 2 and 1 <= c.random_duration[0] <= c.random_duration[1],
           "collect.random_duration", "[lo, hi] steps with 1 <= lo <= hi", list(c.random_duration))
    _validate_expert(c.expert)
    e = cfg.eval
    _check(e.trials >= 1, "eval.trials", "an integer >= 1", e.trials)
    _check(e.safety.max_step_rad >= 0, "eval.safety.max_step_rad", "a number >= 0 (0: no limit)", e.safety.max_step_rad)
    _check(e.workers >= 1, "eval.workers", "an integer >= 1", e.workers)
    _check(e.checkpoint_choice in ("selected", "final"), "eval.checkpoint_choice", "'selected' or 'final'",
           e.checkpoint_choice)
    from egg_agent.policy.ensemble import ENSEMBLE_MODES

    _check(e.ensemble_mode in ENSEMBLE_MODES, "eval.ensemble_mode", f"one of {list(ENSEMBLE_MODES)}", e.ensemble_mode)
    _check(e.takeover_step is None or e.takeover_step >= 0, "eval.takeover_step", "an integer >= 0 or null",
           e.takeover_step)
    _check(e.exit_threshold is None or 0.0 < e.exit_threshold < 1.0, "eval.exit_threshold",
           "a probability in (0, 1) or null (as trained)", e.exit_threshold)
    _check(e.exit_oracle is None or 0.0 < e.exit_oracle <= 1.0, "eval.exit_oracle", "a doneness in (0, 1] or null",
           e.exit_oracle)
    from egg_agent.rollout.faults import parse_faults

    parse_faults(e.faults)
    for k, v in feedback_overrides(e).items():
        _check(0.0 <= v <= 1.0, f"eval.feedback.{k}", "a number in [0, 1] or null (the checkpoint's rate)", v)
    validate_model(cfg.model)
    validate_policy(cfg.policy)
    if cfg.policy.name != "mtrnn":  # options of the MTRNN's training loop that the other policies' loop lacks
        for key, on in (("modality_dropout", bool(t.modality_dropout)), ("input_noise_by_modality", bool(t.input_noise_by_modality)),
                        ("loss_weights", bool(t.loss_weights)), ("phase_weights", bool(t.phase_weights)),
                        ("val_fraction", t.val_fraction > 0),
                        ("weight_decay", t.weight_decay > 0)):
            _check(not on, f"train.{key}", f"its default with policy={cfg.policy.name} (an MTRNN-only option; "
                   f"policy.{cfg.policy.name} has its own weight_decay)" if key == "weight_decay" else
                   f"its default with policy={cfg.policy.name} (an MTRNN-only option for now)", t[key])
    bp = cfg.bench.by_policy
    for p in bp.policies:
        _check(p in POLICY_NAMES, "bench.by_policy.policies", f"names from {list(POLICY_NAMES)}", p)
    for key in ("episodes", "steps", "epochs", "policy_steps"):
        _check(bp[key] >= (2 if key == "steps" else 1), f"bench.by_policy.{key}", "a positive integer (steps >= 2)", bp[key])
    if cfg.policy.name != "mtrnn":
        _check(not feedback_overrides(e), "eval.feedback",
               f"null with policy={cfg.policy.name} (Eq. 10's feedback rates are the MTRNN's)", dict(feedback_overrides(e)))
    validate_data_config(cfg.data)


def to_container(cfg) -> dict:
    return OmegaConf.to_container(cfg, resolve=True)

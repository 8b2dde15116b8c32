"""Configuration of the simulated egg-stirring task (every hyper-parameter of ``envs`` lives here).

The lead plugs :class:`EnvConfig` into the Hydra schema as the ``env`` node; ``make_egg_env(**overrides)``
accepts the same field names.  Units: metres, kilograms, seconds, newtons, degrees Celsius.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields, replace

ARM_JOINTS = (
    "shoulder_yaw",
    "shoulder_pitch",
    "upper_arm_roll",
    "elbow",
    "forearm_roll",
    "wrist_pitch",
    "wrist_yaw",
)
TACTILE_NAMES = ("index", "middle", "ring", "palm")


@dataclass
class EnvConfig:
    """All knobs of the egg task (defaults: one episode of a few hundred 2.5 Hz steps)."""

    # --- episode / control -------------------------------------------------------------------------
    control_period_s: float = 0.4
    """Nominal wall period of one control step (the paper's 2.5 Hz); the thermal model advances this much
    (times ``cook_speed``) per step."""
    sim_seconds_per_step: float = 0.2
    """Physics time simulated per control step (arm motion, egg flow).  Smaller than the control period
    keeps an episode cheap; the arm servo still settles within it."""
    cook_speed: float = 1.0
    """Scale of the thermal/doneness/burn clock (heat-transfer seconds per nominal second)."""
    time_limit_steps: int = 600
    """Episode truncation (timeout) in control steps."""
    home_hold_steps: int = 5
    """Steps the arm must stay at the home pose (after having left it) to end the episode."""
    home_tolerance_rad: float = 0.08
    """Max |q - home| (per joint) counted as "at home"."""
    home_leave_rad: float = 0.25
    """The arm has "left home" once some joint is this far from home."""
    min_steps_before_home_end: int = 10
    home_qpos: tuple = (0.0, -0.70, 0.0, 1.30, 0.0, 1.25, 0.0)
    """Fixed initial/final arm pose (rad)."""
    home_noise_rad: float = 0.02
    """Uniform per-joint noise of the initial arm pose (per-episode randomness)."""

    # --- physics -----------------------------------------------------------------------------------
    timestep: float = 0.01
    solver: str = "CG"
    cone: str = "elliptic"
    iterations: int = 10
    ls_iterations: int = 5
    particle_condim: int = 3
    bond_check_every: int = 2
    """Physics steps between bond-force checks (bonds break within a control step)."""

    # --- scene geometry ----------------------------------------------------------------------------
    pan_center: tuple = (0.42, 0.0)
    pan_radius: float = 0.12
    pan_floor_z: float = 0.02
    pan_wall_height: float = 0.045
    pan_wall_segments: int = 24
    shoulder_pos: tuple = (0.0, -0.24, 0.40)
    camera_pos: tuple = (-0.02, 0.04, 0.70)
    camera_lookat: tuple = (0.38, -0.06, 0.0)
    camera_fovy: float = 50.0
    render_height: int = 192
    render_width: int = 192
    image_size: int = 128
    render_images: bool = True
    """False: the camera is not rendered and both image observations are black frames, for runs where nothing
    looks at them (the scripted expert's and random baselines; rendering is ~15% of a 64 px step)."""
    trim_margin: float = 0.01
    """Extra margin (m) around the pan rim for the trimmed crop."""

    # --- arm ---------------------------------------------------------------------------------------
    kp: tuple = (200.0, 200.0, 80.0, 150.0, 30.0, 30.0, 20.0)
    joint_damping: tuple = (20.0, 20.0, 8.0, 12.0, 2.0, 2.0, 1.5)
    joint_armature: tuple = (0.1, 0.1, 0.05, 0.05, 0.01, 0.01, 0.01)
    torque_limit: tuple = (40.0, 40.0, 15.0, 30.0, 10.0, 10.0, 8.0)
    """Safety limits (N m): any |joint torque| above ends the episode ("torque-limit")."""
    actuator_force_range_factor: float = 3.0
    """Actuator saturation as a multiple of the safety limit (so the limit can be exceeded)."""
    torque_limit_substeps: int = 3
    """Consecutive bond-check chunks over the limit needed for a safety stop (filters impact spikes)."""

    # --- egg particles -----------------------------------------------------------------------------
    n_particles: int = 120
    particle_radius: float = 0.0095
    particle_mass: float = 0.0015
    pour_radius: float = 0.085
    """Radius of the blob the egg is poured into (centre randomised per seed)."""
    pour_offset_max: float = 0.04
    raw_friction: float = 0.05
    set_friction: float = 0.6
    cooked_friction: float = 0.4
    raw_damping: float = 0.0005
    set_damping: float = 0.02
    cooked_damping: float = 0.01

    # --- thermodynamics (per nominal second, scaled by cook_speed) --------------------------------
    initial_temp: float = 20.0
    initial_temp_jitter: float = 4.0
    """Per-episode uniform offset of the egg's initial temperature (deg C)."""
    ambient_temp: float = 25.0
    floor_transfer: float = 0.02
    """Heat-transfer rate pan floor -> touching particle (1/s)."""
    conduction: float = 0.02
    """Heat-transfer rate between touching particles (1/s per neighbour)."""
    heat_transfer_jitter: float = 0.3
    """Relative per-episode jitter of ``floor_transfer`` and ``conduction`` together (how much oil, how the
    egg was beaten): the strongest lever on how long the egg takes (a 0.7x transfer takes ~30% longer), so
    an episode's timing cannot be known in advance."""
    air_loss: float = 0.002
    hot_spot_amplitude: float = 0.12
    """Relative amplitude of per-seed hot spots of the pan floor temperature."""
    hot_spots: int = 2
    hot_spot_sigma: float = 0.05
    rim_cooling: float = 0.20
    """Relative floor-temperature drop at the rim (the flame heats the middle): egg pushed against the wall,
    where the turner reaches badly, cooks and browns more slowly there."""
    heat_jitter: float = 0.03
    """Relative per-episode jitter of the heat setting."""
    set_temp: float = 62.0
    cook_temp_span: float = 40.0
    cook_rate: float = 0.015
    """Doneness rate (1/s) at set_temp + cook_temp_span; doneness integrates max(0,T-set)/span."""
    cook_rate_jitter: float = 0.25
    """Relative per-episode jitter of ``cook_rate`` (eggs differ in size, freshness and how well they were
    beaten): the moment the egg is done differs between episodes of one condition, so the stirrer has to
    watch the egg (an open-loop replay of another episode stops too early)."""
    cook_doubling_temp: float = 20.0
    """The doneness rate doubles every this many deg C above ``cook_ref_temp`` (egg proteins set faster when
    hotter; this is what makes 190 deg C cook clearly faster than 180)."""
    cook_ref_temp: float = 120.0
    sticky_doneness: float = 0.25
    """Doneness above which egg is "setting" (sticky, bonds form)."""
    cooked_doneness: float = 0.7
    """Doneness above which egg is cooked (firm, no new bonds); success needs every particle above it."""
    dwell_rate: float = 0.016
    """Rate at which a set particle resting on the floor accumulates bottom heat exposure (1/s, at heat 190)."""
    dwell_relief: float = 0.5
    """Fraction of exposure removed when the particle is moved by >= move_relief_dist in one step."""
    move_relief_dist: float = 0.012
    dwell_decay: float = 0.05
    """Exposure decay rate (1/s) while off the floor."""
    burn_exposure: float = 1.0
    """Exposure above which burn accumulates."""
    burn_rate: float = 0.05
    """Burn rate (1/s) per unit exposure above burn_exposure; a particle with burn >= 1 is burnt."""
    heat_ref: float = 190.0

    # --- bonds -------------------------------------------------------------------------------------
    bond_pool: int = 0
    """Number of connect constraints declared (0: n_particles + pieces, a spanning forest needs < N)."""
    bond_touch_tol: float = 0.15
    """Particles closer than (r1 + r2) * (1 + tol) count as touching."""
    bond_break_strain_set: float = 0.6
    """A setting (sticky, stretchy) bond breaks when its stretch (constraint violation) exceeds this many
    particle radii."""
    bond_break_strain_cooked: float = 0.3
    """A bond between two cooked (firm, fragile) particles breaks above this stretch (particle radii)."""
    blade_cuts_cooked: bool = True
    """Cooked bonds whose centre line the turner blade crosses break (the blade cuts through)."""
    blade_cut_margin: float = 0.002
    """Extra half-thickness (m) of the blade slab for the cut test."""
    bond_solref: tuple = (0.02, 1.0)
    bond_cooldown_steps: int = 3
    """Control steps during which a particle whose bond broke cannot bond again."""
    max_block_cm: float = 15.0
    pushed_out_tolerance: int = 0
    """Pushed-out particles tolerated before "push-out" is a failure reason."""

    # --- tactile -----------------------------------------------------------------------------------
    tactile_grip: tuple = (0.6, 0.5, 0.4, 0.8)
    """Baseline grip forces (N) of index, middle, ring, palm."""
    tactile_gain: float = 1.0
    tactile_noise: float = 0.01
    """Std of Gaussian sensor noise on the tactile pads (N), from the task's RandomState."""
    torque_noise: float = 0.02
    """Std of Gaussian sensor noise on the joint torques (N m)."""

    # --- ingredient (filled by make_egg_env from envs.ingredients) ----------------------------------
    ingredient: str = "plain"
    heat: float = 190.0
    extra: dict = field(default_factory=dict)

    def replace(self, **kw) -> EnvConfig:
        names = {f.name for f in fields(self)}
        bad = sorted(set(kw) - names)
        if bad:
            raise TypeError(f"unknown EnvConfig field(s): {bad}; known: {sorted(names)}")
        return replace(self, **kw)

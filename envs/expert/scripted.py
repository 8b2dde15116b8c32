"""The privileged scripted expert of the egg-stirring task (the paper's teleoperating human, scripted).

The expert reads the egg's privileged state through :class:`envs.physics.EggPhysics` accessors (per-particle
doneness, temperature, bottom-heat exposure, burn, bonds/blocks, positions; the turner tip), plans
turner-tip motions in Cartesian space and solves inverse kinematics (:mod:`envs.ik`) for the 7 target joint
angles. Its decisions follow the egg, so its timing differs with heat, ingredient and seed:

====  ==========  ==================================================================================
id    phase       what the turner does
====  ==========  ==================================================================================
0     approach    from the home pose down into the pan
1     rim         circles along the rim (loosens the edge of the poured egg)
2     stir        while the egg is raw: sweeps through the thickest (stacked) part towards the emptiest
                  side, so every particle meets the hot floor
3     flip        once the egg sets: ploughs through the most exposed / hottest / most cooked spots,
                  face first, towards the pan's inside (moves them off their hot spot); every
                  ``scoop_every``-th one is a scoop with a lift
4     cut         when a block grows too long (``cut_block_cm`` once mostly cooked): a pass across the
                  longest block near its middle, edge first where the blade's edge crosses it
5     return      everything cooked (doneness >= cooked + margin), no block longer than
                  ``done_block_cm`` and no burn predicted on the way home: lift and go home; once
                  cooked for ``finish_patience`` steps, blocks up to ``done_block_late_cm`` do, whatever
                  the burn prediction (waiting only burns more)
6     hold        at the home pose (the task ends the episode after ``home_hold_steps``)
====  ==========  ==================================================================================

With ``stroke_pattern="rose"`` phases 2-4 are replaced by one regular pattern: half petals of a rose curve,
in from a tip to the pan centre and out to the next tip (by default the same rose every time;
``rose_precession_deg`` turns it after every rose), phase ``stir`` while the egg is mostly raw, ``flip``
afterwards; the egg's state then decides only when to go home (phase 5), and only at the centre. It is the pattern for
behaviour cloning: where an adaptive stroke goes depends on privileged state the camera shows only roughly.

Safety: blade points below the rim stay inside the pan wall (blade geometry read from the compiled model),
joint commands change by at most ``max_joint_step`` per step, IK is local (small steps from the current
command: no jumps between arm configurations), and the expert eases off upwards when a joint torque nears
its safety limit. By default the IK is position-only (``orient_blade=False``): the blade keeps the
orientation the arm gives it and the planner pushes along the blade's current face normal.

Per-episode randomness (from the episode seed): initial pause, where the approach meets the rim, number and
direction of rim circles, sweep speed, path jitter, the choice among near-equal targets, the margins of the
decision thresholds. ``approach_angle_deg`` / ``rim_direction`` / ``rim_circles`` narrow the start's choices
(none of them is visible in the observations) for demos meant for behaviour cloning.

``ExpertTransform`` runs the expert inside a TorchRL env (e.g. in collector worker processes): after every
reset/step it writes ``("expert", "action")`` float32 [7] and ``("expert", "phase")`` int64 [] computed from
``env.physics``; :func:`expert_policy` copies the former to ``"action"``.
"""

from __future__ import annotations

import dataclasses
import math
import os
from dataclasses import dataclass, field

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
import torch  # noqa: E402
from tensordict import TensorDictBase  # noqa: E402
from torchrl.data import Bounded, Unbounded  # noqa: E402
from torchrl.envs import Transform  # noqa: E402

from envs import ik  # noqa: E402


def blade_geometry(physics) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """From the compiled model: (corners [8, 3], sample points [42, 3], blade direction [3]) of the
    ``turner_blade`` box in the ``turner_tip`` site's frame (constant: the same body)."""
    import mujoco

    m, d = physics.model, physics.data
    gid = mujoco.mj_name2id(m.ptr, mujoco.mjtObj.mjOBJ_GEOM, "turner_blade")
    sid = mujoco.mj_name2id(m.ptr, mujoco.mjtObj.mjOBJ_SITE, "turner_tip")
    Rg, pg = d.geom_xmat[gid].reshape(3, 3), d.geom_xpos[gid]
    Rs, ps = d.site_xmat[sid].reshape(3, 3), d.site_xpos[sid]
    size = m.geom_size[gid]

    def local(sxs, sys_, szs):
        pts = np.array([pg + Rg @ (np.array([sx, sy, sz]) * size) for sx in sxs for sy in sys_ for sz in szs])
        return (pts - ps) @ Rs

    corners = local((-1, 1), (-1, 1), (-1, 1))
    samples = local(np.linspace(-1, 1, 7), (-1, 0, 1), (-1, 1))
    # from the blade's root to its tip: towards the site
    direction = Rs.T @ Rg[:, 0]
    if (corners.mean(0) @ direction) > 0:
        direction = -direction
    return corners, samples, direction


PHASES = ("approach", "rim", "stir", "flip", "cut", "return", "hold")
STROKE_PATTERNS = ("adaptive", "rose")
"""Values of :attr:`ExpertConfig.stroke_pattern`."""
PHASE_ID = {name: i for i, name in enumerate(PHASES)}


@dataclass
class ExpertConfig:
    """Knobs of the scripted expert (lengths in m, angles in rad, times in control steps)."""

    # --- motion ---------------------------------------------------------------------------------
    speed: float = 0.022
    """Max tip travel per control step (m) in the pan."""
    speed_jitter: float = 0.2
    """Relative per-episode jitter of ``speed``."""
    transit_speed: float = 0.03
    """Max tip travel per step while lifted (m)."""
    max_turn: float = 0.15
    """Max change of the blade heading per step (rad)."""
    heading_slack: float = 0.6
    """Blade headings this close (rad) to the best one count as equally good (the nearest to the current
    heading is taken: fewer wrist turns)."""
    max_joint_step: float = 0.1
    """Max change of any joint command per step (rad): keeps the servo torques under the safety limits."""
    stir_height: float = 0.003
    """Height of the blade's lowest corner above the pan floor while sweeping (m)."""
    lift_height: float = 0.055
    """Tip height above the floor when moving between sweeps (m)."""
    flip_lift: float = 0.04
    """Tip height above the floor at the end of a scoop (m)."""
    wall_margin: float = 0.01
    """Blade points below the rim (plus ``rim_margin``) stay this far inside the pan wall (m)."""
    rim_margin: float = 0.004
    """Blade points this far above the rim may reach over the wall (m)."""
    reach_margin: float = 0.03
    """Tip targets stay this far inside the pan wall (m): the blade is 7 cm wide."""
    path_jitter: float = 0.006
    """Std of the per-waypoint position jitter (m)."""
    lag_tolerance: float = 0.035
    """The command waits while the real tip lags further behind it than this (m)."""
    home_speed: float = 0.09
    """Max joint travel per step on the way home (rad)."""
    waypoint_timeout: int = 10
    """Steps after which an unreached waypoint is dropped."""
    torque_backoff: float = 0.55
    """Joint torque (fraction of its safety limit) above which the expert eases the turner upwards."""
    backoff_lift: float = 0.01
    """Lift per step while easing off (m)."""
    stuck_steps: int = 4
    """Steps of lagging behind the command after which the expert lifts the turner and re-plans."""
    approach_steps: tuple = (6, 12)
    """Range of the number of steps to go from home into the pan."""
    start_pause: tuple = (0, 4)
    """Range of the initial pause (steps) before moving."""

    # --- behaviour ------------------------------------------------------------------------------
    rim_circles: tuple = (1, 2)
    """Range of the number of rim circles at the start."""
    rim_direction: int = 0
    """Direction of the rim circles: +1 counter-clockwise, -1 clockwise (seen from above), 0 drawn per episode."""
    approach_angle_deg: tuple = (0.0, 360.0)
    """Range of the angle (deg, around the pan centre, 0 = +x) where the approach reaches the rim circle:
    the full circle varies the demos most; a narrow range gives the consistent start a behaviour-cloning
    policy can learn (which start it should pick is not visible in the observations)."""
    rim_points: int = 14
    """Waypoints per rim circle."""
    rim_margin_in: float = 0.04
    """Tip distance from the pan wall on the rim circles (m)."""
    stir_len: float = 0.14
    """Length of a stirring sweep (m)."""
    push_spread: float = 0.35
    """Jitter (rad) of push directions around the blade's face normal (position-only mode)."""
    flip_len: float = 0.07
    """Length of a scoop (m)."""
    flip_candidates: int = 20
    """The flip target is drawn among this many most exposed / hottest particles."""
    low_edge_aim: float = 0.6
    """Flip strokes aim this fraction of the way from the tip to the blade's lowest corner at the target
    (where the arm cannot level the blade, only its low end reaches the egg)."""
    scoop_every: int = 4
    """Every ``scoop_every``-th flip is a scoop with a lift; the others plough on along the floor."""
    plough_margin: float = 0.06
    """Ploughing targets stay this far inside the pan wall (m): what the blade pushes must not go over."""
    flip_fraction: float = 0.15
    """Fraction of egg particles that are set (sticky or cooked) from which on the expert flips."""
    stir_every: int = 3
    """In the flip phase, every ``stir_every``-th motion is a sweep through the least cooked part."""
    cut_block_cm: float = 10.0
    """Cut the longest block once it is longer than this (cm; the task fails above 15)."""
    done_block_cm: float = 11.5
    """Go home only when no block is longer than this (cm)..."""
    done_block_late_cm: float = 14.5
    """... or, once every particle has been cooked for ``finish_patience`` steps, than this (cm; the task
    fails above 15): past that point more cutting only exposes the egg to more heat."""
    finish_patience: int = 40
    """Steps after everything is cooked from which on ``done_block_late_cm`` applies."""
    cut_block_sticky_cm: float = 30.0
    """While most egg is still setting (cut pieces re-attach), cut only blocks longer than this (cm)."""
    cut_cooked_fraction: float = 0.6
    """Fraction of cooked egg particles from which on blocks are cut at ``cut_block_cm``."""
    urgent_exposure: float = 0.35
    """A particle's bottom-heat exposure above which relieving it comes before cutting."""
    cut_len: float = 0.16
    """Length of a cutting pass (m)."""
    done_burn: float = 0.9
    """Go home only when no particle's burn, predicted over the way home, exceeds this (burnt at 1.0).
    Burn never decreases: a particle already close to it only gets worse by waiting, so this sits just
    under 1 (the prediction includes the exposure still growing on the way home)."""
    return_steps: int = 20
    """Steps the way home takes (for that prediction)."""
    done_margin: float = 0.02
    """Go home only when every egg particle's doneness is this much above the cooked threshold."""
    threshold_jitter: float = 0.1
    """Relative per-episode jitter of ``cut_block_cm`` and ``flip_fraction``."""
    give_up_steps: int = 30
    """Go home at the latest this many steps before the time limit."""
    sync_exit: bool = True
    """Relabelling (:meth:`ScriptedExpert.sync`): when another controller has lifted the turner out of the pan
    (as high as the way home starts, or higher) while the egg is ready (or time is up), go home from there.
    Off: back down to the current stroke first, as the expert decides the exit only at the rose centre; a
    policy that leaves with the egg done is then labelled "go back in" beside the demos' "go home" at the
    same poses (the stalled exits of ``dagger_cpu``'s first runs, docs/results.md). Demos never sync."""

    stroke_pattern: str = "adaptive"
    """How the turner stirs after the rim circles: ``"adaptive"`` (the phases above: each stroke's target is
    chosen from the egg's state) or ``"rose"`` (a regular stroke pattern: petals of a rose curve through
    the pan centre, turning by ``rose_precession_deg`` per rose; the egg decides only when to go home).
    The regular pattern is for behaviour cloning: where an adaptive stroke goes depends on privileged
    state (the thickest / most exposed spot) a regression policy cannot tell apart and averages out."""
    rose_petals: int = 3
    """Petals of the rose curve r = R cos(k theta) (k odd: k petals per half turn)."""
    rose_precession_deg: float = 0.0
    """Turn (deg, in the rim circles' direction) of the pattern after every full rose.  0: the same rose
    every time, a limit cycle (measured: 8/8 expert successes on the quickstart's conditions with 0 and
    with 20; the egg moves into the gaps between petals)."""
    rose_spacing: float = 0.025
    """Waypoint spacing along the rose (m)."""

    # --- inverse kinematics ---------------------------------------------------------------------
    orient_blade: bool = False
    """Control the blade's rotation about the vertical too (face across the motion; edge-first cuts).
    Off: position-only IK, the blade keeps the orientation the arm gives it (robust: no wrist flips)."""
    ik_iters: int = 15
    ik_max_step: float = 0.04
    """Max joint change per IK iteration (rad): keeps the solution on the current arm configuration."""
    level_rolls: tuple = (0.5, 0.25, 0.0)
    """Candidate rolls (rad) about the blade axis that level the blade's edge; per blade rotation the
    largest one the arm reaches is used (measured at every reset, see ``delta_grid``)."""
    delta_grid: tuple = (-2.4, 1.0, 0.2)
    """(lo, hi, step) of the blade rotations about the world z (rad, from the neutral orientation) whose
    reachability is measured at reset by IK over the pan; the widest reachable interval is the heading
    window; other headings are taken modulo pi (two faces) and clipped into it."""
    reach_tolerance: float = 0.003
    """IK position error (m) under which a pose counts as reachable."""
    ik_fallback_error: float = 0.01
    """IK position error (m) above which the orientation target is dropped for that step."""

    def replace(self, **kw) -> ExpertConfig:
        names = {f.name for f in dataclasses.fields(self)}
        bad = sorted(set(kw) - names)
        if bad:
            raise TypeError(f"unknown ExpertConfig field(s): {bad}; known: {sorted(names)}")
        return dataclasses.replace(self, **{k: tuple(v) if isinstance(v, list) else v for k, v in kw.items()})


def expert_config(overrides: dict | None = None) -> ExpertConfig:
    return ExpertConfig().replace(**dict(overrides or {}))


def _rz(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _rx(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


@dataclass
class _Waypoint:
    xy: np.ndarray
    clearance: float
    """Height of the blade's lowest corner above the pan floor (m)."""
    delta: float
    """Blade rotation about the world z from the neutral orientation (rad, within the measured window)."""
    lifted: bool = False


@dataclass
class _Plan:
    phase: str
    points: list = field(default_factory=list)


class ScriptedExpert:
    """Privileged scripted expert.  ``reset(physics, seed)`` once per episode, then ``act(physics)`` every
    control step returns ``(q_target[7], phase_id)``."""

    def __init__(self, cfg: ExpertConfig | None = None):
        self.cfg = cfg or ExpertConfig()
        self.rng = np.random.default_rng(0)

    # ------------------------------------------------------------------ episode
    def reset(self, physics, seed: int, home_qpos=None) -> None:
        cfg = self.cfg
        self.rng = rng = np.random.default_rng(np.random.SeedSequence([int(seed) & 0xFFFFFFFF, 0xE66]))
        self.t = 0
        self.home = np.asarray(physics.cfg.home_qpos if home_qpos is None else home_qpos, float)
        self.time_limit = int(physics.cfg.time_limit_steps)
        jit = lambda: 1.0 + cfg.threshold_jitter * rng.uniform(-1, 1)  # noqa: E731
        self.speed = cfg.speed * (1.0 + cfg.speed_jitter * rng.uniform(-1, 1))
        self.cut_block_cm = cfg.cut_block_cm * jit()
        self.flip_fraction = cfg.flip_fraction * jit()
        self.pause = int(rng.integers(cfg.start_pause[0], cfg.start_pause[1] + 1))
        self.rim_left = int(rng.integers(cfg.rim_circles[0], cfg.rim_circles[1] + 1))
        flip = rng.uniform() < 0.5  # drawn whatever rim_direction is: the later draws stay the same
        self.rim_dir = float(cfg.rim_direction) if cfg.rim_direction else (1.0 if flip else -1.0)
        self.n_motions = 0
        self.n_flips = 0
        self.backoffs = 0
        self.cooked_since = None
        self.exit_command: bool | None = None  # :meth:`command_exit`: None = the egg decides the exit
        self.q_cmd = physics.arm_qpos()
        c = physics.pan_centre()
        self.floor_z = float(c[2])
        self.centre = c[:2].copy()
        self.radius = physics.pan_radius()
        self.rim_z = physics.pan_rim_height()
        # neutral blade orientation: position-only IK at the pan centre
        # blade geometry relative to the tip site, from the compiled model (the turner is one body)
        self.blade_corners, self.blade_samples, self.blade_dir = blade_geometry(physics)
        self.q_neutral = ik.solve(physics, np.array([c[0], c[1], self.floor_z + 0.02]), None, self.home, iters=200)
        _, self.R0 = ik.fk(physics, self.q_neutral)
        self._measure_reach(physics)
        b = self.R0 @ self.blade_dir  # where the blade tip points (the blade is pitched 30 deg in the hand)
        self.h0 = math.atan2(b[1], b[0])
        self.xy_cmd = self.centre.copy()
        self.clear_cmd = cfg.lift_height
        self.delta_cmd = 0.0
        self.plan = _Plan("approach", [])
        self.wp_steps = 0
        self.lag_steps = 0
        self._plan_approach(physics)

    def _measure_reach(self, physics) -> None:
        """Which blade rotations (and edge-levelling rolls) the arm reaches over the pan, by IK."""
        cfg = self.cfg
        lo, hi, st = cfg.delta_grid
        self.grid = np.arange(lo, hi + 1e-9, st)
        self.grid_roll = np.zeros(len(self.grid))
        ok = np.zeros(len(self.grid), bool)
        if not cfg.orient_blade:
            self.window = (float(self.grid[0]), float(self.grid[-1]))
            return
        r = 0.6 * (self.radius - cfg.reach_margin)
        pts = [self.centre, self.centre + [-r, 0.0], self.centre + [r, 0.0], self.centre + [0.0, r],
               self.centre + [0.0, -r]]
        for k, dl in enumerate(self.grid):
            for beta in cfg.level_rolls:
                rot = _rz(dl) @ self.R0 @ _rx(beta)
                z = self._tip_z(rot, cfg.stir_height)
                good = True
                for p in pts:
                    _, info = ik.solve(physics, np.array([p[0], p[1], z]), rot, self.q_neutral, iters=60,
                                       return_info=True)
                    if info["pos_err"] > cfg.reach_tolerance or info["rot_err"] > 0.05:
                        good = False
                        break
                if good:
                    ok[k], self.grid_roll[k] = True, beta
                    break
        # widest contiguous reachable interval (fallback: the neutral orientation only)
        best, cur = (0, 0), None
        for k in range(len(ok) + 1):
            if k < len(ok) and ok[k]:
                cur = k if cur is None else cur
            elif cur is not None:
                if k - cur > best[1] - best[0]:
                    best = (cur, k)
                cur = None
        if best[1] > best[0]:
            self.window = (float(self.grid[best[0]]), float(self.grid[best[1] - 1]))
        else:
            self.window = (0.0, 0.0)

    # ------------------------------------------------------------------ geometry helpers
    def _delta_for(self, heading: float, mod_pi: bool = True, prefer: float | None = None) -> float:
        """Blade rotation about the world z (clipped into the measured window) that points the blade tip
        closest to ``heading`` (or its opposite when ``mod_pi``: pushing and cutting work either way).
        Among candidates within ``heading_slack`` of the best, the one nearest ``prefer`` wins."""
        lo, hi = self.window
        d = _wrap(heading - self.h0)
        cands = [d, d - 2 * math.pi, d + 2 * math.pi]
        if mod_pi:
            cands += [d - math.pi, d + math.pi]
        clipped = [min(max(dd, lo), hi) for dd in cands]
        err = np.array([abs(dd - cl) for dd, cl in zip(cands, clipped)])
        if prefer is None:
            return clipped[int(np.argmin(err))]
        ok = np.flatnonzero(err <= err.min() + self.cfg.heading_slack)
        return clipped[int(min(ok, key=lambda k: abs(clipped[k] - prefer)))]

    def _rot(self, delta: float) -> np.ndarray:
        """Blade orientation for the rotation ``delta``: the neutral orientation turned about the world z,
        rolled about the handle by up to ``level_roll`` (levels the blade's edge where the arm can)."""
        k = int(np.argmin(np.abs(self.grid - delta)))
        return _rz(delta) @ self.R0 @ _rx(float(self.grid_roll[k]))

    def _tip_z(self, rot: np.ndarray, clearance: float) -> float:
        """Tip height that puts the blade's lowest corner ``clearance`` above the pan floor."""
        low = float((self.blade_corners @ rot.T)[:, 2].min())
        return self.floor_z + clearance - low

    def _safe_xy(self, xy: np.ndarray, rot: np.ndarray, clearance: float) -> np.ndarray:
        """Move the tip inwards until no blade corner below the rim is closer than ``wall_margin`` to the
        pan wall (the blade reaches several cm back from the tip)."""
        cfg = self.cfg
        corners = self.blade_samples @ rot.T
        z_tip = self._tip_z(rot, clearance)
        low = corners[:, 2] + z_tip < self.rim_z + cfg.rim_margin
        if not low.any():
            return xy
        xy = np.asarray(xy, float).copy()
        lim = self.radius - cfg.wall_margin
        for _ in range(8):
            pts = xy + corners[low, :2] - self.centre
            r = np.hypot(pts[:, 0], pts[:, 1])
            k = int(np.argmax(r))
            if r[k] <= lim:
                break
            xy -= pts[k] / r[k] * (r[k] - lim + 1e-4)
        return xy

    def _clip_xy(self, xy: np.ndarray, margin: float | None = None) -> np.ndarray:
        m = self.cfg.reach_margin if margin is None else margin
        rel = np.asarray(xy, float) - self.centre
        r = float(np.hypot(*rel))
        lim = self.radius - m
        if r > lim:
            rel = rel * (lim / r)
        return self.centre + rel

    def _pt(self, xy, clearance: float, delta: float, lifted: bool = False, jitter: bool = True) -> _Waypoint:
        xy = np.asarray(xy, float)
        if jitter and self.cfg.path_jitter > 0:
            xy = xy + self.rng.normal(0.0, self.cfg.path_jitter, 2)
        return self._wp(xy, clearance, delta, lifted)

    def _wp(self, xy, clearance: float, delta: float, lifted: bool = False) -> _Waypoint:
        xy = self._safe_xy(self._clip_xy(xy), self._rot(delta), clearance)
        return _Waypoint(xy, clearance, delta, lifted)

    def _sweep(self, a, b, delta: float, phase: str, lift_end: float | None = None) -> None:
        """Lifted transit to ``a``, down, along the floor to ``b`` (optionally lifting at the end)."""
        cfg = self.cfg
        a, b = self._clip_xy(a), self._clip_xy(b)
        pts = []
        if np.linalg.norm(self.xy_cmd - a) > 0.03 or self.clear_cmd > cfg.stir_height + 0.01:
            pts.append(self._wp(self.xy_cmd, cfg.lift_height, self.delta_cmd, True))
            pts.append(self._pt(a, cfg.lift_height, delta, lifted=True))
        pts.append(self._wp(a, cfg.stir_height, delta))
        n_mid = max(1, int(np.linalg.norm(b - a) / 0.04))
        for k in range(1, n_mid + 1):
            pts.append(self._pt(a + (b - a) * k / n_mid, cfg.stir_height, delta, jitter=k < n_mid))
        if lift_end is not None:
            d = (b - a) / max(1e-9, float(np.linalg.norm(b - a)))
            pts.append(self._wp(b + 0.02 * d, lift_end, delta, True))
        self.plan = _Plan(phase, pts)

    def _blade_axes(self, physics) -> tuple[np.ndarray, np.ndarray]:
        """Horizontal unit directions of the blade's face normal and of its edge at the commanded pose."""
        R = ik.fk(physics, self.q_cmd)[1]
        out = []
        for col in (2, 1):
            v = R[:2, col].copy()
            n = float(np.linalg.norm(v))
            out.append(v / n if n > 1e-6 else np.array([1.0, 0.0]))
        return out[0], out[1]

    def _push_dirs(self, physics, spread: float | None = None) -> list:
        """Directions in which the blade pushes (face first): +-face normal, jittered."""
        cfg = self.cfg
        n, _ = self._blade_axes(physics)
        sp = cfg.push_spread if spread is None else spread
        out = []
        for sgn in (1.0, -1.0):
            a = math.atan2(sgn * n[1], sgn * n[0]) + float(self.rng.uniform(-sp, sp))
            out.append(np.array([math.cos(a), math.sin(a)]))
        return out

    def _on_floor_now(self) -> bool:
        return self.clear_cmd <= self.cfg.stir_height + 0.01

    def _plough(self, via: list, phase: str) -> None:
        """Stay on the floor and push along the polyline current -> via[0] -> via[1] ...; the blade turns
        its face across each segment (either face).  From a lifted turner: descend at the first point."""
        cfg = self.cfg
        pts = []
        cur = self.xy_cmd.copy()
        prev_delta = self.delta_cmd
        # a point the blade arrives at moving outwards stays ``plough_margin`` from the wall (what it pushes
        # must not go over); inward strokes may start right at the rim (they sweep the rim in)
        # (an outward run-up to the stroke's start is made lifted, so an inward stroke can start at the rim)
        v0 = np.asarray(via[0], float)
        lift_first = not self._on_floor_now() or (
            len(via) > 1 and float((v0 - cur) @ (v0 - self.centre)) > 0
            and float(np.linalg.norm(v0 - self.centre)) > self.radius - cfg.plough_margin)
        clipped, prev = [], cur
        for k, v in enumerate(via):
            v = np.asarray(v, float)
            outward = float((v - prev) @ (v - self.centre)) > 0 and not (k == 0 and lift_first)
            clipped.append(self._clip_xy(v, cfg.plough_margin if outward else cfg.reach_margin))
            prev = clipped[-1]
        via = clipped
        if lift_first:
            d0 = via[1] - via[0] if len(via) > 1 else via[0] - cur
            delta = self._delta_for(math.atan2(d0[1], d0[0]), prefer=prev_delta)
            pts.append(self._wp(cur, cfg.lift_height, prev_delta, True))
            pts.append(self._pt(via[0], cfg.lift_height, delta, lifted=True))
            pts.append(self._wp(via[0], cfg.stir_height, delta))
            cur, via, prev_delta = via[0], via[1:], delta
        for v in via:
            seg = v - cur
            L = float(np.linalg.norm(seg))
            if L < 1e-3:
                continue
            delta = self._delta_for(math.atan2(seg[1], seg[0]), prefer=prev_delta)
            n_mid = max(1, int(L / 0.04))
            for k in range(1, n_mid + 1):
                pts.append(self._pt(cur + seg * k / n_mid, cfg.stir_height, delta, jitter=k < n_mid))
            cur, prev_delta = v, delta
        if not pts:
            pts.append(self._wp(cur, cfg.stir_height, prev_delta))
        self.plan = _Plan(phase, pts)

    # ------------------------------------------------------------------ planners
    def _plan_approach(self, physics) -> None:
        cfg = self.cfg
        ang = self.rng.uniform(*(math.radians(a) for a in cfg.approach_angle_deg))
        start = self.centre + (self.radius - cfg.reach_margin) * np.array([math.cos(ang), math.sin(ang)])
        steps = int(self.rng.integers(cfg.approach_steps[0], cfg.approach_steps[1] + 1))
        d0 = min(max(0.0, self.window[0]), self.window[1])
        rot = self._rot(d0)
        q1 = ik.solve(physics, np.array([start[0], start[1], self._tip_z(rot, cfg.lift_height)]), rot,
                      self.q_neutral, iters=150)
        # the cosine profile's peak speed is pi/2 x the mean: keep it under max_joint_step
        span = float(np.abs(q1 - self.q_cmd).max())
        steps = max(steps, int(math.ceil(0.5 * math.pi * span / cfg.max_joint_step)))
        self.approach = dict(q0=self.q_cmd.copy(), q1=q1, steps=steps, k=0)
        self.xy_cmd = start.copy()
        self.clear_cmd = cfg.lift_height
        self.delta_cmd = d0
        self.rim_start = ang
        self.plan = _Plan("approach", [])

    def _plan_rim(self) -> None:
        cfg = self.cfg
        r = self.radius - cfg.rim_margin_in
        pts = []
        n = cfg.rim_points
        for k in range(n + 1):
            a = self.rim_start + self.rim_dir * 2 * math.pi * k / n
            xy = self.centre + r * np.array([math.cos(a), math.sin(a)])
            # blade edge along the rim: the face pushes the egg along it
            prev = pts[-1].delta if pts else self.delta_cmd
            pts.append(self._pt(xy, cfg.stir_height, self._delta_for(a + self.rim_dir * math.pi / 2, prefer=prev)))
        self.rim_left -= 1
        self.plan = _Plan("rim", pts)

    def _plan_rose(self, phase: str) -> None:
        """Half a petal of the regular pattern r = R cos(k theta) (R: ``radius - reach_margin``), on the
        floor: from a petal tip in to the pan centre, or from the centre out to the next tip; the pattern
        turns by ``rose_precession_deg`` after every ``rose_petals`` petals.  The expert decides to go home
        only at the centre (:meth:`_next_plan`): the rim circles end at a petal tip, so going home never
        starts where the pattern itself starts.  Phase ``stir`` while the egg is still mostly raw, ``flip``
        afterwards (the same motion: the phase only labels the egg's state)."""
        cfg = self.cfg
        k = int(cfg.rose_petals)
        R = self.radius - cfg.reach_margin
        h = self.n_motions - 1  # half petals done so far (n_motions counts this one)
        j = h // 2
        base = self.rim_start + self.rim_dir * math.radians(cfg.rose_precession_deg) * (j // k)
        th0 = (j % k) * math.pi / k + (h % 2) * math.pi / (2 * k)
        n = max(2, int(math.ceil(1.3 * R / cfg.rose_spacing)))  # a half petal is a little longer than R
        pts = []
        for i in range(1, n + 1):
            th = th0 + (math.pi / (2 * k)) * i / n
            r = R * math.cos(k * th)
            a = base + self.rim_dir * th
            xy = self.centre + r * np.array([math.cos(a), math.sin(a)])
            pts.append(self._pt(xy, cfg.stir_height, self.delta_cmd, jitter=i < n))
        self.plan = _Plan(phase, pts)

    def _plan_stir(self, physics, phase: str = "stir") -> None:
        """A sweep through the thickest (or least cooked) part, towards the emptiest side."""
        cfg = self.cfg
        pos = physics.particle_pos()
        inp = physics.in_pan()
        done = physics.doneness()
        egg = physics.egg_mask() & inp
        stacked = egg & ~physics.on_floor(pos)
        if phase == "stir" and stacked.sum() >= 3:
            w = stacked.astype(float)
        else:
            # the least cooked part: the particles still below cooked (not the centroid of the whole egg)
            w = egg * np.clip(physics.cfg.cooked_doneness + 0.05 - done, 0.0, None) ** 2
            if w.sum() < 1e-6:
                w = egg.astype(float)
        w = w * self.rng.uniform(0.5, 1.5, w.shape)
        if w.sum() <= 0:
            w = inp.astype(float) + 1e-9
        tgt = (pos[:, :2] * w[:, None]).sum(0) / w.sum()
        best, bdir = None, None
        if cfg.orient_blade:
            cands = []
            for k in range(8):
                ang = 2 * math.pi * k / 8 + self.rng.uniform(-0.2, 0.2)
                cands.append(np.array([math.cos(ang), math.sin(ang)]))
        else:
            cands = self._push_dirs(physics)
        for d in cands:  # towards the emptiest direction (with room inside the pan)
            end = self._clip_xy(tgt + 0.5 * cfg.stir_len * d)
            crowd = np.exp(-np.sum((pos[inp, :2] - end) ** 2, 1) / (2 * 0.03**2)).sum()
            score = crowd - 8.0 * float(np.linalg.norm(end - tgt))
            if best is None or score < best:
                best, bdir = score, d
        a = tgt - 0.5 * cfg.stir_len * bdir
        b = tgt + 0.5 * cfg.stir_len * bdir
        # the blade's face across the motion (either face); on the floor it ploughs on from where it is
        self._plough([a, b], phase)

    def _plan_flip(self, physics) -> None:
        """Scoop (blade tip first) under the hottest / most exposed / most cooked spot, then lift."""
        cfg = self.cfg
        pos = physics.particle_pos()
        egg = physics.egg_mask() & physics.in_pan()
        floor = physics.on_floor(pos)
        score = physics.exposure() + 0.3 * np.clip(physics.doneness(), 0, 1) + 0.002 * physics.temperature()
        score = np.where(egg & floor, score, -np.inf)
        if not np.isfinite(score).any():
            return self._plan_stir(physics, "flip")
        # pick among the most exposed (not always the very top one: spread the work over the pan)
        top = np.argsort(-score)[:cfg.flip_candidates]
        top = top[np.isfinite(score[top])]
        tgt = pos[int(self.rng.choice(top)), :2]
        # the blade's edge is not always level: aim its low end (not the tip) through the target
        low = self.blade_corners @ ik.fk(physics, self.q_cmd)[1].T
        tgt = tgt - cfg.low_edge_aim * low[int(np.argmin(low[:, 2])), :2]
        self.n_flips += 1
        if self.n_flips % cfg.scoop_every == 0:
            # a real flip: scoop where the blade tip points, from a short run-up, and lift
            lo, hi = self.window
            delta = float(self.rng.uniform(lo, hi)) if cfg.orient_blade else self.delta_cmd
            ang = self.h0 + delta
            d = np.array([math.cos(ang), math.sin(ang)])
            if not cfg.orient_blade:
                d = max(self._push_dirs(physics), key=lambda v: float(v @ (self.centre - tgt)))
            a = tgt - 0.45 * cfg.flip_len * d
            b = tgt + 0.55 * cfg.flip_len * d
            return self._sweep(a, b, delta, "flip", lift_end=cfg.flip_lift)
        # otherwise plough through the target and on (moves everything on the way, whole blocks too),
        # face first, towards the pan's inside
        to_c = self.centre - tgt
        dirs = self._push_dirs(physics) if not cfg.orient_blade else [d / max(1e-9, float(np.linalg.norm(d))) for d in
                                                                     [tgt - self.xy_cmd, self.rng.normal(size=2)]]
        d = max(dirs, key=lambda v: float(v @ to_c) + 0.01 * self.rng.uniform())
        via = [tgt - 0.5 * cfg.flip_len * d, tgt + 0.5 * cfg.flip_len * d]
        self._plough(via, "flip")

    def _plan_cut(self, physics, block) -> None:
        """Edge-first pass across the block, perpendicular to its longest axis, near its middle."""
        cfg = self.cfg
        p = physics.particle_pos()[block.indices, :2]
        c = p.mean(0)
        axis = np.linalg.svd(p - c, full_matrices=False)[2][0] if len(p) >= 2 else np.array([1.0, 0.0])
        proj = (p - c) @ axis
        c = c + self.rng.uniform(-0.15, 0.15) * float(proj.max() - proj.min()) * axis
        m = np.array([-axis[1], axis[0]])
        if not cfg.orient_blade:
            # the blade's edge leads when moving along it: cut along the edge if that crosses the block's
            # long axis, else plough face-first across the block's middle (cooked bonds are fragile)
            n, e = self._blade_axes(physics)
            m = e if abs(float(e @ axis)) < 0.7 else n
        a = c - 0.5 * cfg.cut_len * m
        b = c + 0.5 * cfg.cut_len * m
        # edge first: the blade tip points along the block axis, the edge moves along m
        self._sweep(a, b, self._delta_for(math.atan2(axis[1], axis[0]), prefer=self.delta_cmd), "cut")

    def _ready_to_finish(self, physics) -> bool:
        cfg = self.cfg
        egg = physics.egg_mask() & physics.in_pan()
        if not egg.any():
            return True
        if physics.doneness()[egg].min() < physics.cfg.cooked_doneness + cfg.done_margin:
            self.cooked_since = None
            return False
        if self.cooked_since is None:
            self.cooked_since = self.t
        # no particle may burn on the way home: predict its burn over the return (exposure keeps growing)
        pc = physics.cfg
        dt = pc.control_period_s * pc.cook_speed
        n = cfg.return_steps
        expo = physics.exposure()[egg] + n * dt * pc.dwell_rate * 1.5
        burn = physics.burn()[egg] + n * dt * pc.burn_rate * np.maximum(0.0, expo - pc.burn_exposure)
        late = self.t - self.cooked_since >= cfg.finish_patience
        if float(burn.max()) > cfg.done_burn and not late:  # (late: waiting only burns more)
            return False
        limit = cfg.done_block_late_cm if late else cfg.done_block_cm
        return physics.max_block_cm() <= limit

    def _time_to_finish(self, physics) -> bool:
        """Go home now: the egg is ready or the time limit is near (``give_up_steps``); after
        :meth:`command_exit`, when the exit was commanded."""
        if self.exit_command is not None:
            return self.exit_command
        return self.time_limit - self.t <= self.cfg.give_up_steps or self._ready_to_finish(physics)

    def _next_plan(self, physics) -> None:
        """Choose the next motion from the egg's state (the expert's decision rule)."""
        cfg = self.cfg
        if self.exit_command:  # the commanded exit (command_exit) comes before the rim circles too
            return self._start_return()
        if self.rim_left > 0:
            return self._plan_rim()
        at_tip = cfg.stroke_pattern == "rose" and self.n_motions % 2 == 0  # rose: go home from the centre only
        if not at_tip and self._time_to_finish(physics):
            return self._start_return()
        egg = physics.egg_mask() & physics.in_pan()
        if not egg.any():
            return self._start_return()
        done = physics.doneness()[egg]
        set_frac = float((done >= physics.cfg.sticky_doneness).mean())
        cooked_frac = float((done >= physics.cfg.cooked_doneness).mean())
        self.n_motions += 1
        if cfg.stroke_pattern == "rose":
            return self._plan_rose("stir" if set_frac < self.flip_fraction else "flip")
        if set_frac < self.flip_fraction:
            return self._plan_stir(physics)
        # burn risk first: scoop/push the most exposed part (a push moves its whole block)
        if float(physics.exposure()[egg].max()) > cfg.urgent_exposure:
            return self._plan_flip(physics)
        blocks = physics.blocks(min_size=2)
        limit = self.cut_block_cm if cooked_frac >= cfg.cut_cooked_fraction else cfg.cut_block_sticky_cm
        if blocks and blocks[0].length_cm > limit:
            return self._plan_cut(physics, blocks[0])
        if self.n_motions % cfg.stir_every == 0:
            return self._plan_stir(physics, "flip")
        return self._plan_flip(physics)

    def _start_return(self) -> None:
        """Lift (with the regular ``rose`` pattern straight up from the pan centre, where it decides to go
        home: the way home always starts from the same pose, clear of the rim), then go home in joint space."""
        self.plan = _Plan("return", [self._wp(self.xy_cmd, self._exit_clearance, self.delta_cmd, True)])

    @property
    def _exit_clearance(self) -> float:
        """Clearance (m) of the point straight above the pan centre where the way home starts."""
        return self.cfg.lift_height + 0.03

    def sync(self, physics) -> None:
        """Take the arm's actual state as the expert's own command (the relabeller: another controller --
        a learned policy -- drove the arm). The next :meth:`act` then plans from where the arm is: toward
        the current waypoint from the real tip (steering back to its path, off the wall), the egg deciding
        the strokes and the exit as always; where the arm was lifted out of the pan with the egg ready, it
        goes home from there (``sync_exit``)."""
        if self.t <= self.pause or self.plan.phase == "approach":
            return  # the approach is a fixed joint-space path from the home pose
        self.q_cmd = np.asarray(physics.arm_qpos(), float).copy()
        if self.plan.phase in ("home", "hold"):
            return
        tip = physics.turner_tip_pos()
        rot = ik.fk(physics, self.q_cmd)[1]
        self.xy_cmd = np.asarray(tip[:2], float).copy()
        clearance = float(tip[2] - self._tip_z(rot, 0.0))
        self.clear_cmd = float(np.clip(clearance, 0.0, self._exit_clearance))
        self.lag_steps = 0
        if (self.cfg.sync_exit and self.plan.phase != "return" and clearance >= self._exit_clearance
                and self._time_to_finish(physics)):
            self.plan = _Plan("return", [])  # lifted out with the egg ready: the way home from here

    def command_exit(self, flag: bool) -> None:
        """Take the exit from another controller (the relabeller of a policy with an exit flag,
        ``train.dagger.exit_from=policy``): from now on the flag, not the egg, decides the way home. Set, the
        expert goes home at once from where the arm is (lifted straight up, then home in joint space, as
        :meth:`_start_return`); unset, it keeps cooking and never goes home on its own (no ``give_up_steps``
        either). Call it after :meth:`sync`, before :meth:`act`."""
        self.exit_command = bool(flag)
        if self.exit_command and self.t > self.pause and self.plan.phase not in ("approach", "return", "home", "hold"):
            self._start_return()

    # ------------------------------------------------------------------ control step
    def _home_step(self) -> tuple[np.ndarray, int]:
        dq = self.home - self.q_cmd
        n = float(np.abs(dq).max())
        if n > self.cfg.home_speed:
            dq = dq * (self.cfg.home_speed / n)
            self.plan.phase = "home"
        else:
            self.plan.phase = "hold"
        self.q_cmd = self.q_cmd + dq
        return self.q_cmd.copy(), PHASE_ID["return" if self.plan.phase == "home" else "hold"]

    def act(self, physics) -> tuple[np.ndarray, int]:
        """Target joint angles (7,) for this control step and the phase id."""
        cfg = self.cfg
        self.t += 1
        if self.t <= self.pause:
            return self.q_cmd.copy(), PHASE_ID["approach"]
        if self.plan.phase == "approach":
            ap = self.approach
            ap["k"] += 1
            s = 0.5 - 0.5 * math.cos(math.pi * min(1.0, ap["k"] / ap["steps"]))
            self.q_cmd = (1 - s) * ap["q0"] + s * ap["q1"]
            if ap["k"] >= ap["steps"]:
                self._next_plan(physics)
            return self.q_cmd.copy(), PHASE_ID["approach"]
        if self.plan.phase in ("home", "hold"):
            return self._home_step()
        if not self.plan.points:
            if self.plan.phase == "return":
                return self._home_step()
            self._next_plan(physics)
        phase = self.plan.phase
        wp = self.plan.points[0]
        rot = self._rot(self.delta_cmd)
        tip_cmd = ik.fk(physics, self.q_cmd)[0]  # where the servos are driving the tip
        tip_real = physics.turner_tip_pos()
        self.wp_steps += 1
        load = float(np.max(np.abs(physics.joint_torques()) / np.asarray(physics.cfg.torque_limit, float)))
        if load > cfg.torque_backoff:
            # pressing too hard (on a pile, against the wall): ease off upwards and wait
            self.clear_cmd = min(cfg.lift_height, self.clear_cmd + cfg.backoff_lift)
            self.lag_steps += 1
            self.backoffs += 1
        elif np.linalg.norm(tip_real - tip_cmd) < cfg.lag_tolerance:
            self.lag_steps = 0
            step = cfg.transit_speed if wp.lifted else self.speed
            cur = np.array([*self.xy_cmd, self.clear_cmd])
            delta = np.array([*wp.xy, wp.clearance]) - cur
            dist = float(np.linalg.norm(delta))
            nxt = np.array([*wp.xy, wp.clearance]) if dist <= step else cur + delta * (step / dist)
            if dist <= step or self.wp_steps > cfg.waypoint_timeout:
                self.plan.points.pop(0)
                self.wp_steps = 0
            self.xy_cmd, self.clear_cmd = nxt[:2], float(nxt[2])
        else:
            self.lag_steps += 1
            if self.lag_steps > cfg.stuck_steps:
                # blocked (e.g. pressing on a solid block): take the real tip as the command, lift, re-plan
                self.xy_cmd = tip_real[:2].copy()
                self.clear_cmd = min(cfg.lift_height, max(self.clear_cmd, tip_real[2] - self._tip_z(rot, 0.0)))
                self.plan = _Plan(phase, [self._wp(self.xy_cmd, cfg.lift_height, self.delta_cmd, True)])
                self.lag_steps = 0
                self.wp_steps = 0
                wp = self.plan.points[0]
        dd = max(-cfg.max_turn, min(cfg.max_turn, wp.delta - self.delta_cmd))
        self.delta_cmd += dd
        kw = dict(iters=cfg.ik_iters, max_step=cfg.ik_max_step, return_info=True)
        if cfg.orient_blade:
            rot = self._rot(self.delta_cmd)
        else:  # position-only IK: the blade keeps the orientation the arm gives it (no wrist flips)
            rot = ik.fk(physics, self.q_cmd)[1]
        self.xy_cmd = self._safe_xy(self.xy_cmd, rot, self.clear_cmd)
        tip = np.array([*self.xy_cmd, self._tip_z(rot, self.clear_cmd)])
        # local IK (small steps from the current command: no jumps to another arm configuration)
        q, info = ik.solve(physics, tip, rot if cfg.orient_blade else None, self.q_cmd, **kw)
        if cfg.orient_blade and info["pos_err"] > cfg.ik_fallback_error:  # keep at least the position
            q, info = ik.solve(physics, tip, None, self.q_cmd, **kw)
        self.last_ik = (float(info["pos_err"]), float(np.abs(q - self.q_cmd).max()))
        self.q_cmd = self.q_cmd + np.clip(q - self.q_cmd, -cfg.max_joint_step, cfg.max_joint_step)
        return self.q_cmd.copy(), PHASE_ID[phase]


# ----------------------------------------------------------------------------------------------------
# TorchRL glue


def expert_policy(td: TensorDictBase) -> TensorDictBase:
    """A plain policy for collectors: the action is the expert's (computed in the env process)."""
    return td.set("action", td.get(("expert", "action")).clone())


class ExpertTransform(Transform):
    """Runs :class:`ScriptedExpert` on the parent env's privileged physics after every reset and step and
    writes ``("expert", "action")`` (float32 [7]) and ``("expert", "phase")`` (int64 []).

    The expert is reseeded at every reset from the base env's ``episode_seed`` (plus ``7919 *`` its episode
    index), so an episode is a function of the env's seed alone.
    """

    def __init__(self, cfg: ExpertConfig | None = None):
        super().__init__(in_keys=[], out_keys=[("expert", "action"), ("expert", "phase")])
        self.expert = ScriptedExpert(cfg)

    def _base(self):
        env = self.parent
        while hasattr(env, "base_env"):
            env = env.base_env
        return env

    def _write(self, td: TensorDictBase) -> TensorDictBase:
        base = self._base()
        q, phase = self.expert.act(base.physics)
        td.set(("expert", "action"), torch.as_tensor(q, dtype=torch.float32))
        td.set(("expert", "phase"), torch.tensor(phase, dtype=torch.int64))
        return td

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        base = self._base()
        self.expert.reset(base.physics, seed=base.episode_seed + 7919 * max(0, base.episode_index))
        return self._write(tensordict_reset)

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        return self._write(next_tensordict)

    def transform_observation_spec(self, observation_spec):
        rng = torch.tensor(self._base().physics.joint_range(), dtype=torch.float32)
        observation_spec[("expert", "action")] = Bounded(rng[:, 0], rng[:, 1], shape=(7,), dtype=torch.float32)
        observation_spec[("expert", "phase")] = Unbounded(shape=(), dtype=torch.int64)
        return observation_spec


__all__ = ["PHASES", "PHASE_ID", "STROKE_PATTERNS", "ExpertConfig", "expert_config", "ScriptedExpert", "ExpertTransform",
           "expert_policy"]

"""``EggTask``: the egg-stirring task (dm_control ``base.Task``, suite style).

Per control step (``after_step``) the egg's thermodynamics advance by ``cfg.control_period_s * cfg.cook_speed``
seconds:

* temperature: ``dT_i = dt [h (k_f [i on floor] (T_floor(x_i) - T_i) + k_c sum_{j touching} (T_j - T_i))
  + k_a (T_amb - T_i)]`` (``floor_transfer``, ``conduction``, ``air_loss``; ``h`` a per-episode factor in
  ``1 +- heat_transfer_jitter``); the floor field is the heat setting with per-episode hot spots and a
  cooler rim;
* doneness: ``dd_i = dt * cook_rate_e * clip((T_i - set_temp) / cook_temp_span, 0, 3)
  * 2^clip((T_i - cook_ref_temp) / cook_doubling_temp, -3, 3)``, monotone in [0, 1], where the episode's
  ``cook_rate_e`` is ``cook_rate`` times a per-episode factor in ``1 +- cook_rate_jitter``;
  raw < ``sticky_doneness`` <= setting (sticky) < ``cooked_doneness`` <= cooked (firm);
* bottom exposure of a set particle resting on the floor grows with the floor heat
  (``dwell_rate * (T_floor - 150) / (heat_ref - 150)``); being moved by >= ``move_relief_dist`` (path
  length accumulated over steps: stirred, pushed, flipped) removes ``dwell_relief`` of it, lying off the floor lets it decay; burn grows at
  ``burn_rate * max(0, exposure - burn_exposure)`` and a particle with burn >= 1 is burnt;
* bonds: touching particles where one is setting (sticky; melted cheese pieces always are) and the other
  is not raw bond (a connect constraint, spanning forest per block); a bond breaks when stretched beyond ``bond_break_strain_set``
  (setting: stretchy) or ``bond_break_strain_cooked`` (both cooked: fragile) particle radii, and a cooked
  bond also breaks where the turner blade crosses it (the turner cuts firm egg);
* look and feel follow the phase: colour (translucent yellow -> pale yellow -> brown -> black), friction
  and damping of the particle joints (raw egg runs).

The episode ends at the home pose (after the arm left it, held ``home_hold_steps``), on a safety stop
(joint torque above its limit), on a MuJoCo instability, or on the time limit (truncation).
"""

from __future__ import annotations

import collections

import numpy as np
from dm_control.rl import control
from dm_control.suite import base

from envs.config import EnvConfig
from envs.ingredients import Ingredient
from envs.physics import EggPhysics, EggState

BROWN = np.array([0.50, 0.30, 0.10])
BLACK = np.array([0.06, 0.05, 0.04])


class EggTask(base.Task):
    """Stir scrambled eggs until cooked, with no burnt part and no block longer than 15 cm."""

    def __init__(self, cfg: EnvConfig, ing: Ingredient, heat: float, random=None):
        super().__init__(random=random)
        self.cfg, self.ing, self.heat = cfg, ing, float(heat)
        self.home_qpos = np.asarray(cfg.home_qpos, float)
        self.cook_rate = cfg.cook_rate
        self.transfer = 1.0
        self._reset_flags()

    # ------------------------------------------------------------------ episode
    def _reset_flags(self):
        self.step_count = 0
        self.left_home = False
        self.home_count = 0
        #: the closest the arm came to the home pose after leaving it (largest joint deviation, rad)
        self.home_gap = float("inf")
        self.terminated = False
        self.truncated = False
        self.end_reason = None
        self.outcome = None
        self.last_command = self.home_qpos.copy()
        self.nonfinite_actions = 0

    def initialize_episode(self, physics: EggPhysics):
        cfg, rng = self.cfg, self.random
        physics.restore_defaults()
        self._reset_flags()
        lo, hi = physics.arm_range[:, 0], physics.arm_range[:, 1]
        q0 = np.clip(self.home_qpos + rng.uniform(-cfg.home_noise_rad, cfg.home_noise_rad, 7), lo, hi)
        physics.data.qpos[physics.arm_qadr] = q0
        physics.data.qvel[physics.arm_dofs] = 0.0
        physics.data.ctrl[:] = q0
        self.last_command = q0.copy()
        physics.set_particle_pos(self._initial_layout(physics, rng))
        n = physics.n
        hot = []
        for _ in range(cfg.hot_spots):
            a, rr = rng.uniform(0, 2 * np.pi), cfg.pan_radius * 0.7 * np.sqrt(rng.uniform())
            hot += [cfg.pan_center[0] + rr * np.cos(a), cfg.pan_center[1] + rr * np.sin(a),
                    cfg.hot_spot_amplitude * rng.uniform(0.5, 1.0)]
        heat_eff = self.heat * (1.0 + rng.uniform(-cfg.heat_jitter, cfg.heat_jitter))
        done0 = np.where(physics.is_egg, 0.0, 1.0)
        physics.egg = EggState(
            temperature=cfg.initial_temp + rng.uniform(-cfg.initial_temp_jitter, cfg.initial_temp_jitter)
            + rng.uniform(-1.0, 1.0, n),
            doneness=done0,
            burn=np.zeros(n),
            exposure=np.zeros(n),
            last_pos=np.zeros((n, 3)),
            cooldown=np.zeros(n, dtype=np.int64),
            pushed_out=np.zeros(n, dtype=bool),
            floor_params=np.array([heat_eff] + hot),
        )
        # per-particle tint (seaweed flakes, soy, colouring): which particles carry it is per-episode
        self.tinted = physics.is_egg & (rng.uniform(size=n) < self.ing.tint_fraction)
        # the egg's own variation, from a generator seeded off the episode's stream (the k-th draws of
        # RandomStates with neighbouring seeds are correlated; SeedSequence decorrelates them)
        egg_rng = np.random.default_rng(np.random.SeedSequence(int(rng.randint(2**31))))
        self.cook_rate = cfg.cook_rate * (1.0 + egg_rng.uniform(-cfg.cook_rate_jitter, cfg.cook_rate_jitter))
        self.transfer = 1.0 + egg_rng.uniform(-cfg.heat_transfer_jitter, cfg.heat_transfer_jitter)
        self._apply_phase(physics)

    def _initial_layout(self, physics: EggPhysics, rng) -> np.ndarray:
        """Egg poured as a blob (jittered hex layers) at a random spot; pieces scattered on top."""
        cfg = self.cfg
        r = cfg.particle_radius
        ang = rng.uniform(0, 2 * np.pi)
        off = cfg.pour_offset_max * np.sqrt(rng.uniform())
        c = np.array(cfg.pan_center) + off * np.array([np.cos(ang), np.sin(ang)])
        lim = min(cfg.pour_radius, cfg.pan_radius - r - off - 0.002)
        step = 2.08 * r
        slots = []
        layer = 0
        while len(slots) < physics.n_egg:
            z = cfg.pan_floor_z + r + 0.0005 + layer * 2.1 * r
            sh = (layer % 2) * 0.5 * step
            xs = np.arange(-lim, lim + 1e-9, step) + sh
            ys = np.arange(-lim, lim + 1e-9, step * 0.866)
            cand = [(x + (k % 2) * 0.5 * step, y) for k, y in enumerate(ys) for x in xs]
            cand = [p for p in cand if p[0] ** 2 + p[1] ** 2 <= lim**2]
            order = rng.permutation(len(cand))
            for o in order:
                slots.append((c[0] + cand[o][0], c[1] + cand[o][1], z))
            layer += 1
        egg = np.array(slots[: physics.n_egg])
        egg[:, :2] += rng.uniform(-0.04 * r, 0.04 * r, (physics.n_egg, 2))
        pos = [egg]
        n_p = physics.n - physics.n_egg
        if n_p:
            top = egg[:, 2].max() + r
            rp = physics.radius[physics.n_egg:]
            pcs = []
            zl = top
            while len(pcs) < n_p:
                for _ in range(200):
                    if len(pcs) >= n_p:
                        break
                    a, rr = rng.uniform(0, 2 * np.pi), (cfg.pan_radius - 0.025) * np.sqrt(rng.uniform())
                    p = np.array([cfg.pan_center[0] + rr * np.cos(a), cfg.pan_center[1] + rr * np.sin(a),
                                  zl + physics.half_height[physics.n_egg + len(pcs)] + 0.001])
                    if all(np.linalg.norm(p[:2] - q[:2]) > rp[0] * 2.1 or abs(p[2] - q[2]) > 1e-6 for q in pcs):
                        pcs.append(p)
                zl += 2.2 * physics.half_height[physics.n_egg:].max()
            pos.append(np.array(pcs))
        return np.concatenate(pos)

    # ------------------------------------------------------------------ stepping
    def before_step(self, action, physics: EggPhysics):
        """Target joint angles -> position servos; non-finite commands hold the last safe one."""
        a = np.asarray(action, dtype=np.float64).reshape(-1)
        if a.shape != (7,) or not np.all(np.isfinite(a)):
            self.nonfinite_actions += 1
            a = self.last_command
        a = np.clip(a, physics.arm_range[:, 0], physics.arm_range[:, 1])
        self.last_command = a.copy()
        physics.data.ctrl[:] = a

    def after_step(self, physics: EggPhysics):
        cfg = self.cfg
        self.step_count += 1
        self._thermo(physics)
        self._bonds(physics)
        self._apply_phase(physics)
        q = physics.arm_qpos()
        dev = np.abs(q - self.home_qpos).max()
        if dev > cfg.home_leave_rad:
            self.left_home = True
        may_end = self.left_home and self.step_count >= cfg.min_steps_before_home_end  # home can end it now
        if may_end:
            self.home_gap = min(self.home_gap, float(dev))
        at_home = may_end and dev < cfg.home_tolerance_rad
        self.home_count = self.home_count + 1 if at_home else 0
        if physics.monitor.safety_stop:
            self._end("torque-limit", physics)
        elif self.home_count >= cfg.home_hold_steps:
            self._end("home", physics)
        elif self.step_count >= cfg.time_limit_steps:
            self._end("timeout", physics, truncated=True)

    def _end(self, reason, physics, truncated=False):
        if self.end_reason is not None:
            return
        self.end_reason = reason
        self.truncated = truncated
        self.terminated = not truncated
        self.outcome = self.compute_outcome(physics)

    def mark_instability(self, physics):
        """A MuJoCo instability (PhysicsError) ends the episode with reason "instability"."""
        self._end("instability", physics)

    def _thermo(self, physics: EggPhysics):
        cfg, egg = self.cfg, physics.egg
        dt = cfg.control_period_s * cfg.cook_speed
        pos = physics.particle_pos()
        rel = pos[:, :2] - np.asarray(cfg.pan_center)
        out = (np.hypot(rel[:, 0], rel[:, 1]) > cfg.pan_radius + 0.5 * cfg.particle_radius) | (
            pos[:, 2] < cfg.pan_floor_z - 0.004)
        egg.pushed_out |= out
        inp = ~egg.pushed_out
        floor = physics.on_floor(pos)
        touch = physics.touching(pos) & inp[:, None] & inp[None, :]
        t_floor = physics.floor_temperature(pos[:, :2])
        T = egg.temperature
        dT = self.transfer * cfg.floor_transfer * floor * (t_floor - T)
        dT += self.transfer * cfg.conduction * (touch * (T[None, :] - T[:, None])).sum(1)
        dT += cfg.air_loss * (cfg.ambient_temp - T)
        egg.temperature = T + dt * dT
        rate = self.cook_rate * np.clip((egg.temperature - cfg.set_temp) / cfg.cook_temp_span, 0.0, 3.0)
        rate = rate * 2.0 ** np.clip((egg.temperature - cfg.cook_ref_temp) / cfg.cook_doubling_temp, -3.0, 3.0)
        egg.doneness = np.where(physics.is_egg & inp, np.minimum(1.0, egg.doneness + dt * rate), egg.doneness)
        set_ = physics.is_egg & (egg.doneness >= cfg.sticky_doneness + self.ing.sticky_shift)
        # stirring relieves: a particle that has travelled move_relief_dist (cumulative over steps, so a slow
        # push or a block carried by the turner counts too) since its last relief
        if egg.travel is None or self.step_count <= 1:
            egg.travel = np.zeros(len(pos))
        else:
            egg.travel = egg.travel + np.linalg.norm(pos[:, :2] - egg.last_pos[:, :2], axis=1)
        moved = egg.travel >= cfg.move_relief_dist
        egg.travel = np.where(moved, 0.0, egg.travel)
        heat_fac = np.clip((t_floor - 150.0) / (cfg.heat_ref - 150.0), 0.0, None)
        exp_ = egg.exposure + dt * cfg.dwell_rate * heat_fac * (floor & set_)
        exp_ = np.where(moved, exp_ * (1.0 - cfg.dwell_relief), exp_)
        exp_ = np.where(~floor, exp_ * (1.0 - cfg.dwell_decay * dt), exp_)
        egg.exposure = exp_
        egg.burn = egg.burn + dt * cfg.burn_rate * np.maximum(0.0, exp_ - cfg.burn_exposure) * physics.is_egg
        egg.last_pos = pos
        egg.cooldown = np.maximum(0, egg.cooldown - 1)
        self._touch, self._pos = touch, pos

    def _bond_threshold(self, physics, i, j):
        """(stretch limit in m, cuttable by the blade) of a bond between particles i and j."""
        cfg, d = self.cfg, physics.egg.doneness
        cooked = min(d[i], d[j]) >= cfg.cooked_doneness
        s = cfg.bond_break_strain_cooked if cooked else cfg.bond_break_strain_set
        return s * self.ing.bond_factor * cfg.particle_radius, bool(cooked)

    def _bonds(self, physics: EggPhysics):
        cfg, egg = self.cfg, physics.egg
        act = np.flatnonzero(physics.data.eq_active > 0)
        for k in act:  # thresholds follow the doneness (setting -> cooked: fragile)
            i, j = physics.bond_pairs[k]
            physics.bond_threshold[k], physics.bond_cuttable[k] = self._bond_threshold(physics, i, j)
        d = egg.doneness
        lo = cfg.sticky_doneness + self.ing.sticky_shift
        inp = ~egg.pushed_out
        piece = ~physics.is_egg
        bondable = inp & (egg.cooldown == 0) & (piece | (d >= lo))
        sticky = physics.is_egg & (d >= lo) & ((d < cfg.cooked_doneness) | self.ing.cooked_bonds)
        if self.ing.sticky_pieces:
            sticky = sticky | (piece & inp)
        if not sticky.any():
            return
        touch = self._touch & bondable[:, None] & bondable[None, :] & (sticky[:, None] | sticky[None, :])
        ii, jj = np.nonzero(np.triu(touch, 1))
        if ii.size == 0:
            return
        dist = np.linalg.norm(self._pos[ii] - self._pos[jj], axis=1)
        order = np.lexsort((jj, ii, dist))
        labels = physics.component_labels()
        parent = {int(x): int(x) for x in np.unique(labels)}

        def find(x):
            while parent[x] != x:
                parent[x] = parent[parent[x]]
                x = parent[x]
            return x

        for o in order:
            i, j = int(ii[o]), int(jj[o])
            ri, rj = find(int(labels[i])), find(int(labels[j]))
            if ri == rj:
                continue
            if not physics.add_bond(i, j, *self._bond_threshold(physics, i, j)):
                break
            parent[max(ri, rj)] = min(ri, rj)

    def _apply_phase(self, physics: EggPhysics):
        """Colour, friction and damping of every egg particle follow its doneness and burn."""
        cfg, ing, egg = self.cfg, self.ing, physics.egg
        m = physics.model
        e = physics.is_egg
        d = egg.doneness[e][:, None]
        rgb = (1 - d) * np.asarray(ing.raw_rgb) + d * np.asarray(ing.cooked_rgb)
        tint = self.tinted[e][:, None] * ing.tint_strength
        rgb = (1 - tint) * rgb + tint * np.asarray(ing.tint_rgb)
        b = np.clip(egg.burn[e], 0.0, 1.0)[:, None]
        burnt_rgb = np.where(b < 0.5, (1 - 2 * b) * rgb + 2 * b * BROWN, (2 - 2 * b) * BROWN + (2 * b - 1) * BLACK)
        rgb = np.where(b > 0, burnt_rgb, rgb)
        alpha = 0.75 + 0.25 * np.clip(d[:, 0] / cfg.sticky_doneness, 0, 1)
        gids = physics.geom_ids[e]
        m.geom_rgba[gids, :3] = rgb
        m.geom_rgba[gids, 3] = alpha
        dd = egg.doneness[e]
        lo = cfg.sticky_doneness
        fr = np.where(dd < lo, cfg.raw_friction, np.where(dd < cfg.cooked_doneness, cfg.set_friction, cfg.cooked_friction))
        m.geom_friction[gids, 0] = fr
        damp = np.where(dd < lo, cfg.raw_damping, np.where(dd < cfg.cooked_doneness, cfg.set_damping, cfg.cooked_damping))
        dofs = physics.p_dofs[e][:, :2]
        m.dof_damping[dofs] = damp[:, None]

    # ------------------------------------------------------------------ outcome / observation
    def compute_outcome(self, physics: EggPhysics) -> dict:
        cfg = self.cfg
        blocks = physics.blocks()
        max_block = float(blocks[0].length_cm) if blocks else 0.0
        raw = int(physics.raw_mask().sum())
        burnt = int(physics.burnt_mask().sum())
        pushed = int((physics.egg.pushed_out & physics.is_egg).sum())
        reasons = []
        if max_block > cfg.max_block_cm:
            reasons.append("block")
        if burnt:
            reasons.append("burn")
        if raw:
            reasons.append("raw")
        if pushed > cfg.pushed_out_tolerance:
            reasons.append("push-out")
        if self.end_reason in ("torque-limit", "timeout", "instability"):
            reasons.append(self.end_reason)
        return {
            "success": not reasons,
            "reasons": reasons,
            "max_block_cm": max_block,
            "block_sizes_cm": [round(float(b.length_cm), 2) for b in blocks if b.indices.size > 1][:10],
            "raw": raw,
            "burnt": burnt,
            "pushed_out": pushed,
            "steps": int(self.step_count),
            "end": self.end_reason,
            "mean_doneness": float(physics.egg.doneness[physics.is_egg].mean()),
            "peak_torque": [round(float(x), 3) for x in physics.monitor.peak_torque],
            "nonfinite_actions": int(self.nonfinite_actions),
            # how near the way home came (an exit that stalls just short of home_tolerance_rad shows here);
            # None: the arm never left home, or the episode ended before min_steps_before_home_end
            "home_gap_rad": round(self.home_gap, 4) if np.isfinite(self.home_gap) else None,
        }

    def get_observation(self, physics: EggPhysics):
        cfg, rng = self.cfg, self.random
        whole, trimmed = physics.render_views()
        obs = collections.OrderedDict()
        obs["image_whole"] = whole
        obs["image_trimmed"] = trimmed
        obs["joint_angle"] = physics.arm_qpos().astype(np.float32)
        tq = physics.joint_torques() + cfg.torque_noise * rng.standard_normal(7)
        obs["joint_torque"] = tq.astype(np.float32)
        tac = physics.tactile() + cfg.tactile_noise * rng.standard_normal(4)
        obs["tactile"] = np.maximum(tac, 0.0).astype(np.float32)
        return obs

    def get_reward(self, physics: EggPhysics):
        return 1.0 if (self.outcome is not None and self.outcome["success"]) else 0.0

    def get_termination(self, physics: EggPhysics):
        if self.terminated:
            return 0.0
        if self.truncated:
            return 1.0
        return None


def make_control_env(physics: EggPhysics, task: EggTask) -> control.Environment:
    """The suite-style dm_control environment (the task handles the time limit itself)."""
    return control.Environment(physics, task, time_limit=float("inf"),
                               control_timestep=physics.cfg.sim_seconds_per_step)

"""``EggPhysics``: the MuJoCo physics of the egg scene with named, privileged accessors (suite style).

Per-particle egg state (temperature, doneness, burn, bottom-heat exposure) lives in ``physics.egg``
(an :class:`EggState`) and is advanced once per control step by :class:`envs.task.EggTask`; the contact
physics (particles, turner, pan), the bonds (a pool of ``connect`` equality constraints retargeted at run
time) and the safety monitor run inside :meth:`EggPhysics.step`.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import mujoco
import numpy as np
from dm_control import mujoco as dm_mujoco
from dm_control.mujoco import engine
from dm_control.rl import control

from envs.config import ARM_JOINTS, TACTILE_NAMES, EnvConfig
from envs.ingredients import Ingredient
from envs.scene import build_xml, particle_table

_EQ = mujoco.mjtConstraint.mjCNSTR_EQUALITY


class Block(NamedTuple):
    """A connected component of the bond graph: particle indices, length (cm) and centre (m)."""

    indices: np.ndarray
    length_cm: float
    centre: np.ndarray


@dataclasses.dataclass
class EggState:
    """Per-particle thermodynamic state (egg particles and pieces alike; pieces never cook)."""

    temperature: np.ndarray
    doneness: np.ndarray
    burn: np.ndarray
    exposure: np.ndarray
    last_pos: np.ndarray
    cooldown: np.ndarray
    """Steps until a particle whose bond just broke may bond again."""
    pushed_out: np.ndarray
    floor_params: np.ndarray
    travel: np.ndarray = None
    """xy path length (m) a particle has moved since its exposure was last relieved."""
    """Per-episode floor temperature field: [heat_eff, (cx, cy, amp) * hot_spots]."""


class EggPhysics(dm_mujoco.Physics):
    """Physics of the egg-stirring scene.  Build with :func:`make_physics`."""

    # ------------------------------------------------------------------ setup
    def bind(self, cfg: EnvConfig, ing: Ingredient) -> None:
        """Attach config, ingredient and index arrays (called once after construction)."""
        self.cfg, self.ing = cfg, ing
        self.legacy_step = False
        m = self.model
        tab = particle_table(cfg, ing)
        self.n = tab["n"]
        self.n_egg = tab["n_egg"]
        self.radius = tab["radius"]
        self.half_height = tab["half_height"]
        self.is_egg = tab["is_egg"]
        name2id = lambda kind, name: mujoco.mj_name2id(m.ptr, kind, name)  # noqa: E731
        self.body_ids = np.array([name2id(mujoco.mjtObj.mjOBJ_BODY, f"b{i}") for i in range(self.n)])
        self.geom_ids = np.array([name2id(mujoco.mjtObj.mjOBJ_GEOM, f"p{i}") for i in range(self.n)])
        jx = np.array([name2id(mujoco.mjtObj.mjOBJ_JOINT, f"p{i}x") for i in range(self.n)])
        self.p_qadr = m.jnt_qposadr[jx]
        self.p_dofs = np.stack([m.jnt_dofadr[jx] + k for k in range(3)], 1)
        self.body_ref = m.body_pos[self.body_ids].copy()
        self.arm_jids = np.array([name2id(mujoco.mjtObj.mjOBJ_JOINT, j) for j in ARM_JOINTS])
        self.arm_qadr = m.jnt_qposadr[self.arm_jids]
        self.arm_dofs = m.jnt_dofadr[self.arm_jids]
        self.arm_range = m.jnt_range[self.arm_jids].copy()
        self.tip_site = name2id(mujoco.mjtObj.mjOBJ_SITE, "turner_tip")
        self.blade_site = name2id(mujoco.mjtObj.mjOBJ_SITE, "turner_blade_centre")
        self.grip_site = name2id(mujoco.mjtObj.mjOBJ_SITE, "grip")
        self.hand_body = name2id(mujoco.mjtObj.mjOBJ_BODY, "hand")
        self.turner_geoms = np.array([name2id(mujoco.mjtObj.mjOBJ_GEOM, g) for g in ("turner_handle", "turner_blade")])
        self.pan_geoms = np.array([i for i in range(m.ngeom) if (m.geom(i).name or "").startswith("pan_")])
        self.bond_eqs = np.arange(m.neq)
        self.torque_limit = np.asarray(cfg.torque_limit, float)
        # defaults restored at every episode start
        self._geom_rgba0 = m.geom_rgba.copy()
        self._geom_friction0 = m.geom_friction.copy()
        self._dof_damping0 = m.dof_damping.copy()
        self._eq_data0 = m.eq_data.copy()
        self._eq_obj0 = (m.eq_obj1id.copy(), m.eq_obj2id.copy())
        # bond bookkeeping (python side mirrors data.eq_active)
        self.bond_pairs = np.full((m.neq, 2), -1, dtype=np.int64)
        self.bond_threshold = np.zeros(m.neq)
        self.bond_cuttable = np.zeros(m.neq, dtype=bool)
        self.bond_stretch = np.zeros(m.neq)
        self.egg: EggState | None = None
        self.monitor = _StepMonitor()
        self._trim_box = None

    def restore_defaults(self) -> None:
        m = self.model
        m.geom_rgba[:] = self._geom_rgba0
        m.geom_friction[:] = self._geom_friction0
        m.dof_damping[:] = self._dof_damping0
        m.eq_data[:] = self._eq_data0
        m.eq_obj1id[:], m.eq_obj2id[:] = self._eq_obj0
        self.data.eq_active[:] = 0
        self.bond_pairs[:] = -1
        self.bond_threshold[:] = 0.0
        self.bond_cuttable[:] = False
        self.bond_stretch[:] = 0.0
        self.monitor = _StepMonitor()

    # ------------------------------------------------------------------ stepping
    def step(self, nstep: int = 1) -> None:
        """Advance ``nstep`` physics steps in chunks; between chunks break overloaded bonds, watch the joint
        torques against the safety limit and sample the tactile sensors (see :class:`_StepMonitor`)."""
        chunk = max(1, int(self.cfg.bond_check_every))
        m, d = self.model.ptr, self.data.ptr
        mon = self.monitor
        mon.begin_step()
        with self.check_invalid_state():
            done = 0
            while done < nstep:
                k = min(chunk, nstep - done)
                mujoco.mj_step(m, d, k)
                done += k
                self._break_bonds()
                tq = np.abs(self.data.actuator_force)
                mon.observe(tq > self.torque_limit, self.tactile_instant(), tq, self.cfg)
            mujoco.mj_forward(m, d)

    def _break_bonds(self) -> None:
        """Deactivate overloaded bonds.  A bond's stretch is its constraint violation (the connect rows'
        ``data.efc_pos``; with the bond's ``solref`` the weld force is proportional to it); it breaks above
        ``bond_threshold`` (m, set from the particles' phase).  Cooked bonds also break where the turner
        blade crosses the line between the two particle centres (``cfg.blade_cuts_cooked``)."""
        d = self.data
        if not d.eq_active.any() or d.nefc == 0:
            return
        eq_rows = d.efc_type == _EQ
        if not eq_rows.any():
            return
        v2 = np.bincount(d.efc_id[eq_rows], weights=d.efc_pos[eq_rows] ** 2, minlength=self.model.neq)
        active = d.eq_active > 0
        self.bond_stretch = np.sqrt(v2)
        broken = (self.bond_stretch > self.bond_threshold) & active
        if self.cfg.blade_cuts_cooked:
            broken |= self._blade_cuts() & active & self.bond_cuttable
        broken = np.flatnonzero(broken)
        if broken.size:
            d.eq_active[broken] = 0
            pairs = self.bond_pairs[broken]
            self.bond_pairs[broken] = -1
            if self.egg is not None:
                self.egg.cooldown[pairs.ravel()] = self.cfg.bond_cooldown_steps
            self.monitor.bonds_broken += broken.size

    def _blade_cuts(self) -> np.ndarray:
        """[neq] bool: the blade slab intersects the segment between the bonded particle centres."""
        d = self.data
        out = np.zeros(self.model.neq, dtype=bool)
        act = np.flatnonzero(d.eq_active > 0)
        if act.size == 0:
            return out
        g = self.turner_geoms[1]
        c = d.geom_xpos[g]
        R = d.geom_xmat[g].reshape(3, 3)
        h = self.model.geom_size[g].copy()
        h[2] += self.cfg.blade_cut_margin
        pr = self.bond_pairs[act]
        pos = d.xpos[self.body_ids]
        a = (pos[pr[:, 0]] - c) @ R
        b = (pos[pr[:, 1]] - c) @ R
        near = np.minimum(np.abs(a[:, 2]), np.abs(b[:, 2])) < h[2] + 2 * self.cfg.particle_radius
        if not near.any():
            return out
        dz = a[:, 2] - b[:, 2]
        t = np.where(np.abs(dz) > 1e-9, a[:, 2] / np.where(np.abs(dz) > 1e-9, dz, 1.0), 0.5)
        crosses = (t >= 0) & (t <= 1) & (np.sign(a[:, 2]) != np.sign(b[:, 2]))
        inside = (np.abs(a[:, 2]) <= h[2]) | (np.abs(b[:, 2]) <= h[2])
        t = np.clip(t, 0, 1)
        pt = a + t[:, None] * (b - a)
        within = (np.abs(pt[:, 0]) <= h[0]) & (np.abs(pt[:, 1]) <= h[1])
        out[act] = near & (crosses | inside) & within
        return out

    # ------------------------------------------------------------------ arm accessors
    def arm_qpos(self) -> np.ndarray:
        return self.data.qpos[self.arm_qadr].copy()

    def arm_qvel(self) -> np.ndarray:
        return self.data.qvel[self.arm_dofs].copy()

    def joint_angles(self) -> np.ndarray:
        return self.arm_qpos()

    def joint_torques(self) -> np.ndarray:
        """Joint torques of the 7 joints (N m) as the robot's torque sensors read them: the servo torque
        plus the gravity-compensation torque (the arm bodies use MuJoCo's ``gravcomp``, so the servo only
        fights contacts and inertia, like an impedance controller with gravity compensation)."""
        return self.data.actuator_force + self.data.qfrc_gravcomp[self.arm_dofs]

    def joint_range(self) -> np.ndarray:
        """[7, 2] joint limits (rad)."""
        return self.arm_range.copy()

    def turner_tip_pos(self) -> np.ndarray:
        return self.data.site_xpos[self.tip_site].copy()

    def turner_tip_xmat(self) -> np.ndarray:
        """3x3 orientation of the turner tip site (x: along the blade, z: blade normal)."""
        return self.data.site_xmat[self.tip_site].reshape(3, 3).copy()

    def blade_centre_pos(self) -> np.ndarray:
        return self.data.site_xpos[self.blade_site].copy()

    # ------------------------------------------------------------------ pan accessors
    def pan_centre(self) -> np.ndarray:
        """Centre of the pan floor's top surface (m)."""
        cx, cy = self.cfg.pan_center
        return np.array([cx, cy, self.cfg.pan_floor_z])

    def pan_radius(self) -> float:
        return float(self.cfg.pan_radius)

    def pan_rim_height(self) -> float:
        """World z of the top of the pan wall."""
        return float(self.cfg.pan_floor_z + self.cfg.pan_wall_height)

    def floor_temperature(self, xy: np.ndarray) -> np.ndarray:
        """Pan floor temperature (deg C) at points ``xy`` [..., 2]: the heat setting with per-episode hot
        spots and a cooler rim."""
        xy = np.asarray(xy, float)
        cfg = self.cfg
        fp = self.egg.floor_params
        rel = xy - np.asarray(cfg.pan_center)
        rho2 = (rel**2).sum(-1) / cfg.pan_radius**2
        fac = 1.0 - cfg.rim_cooling * np.clip(rho2, 0, 1)
        for k in range(cfg.hot_spots):
            cx, cy, amp = fp[1 + 3 * k: 4 + 3 * k]
            fac = fac + amp * np.exp(-(((xy[..., 0] - cx) ** 2 + (xy[..., 1] - cy) ** 2) / (2 * cfg.hot_spot_sigma**2)))
        return fp[0] * fac

    # ------------------------------------------------------------------ particle accessors
    def particle_pos(self) -> np.ndarray:
        """[N, 3] particle centres (egg particles first, then ingredient pieces)."""
        return self.data.xpos[self.body_ids].copy()

    def particle_vel(self) -> np.ndarray:
        return self.data.qvel[self.p_dofs].copy()

    def set_particle_pos(self, pos: np.ndarray) -> None:
        self.data.qpos[self.p_qadr[:, None] + np.arange(3)] = np.asarray(pos) - self.body_ref
        self.data.qvel[self.p_dofs] = 0.0

    def particle_radius(self) -> np.ndarray:
        return self.radius.copy()

    def egg_mask(self) -> np.ndarray:
        """True for egg particles, False for ingredient pieces."""
        return self.is_egg.copy()

    def temperature(self) -> np.ndarray:
        return self.egg.temperature.copy()

    def doneness(self) -> np.ndarray:
        """0 = raw ... 1 = fully cooked (pieces: 1)."""
        return self.egg.doneness.copy()

    def burn(self) -> np.ndarray:
        """0 = fine ... >= 1 burnt."""
        return self.egg.burn.copy()

    def exposure(self) -> np.ndarray:
        """Bottom heat exposure (burn accrues above ``cfg.burn_exposure``); stirring relieves it."""
        return self.egg.exposure.copy()

    def in_pan(self) -> np.ndarray:
        """Particles still inside the pan (not pushed out)."""
        return ~self.egg.pushed_out

    def pushed_out_mask(self) -> np.ndarray:
        return self.egg.pushed_out.copy()

    def on_floor(self, pos: np.ndarray | None = None) -> np.ndarray:
        """Particles resting on the pan floor."""
        pos = self.particle_pos() if pos is None else pos
        gap = pos[:, 2] - self.half_height - self.cfg.pan_floor_z
        return (gap < 0.3 * self.cfg.particle_radius) & self.in_pan()

    def phase(self) -> np.ndarray:
        """[N] int: 0 raw (runs), 1 setting (sticky), 2 cooked (firm, fragile); pieces report 2."""
        d, cfg = self.egg.doneness, self.cfg
        lo = cfg.sticky_doneness + self.ing.sticky_shift
        return np.where(d < lo, 0, np.where(d < cfg.cooked_doneness, 1, 2))

    def raw_mask(self) -> np.ndarray:
        """Egg particles in the pan not yet cooked (doneness below ``cfg.cooked_doneness``)."""
        return self.is_egg & self.in_pan() & (self.egg.doneness < self.cfg.cooked_doneness)

    def burnt_mask(self) -> np.ndarray:
        return self.is_egg & self.in_pan() & (self.egg.burn >= 1.0)

    def touching(self, pos: np.ndarray | None = None) -> np.ndarray:
        """[N, N] bool: particles closer than (r_i + r_j)(1 + tol)."""
        pos = self.particle_pos() if pos is None else pos
        dist = np.linalg.norm(pos[:, None, :] - pos[None, :, :], axis=-1)
        lim = (self.radius[:, None] + self.radius[None, :]) * (1.0 + self.cfg.bond_touch_tol)
        t = dist < lim
        np.fill_diagonal(t, False)
        return t

    # ------------------------------------------------------------------ bonds / blocks
    def bonds(self) -> np.ndarray:
        """[B, 2] particle index pairs of the active bonds."""
        act = self.data.eq_active > 0
        return self.bond_pairs[act].copy()

    def n_bonds(self) -> int:
        return int((self.data.eq_active > 0).sum())

    def component_labels(self) -> np.ndarray:
        """[N] block label of each particle (connected components of the bond graph)."""
        parent = np.arange(self.n)

        def find(i):
            while parent[i] != i:
                parent[i] = parent[parent[i]]
                i = parent[i]
            return i

        for a, b in self.bonds():
            ra, rb = find(a), find(b)
            if ra != rb:
                parent[max(ra, rb)] = min(ra, rb)
        return np.array([find(i) for i in range(self.n)])

    def blocks(self, min_size: int = 1) -> list[Block]:
        """Blocks (bond-graph components of in-pan particles), longest first.  Length = largest outer
        extent, i.e. max over pairs of centre distance + r_i + r_j, in cm (a lone particle: its diameter)."""
        labels = self.component_labels()
        pos = self.particle_pos()
        keep = self.in_pan()
        out = []
        for lab in np.unique(labels[keep]):
            idx = np.flatnonzero((labels == lab) & keep)
            if idx.size < min_size:
                continue
            p = pos[idx]
            r = self.radius[idx]
            if idx.size == 1:
                length = 2 * r[0]
            else:
                dd = np.linalg.norm(p[:, None] - p[None], axis=-1) + r[:, None] + r[None, :]
                length = float(dd.max())
            out.append(Block(idx, 100.0 * length, p.mean(0)))
        out.sort(key=lambda b: -b.length_cm)
        return out

    def max_block_cm(self) -> float:
        bl = self.blocks()
        return float(bl[0].length_cm) if bl else 0.0

    def add_bond(self, i: int, j: int, threshold: float, cuttable: bool = False) -> bool:
        """Bond particles i and j at their current relative position (a free pool constraint); it breaks
        when stretched by more than ``threshold`` metres (or, if ``cuttable``, when the blade crosses it)."""
        free = np.flatnonzero(self.data.eq_active == 0)
        if free.size == 0:
            return False
        k = int(free[0])
        m = self.model
        pi, pj = self.data.xpos[self.body_ids[i]], self.data.xpos[self.body_ids[j]]
        mid = 0.5 * (pi + pj)
        m.eq_obj1id[k] = self.body_ids[i]
        m.eq_obj2id[k] = self.body_ids[j]
        m.eq_data[k, 0:3] = mid - pi
        m.eq_data[k, 3:6] = mid - pj
        self.data.eq_active[k] = 1
        self.bond_pairs[k] = (i, j)
        self.bond_threshold[k] = threshold
        self.bond_cuttable[k] = cuttable
        return True

    # ------------------------------------------------------------------ tactile
    def turner_wrench(self) -> np.ndarray:
        """Net contact force and moment (about the grip) on the turner from egg and pan, in the hand frame."""
        d, m = self.data, self.model
        f6 = np.zeros(6)
        if d.ncon == 0:
            return f6
        geom = d.contact.geom
        is1 = np.isin(geom[:, 0], self.turner_geoms)
        is2 = np.isin(geom[:, 1], self.turner_geoms)
        idx = np.flatnonzero(is1 | is2)
        if idx.size == 0:
            return f6
        res = np.zeros(6)
        grip = d.site_xpos[self.grip_site]
        frames = d.contact.frame[idx].reshape(-1, 3, 3)
        cpos = d.contact.pos[idx]
        fw = np.zeros((idx.size, 3))
        for n, c in enumerate(idx):
            mujoco.mj_contactForce(m.ptr, d.ptr, int(c), res)
            fw[n] = frames[n].T @ res[:3]
        fw *= np.where(is1[idx], -1.0, 1.0)[:, None]
        f6[:3] = fw.sum(0)
        f6[3:] = np.cross(cpos - grip, fw).sum(0)
        rot = d.xmat[self.hand_body].reshape(3, 3)
        return np.concatenate([rot.T @ f6[:3], rot.T @ f6[3:]])

    def tactile_instant(self) -> np.ndarray:
        """Four grip pads (index, middle, ring, palm), N.  The turner is rigid in the hand, so the pads feel
        the contact wrench the turner transmits: a fixed grip-geometry map of the hand-frame wrench
        (x along the handle, z up from the palm) on top of the baseline grip force::

            index  = g0 + max(0,  Fz) + max(0,  My) / L     (blade pushed up / pitched back)
            middle = g1 + 0.5 (|Fy| + |Fz|)                 (squeeze)
            ring   = g2 + max(0, -Fz) + max(0, -My) / L     (blade pressed down)
            palm   = g3 + max(0, -Fx) + |Mz| / L            (blade pushed back into the palm / twisted)

        with L = 0.2 m (grip to blade)."""
        w = self.turner_wrench()
        fx, fy, fz, _mx, my, mz = w
        lever = 0.2
        g = np.asarray(self.cfg.tactile_grip, float)
        pads = np.array([
            max(0.0, fz) + max(0.0, my) / lever,
            0.5 * (abs(fy) + abs(fz)),
            max(0.0, -fz) + max(0.0, -my) / lever,
            max(0.0, -fx) + abs(mz) / lever,
        ])
        return g + self.cfg.tactile_gain * pads

    def tactile(self) -> np.ndarray:
        """Tactile reading of the last control step (mean over the step's sensor samples)."""
        return self.monitor.tactile_mean() if self.monitor.n_samples else self.tactile_instant()

    # ------------------------------------------------------------------ camera
    def trim_box(self) -> tuple[int, int, int, int]:
        """Pixel box (row0, row1, col0, col1) of the pan in the head camera's rendered frame."""
        if self._trim_box is None:
            cfg = self.cfg
            cam = engine.Camera(self, height=cfg.render_height, width=cfg.render_width, camera_id="head")
            mat = cam.matrix
            a = np.linspace(0, 2 * np.pi, 48, endpoint=False)
            rr = cfg.pan_radius + cfg.trim_margin
            pts = []
            for z in (cfg.pan_floor_z, cfg.pan_floor_z + cfg.pan_wall_height):
                pts.append(np.stack([cfg.pan_center[0] + rr * np.cos(a), cfg.pan_center[1] + rr * np.sin(a),
                                     np.full_like(a, z), np.ones_like(a)], 1))
            pts = np.concatenate(pts)
            uvw = pts @ mat.T
            u, v = uvw[:, 0] / uvw[:, 2], uvw[:, 1] / uvw[:, 2]
            c0, c1 = int(np.floor(u.min())), int(np.ceil(u.max()))
            r0, r1 = int(np.floor(v.min())), int(np.ceil(v.max()))
            c0, r0 = max(c0, 0), max(r0, 0)
            c1, r1 = min(c1, cfg.render_width), min(r1, cfg.render_height)
            self._trim_box = (r0, r1, c0, c1)
            cam._scene.free() if hasattr(cam, "_scene") and hasattr(cam._scene, "free") else None
        return self._trim_box

    def render_frame(self, height: int | None = None, width: int | None = None) -> np.ndarray:
        """One head-camera RGB frame (H, W, 3) uint8 through a cached ``mujoco.Renderer``."""
        h = height or self.cfg.render_height
        w = width or self.cfg.render_width
        key = (h, w)
        if getattr(self, "_renderers", None) is None:
            self._renderers = {}
        if key not in self._renderers:
            self._renderers[key] = mujoco.Renderer(self.model.ptr, h, w)
        r = self._renderers[key]
        r.update_scene(self.data.ptr, camera="head")
        return r.render()

    #: square size (px) of the segmentation render behind :meth:`pan_occlusion`
    OCCLUSION_SIZE = 64

    def pan_mask(self, height: int, width: int) -> np.ndarray:
        """bool [H, W]: the pixels of the head camera's frame inside the pan (its floor disc, radius
        ``pan_radius`` at ``pan_floor_z``, projected; cached per size)."""
        import cv2

        cache = self.__dict__.setdefault("_pan_masks", {})
        if (height, width) not in cache:
            cfg = self.cfg
            cam = engine.Camera(self, height=height, width=width, camera_id="head")
            a = np.linspace(0, 2 * np.pi, 96, endpoint=False)
            pts = np.stack([cfg.pan_center[0] + cfg.pan_radius * np.cos(a), cfg.pan_center[1] + cfg.pan_radius * np.sin(a),
                            np.full_like(a, cfg.pan_floor_z), np.ones_like(a)], 1)
            uvw = pts @ cam.matrix.T
            poly = np.stack([uvw[:, 0] / uvw[:, 2], uvw[:, 1] / uvw[:, 2]], 1)
            mask = np.zeros((height, width), np.uint8)
            cv2.fillPoly(mask, [np.round(poly * 16).astype(np.int32)], 1, shift=4)
            cache[(height, width)] = mask.astype(bool)
        return cache[(height, width)]

    def arm_geom_ids(self) -> np.ndarray:
        """Geom ids of the arm, hand and turner (the bodies under ``shoulder``): what can hide the pan."""
        if getattr(self, "_arm_geoms", None) is None:
            m = self.model.ptr
            root = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "shoulder")
            arm = set()
            for b in range(m.nbody):  # bodies are numbered parents first
                if b == root or int(m.body_parentid[b]) in arm:
                    arm.add(b)
            self._arm_geoms = np.array([g for g in range(m.ngeom) if int(m.geom_bodyid[g]) in arm], np.int64)
        return self._arm_geoms

    def pan_occlusion(self, size: int | None = None) -> float:
        """The fraction of the pan's pixels (:meth:`pan_mask`) the arm or the turner covers in the head
        camera now: one segmentation render at ``size`` x ``size`` (default :data:`OCCLUSION_SIZE`) per
        call (docs/sim.md, "Scene measures")."""
        s = int(size or self.OCCLUSION_SIZE)
        rs = self.__dict__.setdefault("_seg_renderers", {})
        if s not in rs:
            rs[s] = mujoco.Renderer(self.model.ptr, s, s)
            rs[s].enable_segmentation_rendering()
        r = rs[s]
        r.update_scene(self.data.ptr, camera="head")
        seg = r.render()
        mask = self.pan_mask(s, s)
        geom = (seg[..., 1] == int(mujoco.mjtObj.mjOBJ_GEOM)) & np.isin(seg[..., 0], self.arm_geom_ids())
        return float((geom & mask).sum() / max(1, mask.sum()))

    def mean_doneness(self) -> float:
        """The mean doneness of the egg particles now (the outcome's ``mean_doneness``, every step)."""
        return float(self.egg.doneness[self.is_egg].mean())

    def free_renderers(self) -> None:
        for r in (getattr(self, "_renderers", None) or {}).values():
            r.close()
        self._renderers = {}
        for r in (self.__dict__.get("_seg_renderers") or {}).values():
            r.close()
        self.__dict__["_seg_renderers"] = {}

    def render_views(self) -> tuple[np.ndarray, np.ndarray]:
        """(whole, trimmed) uint8 [3, S, S] images from one head-camera frame."""
        import cv2

        cfg = self.cfg
        s = cfg.image_size
        if not cfg.render_images:
            return np.zeros((3, s, s), np.uint8), np.zeros((3, s, s), np.uint8)
        frame = self.render_frame()
        r0, r1, c0, c1 = self.trim_box()
        whole = cv2.resize(frame, (s, s), interpolation=cv2.INTER_AREA)
        trimmed = cv2.resize(np.ascontiguousarray(frame[r0:r1, c0:c1]), (s, s), interpolation=cv2.INTER_LINEAR)
        return np.ascontiguousarray(whole.transpose(2, 0, 1)), np.ascontiguousarray(trimmed.transpose(2, 0, 1))


class _StepMonitor:
    """What happened inside one control step: torque-limit violations, tactile samples, bond breaks."""

    def __init__(self):
        self.safety_stop = False
        self.over_run = 0
        self.bonds_broken = 0
        self.peak_torque = np.zeros(7)
        self.tactile_sum = np.zeros(4)
        self.n_samples = 0

    def begin_step(self):
        self.tactile_sum[:] = 0.0
        self.n_samples = 0
        self.peak_torque[:] = 0.0

    def observe(self, over, tactile, abs_torque, cfg):
        self.over_run = self.over_run + 1 if over.any() else 0
        if self.over_run >= cfg.torque_limit_substeps:
            self.safety_stop = True
        np.maximum(self.peak_torque, abs_torque, out=self.peak_torque)
        self.tactile_sum += tactile
        self.n_samples += 1

    def tactile_mean(self):
        return self.tactile_sum / max(1, self.n_samples)


def make_physics(cfg: EnvConfig, ing: Ingredient) -> EggPhysics:
    """Compile the scene for this config/ingredient and bind the accessors."""
    physics = EggPhysics.from_xml_string(build_xml(cfg, ing))
    physics.bind(cfg, ing)
    return physics


__all__ = ["EggPhysics", "EggState", "Block", "make_physics", "ARM_JOINTS", "TACTILE_NAMES", "control"]

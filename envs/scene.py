"""MJCF of the egg-stirring scene, generated from :class:`envs.config.EnvConfig` (particle count, sizes).

The static part (stove, pan, 7-DoF right arm with a turner, head camera) is ``egg.xml`` beside this module;
the particles (egg and ingredient pieces) and the bond pool are appended here because their number is
config.  Design choices (measured in ``envs/bench.py``, figures in ``docs/sim.md``):

* particles are spheres on three slide joints (x, y, z) instead of free joints: no rotation DoFs, half the
  DoFs, and the CG solver converges in a few iterations;
* bonds are a pool of ``connect`` equality constraints declared inactive and retargeted at run time; since
  the particles cannot rotate, a connect fixes the relative position, so a spanning forest of bonds makes
  each block rigid with at most ``N - 1`` constraints;
* collision bits: pan/stove ``contype=1``, particles ``contype=2 conaffinity=3``, turner
  ``contype=4 conaffinity=3``; the arm links do not collide.
"""

from __future__ import annotations

import math
import os

import numpy as np

from envs.config import ARM_JOINTS, EnvConfig
from envs.ingredients import Ingredient

_HERE = os.path.dirname(os.path.abspath(__file__))
XML_PATH = os.path.join(_HERE, "egg.xml")


def _fmt(v) -> str:
    return " ".join(f"{float(x):.6g}" for x in np.atleast_1d(v))


def camera_xyaxes(pos, lookat) -> np.ndarray:
    """x/y axes of a camera at ``pos`` looking at ``lookat`` with the world z up."""
    pos, lookat = np.asarray(pos, float), np.asarray(lookat, float)
    fwd = lookat - pos
    fwd /= np.linalg.norm(fwd)
    x = np.cross(fwd, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(x, fwd)
    return np.concatenate([x, y])


def particle_table(cfg: EnvConfig, ing: Ingredient) -> dict:
    """Static per-particle attributes: egg particles first, then ingredient pieces."""
    n_e, n_p = cfg.n_particles, ing.n_pieces
    n = n_e + n_p
    radius = np.full(n, cfg.particle_radius)
    if n_p:
        # bounding radius of a piece (used for touching tests and block extents)
        radius[n_e:] = ing.piece_size[0] if ing.piece_shape == "sphere" else float(np.linalg.norm(ing.piece_size[:2]))
    half_h = radius.copy()
    if n_p and ing.piece_shape == "box":
        half_h[n_e:] = ing.piece_size[2]
    return {"n": n, "n_egg": n_e, "n_pieces": n_p, "radius": radius, "half_height": half_h,
            "is_egg": np.arange(n) < n_e}


def build_xml(cfg: EnvConfig, ing: Ingredient) -> str:
    """The full MJCF string of the scene for this config and ingredient."""
    with open(XML_PATH) as f:
        xml = f.read()
    cx, cy = cfg.pan_center
    fz = cfg.pan_floor_z
    r_pan = cfg.pan_radius
    subs = {
        "TIMESTEP": f"{cfg.timestep:g}",
        "SOLVER": cfg.solver,
        "CONE": cfg.cone,
        "ITERATIONS": str(cfg.iterations),
        "LS_ITERATIONS": str(cfg.ls_iterations),
        "OFFW": str(max(cfg.render_width, 640)),
        "OFFH": str(max(cfg.render_height, 640)),
        "PAN_POS": _fmt([cx, cy, 0.0]),
        "SHOULDER_POS": _fmt(cfg.shoulder_pos),
        "CAM_POS": _fmt(cfg.camera_pos),
        "CAM_XYAXES": _fmt(camera_xyaxes(cfg.camera_pos, cfg.camera_lookat)),
        "CAM_FOVY": f"{cfg.camera_fovy:g}",
    }
    # pan: collision floor box + wall ring of boxes (analytic sphere/box contacts), visual cylinder
    pan = []
    pan.append(f'<geom name="pan_floor" type="box" size="{r_pan + 0.01:g} {r_pan + 0.01:g} {fz / 2:g}" '
               f'pos="0 0 {fz / 2:g}" class="pan_collision"/>')
    pan.append(f'<geom name="pan_visual" type="cylinder" size="{r_pan:g} {fz / 2 + 0.0005:g}" '
               f'pos="0 0 {fz / 2:g}" class="pan_visual"/>')
    n_seg = cfg.pan_wall_segments
    wall_t = 0.006
    seg_half = r_pan * math.tan(math.pi / n_seg) + 0.002
    hw = cfg.pan_wall_height / 2
    # the rim is rounded (a capsule on top of each wall box, same overall height): nothing can rest on it,
    # a particle pushed up the wall rolls off (a flat 12 mm top would hold raw egg out of the heat forever)
    hb = hw - wall_t / 2
    z_rim = fz + cfg.pan_wall_height - wall_t
    for k in range(n_seg):
        a = 2 * math.pi * k / n_seg
        x, y = (r_pan + wall_t) * math.cos(a), (r_pan + wall_t) * math.sin(a)
        pan.append(f'<geom name="pan_wall{k}" type="box" size="{wall_t:g} {seg_half:g} {hb:g}" '
                   f'pos="{x:.5f} {y:.5f} {fz + hb:g}" euler="0 0 {a:.5f}" class="pan_wall"/>')
        tx, ty = -math.sin(a) * seg_half, math.cos(a) * seg_half
        pan.append(f'<geom name="pan_rim{k}" type="capsule" size="{wall_t:g}" fromto="{x - tx:.5f} {y - ty:.5f} '
                   f'{z_rim:g} {x + tx:.5f} {y + ty:.5f} {z_rim:g}" class="pan_wall"/>')
    # handle of the pan, pointing away from the robot (+x)
    pan.append(f'<geom name="pan_handle" type="capsule" size="0.012" fromto="{r_pan + 0.01:g} 0 {fz + hw:g} '
               f'{r_pan + 0.17:g} 0 {fz + hw + 0.02:g}" class="pan_visual"/>')
    subs["PAN_GEOMS"] = "\n      ".join(pan)

    # particles
    tab = particle_table(cfg, ing)
    parts = []
    # reference positions: a coarse grid of layers (the task places the particles at every reset)
    step = 2.0 * float(tab["radius"].max()) + 0.004
    grid = [(x, y) for x in np.arange(-r_pan + step, r_pan - step, step)
            for y in np.arange(-r_pan + step, r_pan - step, step) if x * x + y * y < (r_pan - step) ** 2]
    for i in range(tab["n"]):
        gx, gy = grid[i % len(grid)]
        z0 = fz + float(tab["radius"].max()) + 0.002 + (i // len(grid)) * step
        if i < tab["n_egg"]:
            geom = f'<geom name="p{i}" class="egg" size="{cfg.particle_radius:g}" mass="{cfg.particle_mass:g}"/>'
        else:
            size = _fmt(ing.piece_size)
            rgba = _fmt(list(ing.piece_rgb) + [1.0])
            geom = (f'<geom name="p{i}" class="piece" type="{ing.piece_shape}" size="{size}" '
                    f'mass="{ing.piece_mass:g}" rgba="{rgba}" solref="{_fmt(ing.piece_solref)}" '
                    f'friction="{ing.piece_friction:g} 0.005 0.0001"/>')
        parts.append(
            f'<body name="b{i}" pos="{cx + gx:.5f} {cy + gy:.5f} {z0:.5f}">'
            f'<joint name="p{i}x" class="pslide" axis="1 0 0"/>'
            f'<joint name="p{i}y" class="pslide" axis="0 1 0"/>'
            f'<joint name="p{i}z" class="pslide" axis="0 0 1"/>{geom}</body>'
        )
    subs["PARTICLES"] = "\n    ".join(parts)
    pool = cfg.bond_pool or tab["n"]
    solref = (cfg.bond_solref[0] * ing.bond_solref_scale, cfg.bond_solref[1])
    subs["BONDS"] = "\n    ".join(
        f'<connect name="bond{k}" body1="b0" body2="b1" anchor="0 0 0" active="false" solref="{_fmt(solref)}"/>'
        for k in range(pool)
    )
    subs["PARTICLE_CONDIM"] = str(cfg.particle_condim)
    subs["PARTICLE_FRICTION"] = f"{cfg.raw_friction:g}"
    subs["PARTICLE_DAMPING"] = f"{cfg.raw_damping:g}"
    subs["RAW_RGBA"] = _fmt(list(ing.raw_rgb) + [1.0])
    # actuators
    acts = []
    for j, name in enumerate(ARM_JOINTS):
        fr = cfg.torque_limit[j] * cfg.actuator_force_range_factor
        acts.append(f'<position name="a_{name}" joint="{name}" kp="{cfg.kp[j]:g}" '
                    f'forcerange="{-fr:g} {fr:g}" forcelimited="true" ctrllimited="false"/>')
    subs["ACTUATORS"] = "\n    ".join(acts)
    for j, name in enumerate(ARM_JOINTS):
        subs[f"DAMP_{name}"] = f'damping="{cfg.joint_damping[j]:g}" armature="{cfg.joint_armature[j]:g}"'
    for k, v in subs.items():
        xml = xml.replace("{{" + k + "}}", v)
    if "{{" in xml:
        raise RuntimeError("unfilled template field in egg.xml: " + xml[xml.index("{{"):][:40])
    return xml

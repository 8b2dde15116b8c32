"""Benchmarks of the egg sim: one default episode (``sim_episode_benchmark``) and the solver/cone/condim/
joint-type/timestep comparison (``solver_comparison``) whose figures are in ``docs/sim.md``.
``python -m egg_agent bench`` runs the episode benchmark (``sim_episode_s``).
"""

from __future__ import annotations

import os
import platform
import time

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402


def _stats(xs) -> dict:
    a = np.asarray(xs, float) * 1e3
    return {"median": float(np.median(a)), "p90": float(np.percentile(a, 90)), "max": float(a.max()),
            "mean": float(a.mean())}


class CirclePolicy:
    """A simple moving policy: leave home, circle the turner tip through the egg on a radius that breathes
    between ``radius - sweep`` and ``radius + sweep``, come back home after ``stir_steps`` or, with
    ``until_cooked``, once no raw egg is left.

    Tip targets are converted to joint targets with :func:`envs.ik.solve`; every command moves the tip at
    most ``max_tip_step`` metres so the servos stay under the safety torque."""

    def __init__(self, env, stir_steps: int = 200, radius: float = 0.06, period: int = 30,
                 depth: float = 0.012, max_tip_step: float = 0.02, seed: int = 0, sweep: float = 0.03,
                 sweep_period: int = 97, until_cooked: bool = False):
        from envs import ik

        self.env, self.ik = env, ik
        self.stir_steps, self.radius, self.period, self.depth = stir_steps, radius, period, depth
        self.max_tip_step = max_tip_step
        self.sweep, self.sweep_period, self.until_cooked = sweep, sweep_period, until_cooked
        self.stop = False
        self.rng = np.random.default_rng(seed)
        self.reset()

    def reset(self):
        p = self.env.physics
        self.t = 0
        self.q = p.arm_qpos()
        self.tip = p.turner_tip_pos()
        self.home_tip = self.ik.fk(p, self.env.home_qpos)[0]

    def target(self) -> np.ndarray:
        p = self.env.physics
        c = p.pan_centre()
        above = p.pan_rim_height() + 0.03
        if self.until_cooked and self.t > 20 and not p.raw_mask().any():
            self.stop = True
        if self.t < self.stir_steps and not self.stop:
            ph = 2 * np.pi * self.t / self.period
            rad = self.radius + self.sweep * np.sin(2 * np.pi * self.t / self.sweep_period)
            stir = c + np.array([rad * np.cos(ph), rad * np.sin(ph), self.depth])
            first = c + np.array([self.radius, 0.0, above - c[2]])
            if np.linalg.norm(self.tip[:2] - stir[:2]) > 0.03 and self.tip[2] > above - 0.01:
                return first if np.linalg.norm(self.tip[:2] - first[:2]) > 0.01 else stir
            return stir
        # go back up, then home
        if self.tip[2] < above - 0.005 and np.linalg.norm(self.tip[:2] - self.home_tip[:2]) > 0.05:
            return np.array([self.tip[0], self.tip[1], above])
        return self.home_tip

    def __call__(self, td):
        import torch

        tgt = self.target()
        d = tgt - self.tip
        n = np.linalg.norm(d)
        if n > self.max_tip_step:
            tgt = self.tip + d * (self.max_tip_step / n)
        if (self.t >= self.stir_steps or self.stop) and np.linalg.norm(tgt - self.home_tip) < 1e-3:
            q = np.asarray(self.env.home_qpos, float)
        else:
            q = self.ik.solve(self.env.physics, tgt, None, self.q)
        self.q, self.tip = q, tgt
        self.t += 1
        td["action"] = torch.tensor(q, dtype=torch.float32)
        return td


def sim_episode_benchmark(n_steps: int | None = None, ingredient: str = "plain", heat: float = 190,
                          seed: int = 0, **overrides) -> dict:
    """Run one default episode (both images rendered every step) with :class:`CirclePolicy` (stirs until no
    raw egg is left, then returns home); wall time, per-step and per-render latency.  ``n_steps`` instead
    stirs for ``n_steps - 30`` steps and caps the episode there."""
    import torch

    torch.set_num_threads(1)
    from envs import make_egg_env

    t_build = time.perf_counter()
    env = make_egg_env(ingredient=ingredient, heat=heat, seed=seed, **overrides)
    td = env.reset()
    build_s = time.perf_counter() - t_build
    cfg = env.config
    stir = cfg.time_limit_steps - 40 if n_steps is None else max(1, n_steps - 30)
    pol = CirclePolicy(env, stir_steps=stir, until_cooked=n_steps is None)
    step_t, render_t, policy_t = [], [], []
    p = env.physics
    orig_render = p.render_views

    def timed_render():
        t0 = time.perf_counter()
        out = orig_render()
        render_t.append(time.perf_counter() - t0)
        return out

    p.render_views = timed_render
    t0 = time.perf_counter()
    cpu0 = time.process_time()
    steps = 0
    limit = n_steps or cfg.time_limit_steps
    while steps < limit:
        ta = time.perf_counter()
        td = pol(td)
        tb = time.perf_counter()
        td = env.step(td)["next"]
        step_t.append(time.perf_counter() - tb)
        policy_t.append(tb - ta)
        steps += 1
        if td["done"].item():
            break
    wall = time.perf_counter() - t0
    cpu = time.process_time() - cpu0
    p.render_views = orig_render
    outcome = env.last_outcome or env.outcome_now()
    m = p.model
    res = {
        "sim_episode_s": wall,
        "sim_episode_cpu_s": cpu,
        "steps": steps,
        "step_ms": _stats(step_t),
        "render_ms": _stats(render_t),
        "policy_ms": _stats(policy_t),
        "step_max_over_median": float(np.max(step_t) / np.median(step_t)),
        "build_s": build_s,
        "solver": {0: "PGS", 1: "CG", 2: "Newton"}[int(m.opt.solver)],
        "cone": {0: "pyramidal", 1: "elliptic"}[int(m.opt.cone)],
        "timestep": float(m.opt.timestep),
        "substeps_per_step": int(round(cfg.sim_seconds_per_step / m.opt.timestep)),
        "particles": int(p.n),
        "image_size": cfg.image_size,
        "render_size": [cfg.render_height, cfg.render_width],
        "outcome": {k: outcome[k] for k in ("success", "reasons", "max_block_cm", "raw", "burnt", "pushed_out")},
        "machine": {"cpu": platform.processor() or platform.machine(), "cores": os.cpu_count()},
    }
    env.close()
    return res


def solver_comparison(n_particles: int = 120, sim_seconds: float = 2.0, settings=None) -> list[dict]:
    """Physics steps per second of the particle pile settling + a stirring arm, for solver / cone /
    condim / joint type / timestep variants (``joint="free"`` rebuilds the particles with free joints)."""
    import mujoco

    from envs import make_egg_env

    base = dict(solver="CG", cone="elliptic", iterations=10, ls_iterations=5, timestep=0.005, particle_condim=3)
    variants = [
        {},
        dict(iterations=30, ls_iterations=10),
        dict(cone="pyramidal"),
        dict(solver="Newton"),
        dict(solver="PGS"),
        dict(particle_condim=1),
        dict(timestep=0.01),
        dict(timestep=0.01, particle_condim=1),
        dict(joint="free"),
        dict(joint="free", solver="Newton"),
    ]
    settings = settings or [{**base, **v} for v in variants]
    rows = []
    for s in settings:
        s = dict(s)
        joint = s.pop("joint", "slide")
        env = make_egg_env(seed=0, n_particles=n_particles, **s)
        env.reset()
        p = env.physics
        if joint == "free":
            model, data = _free_joint_copy(env)
        else:
            model, data = p.model.ptr, p.data.ptr
        n = int(round(sim_seconds / model.opt.timestep))
        t0 = time.process_time()
        for _ in range(n):
            mujoco.mj_step(model, data)
        cpu = time.process_time() - t0
        z = data.xpos[-n_particles:, 2]
        rows.append({**s, "joint": joint, "steps_per_s": n / cpu, "sim_x_realtime": sim_seconds / cpu,
                     "ncon": int(data.ncon), "nefc": int(data.nefc),
                     "stable": bool(np.all(np.isfinite(z)) and z.max() < 0.5)})
        env.close()
    return rows


def _free_joint_copy(env):
    """The same scene with each particle on one free joint (for the joint-type comparison)."""
    import re

    import mujoco

    from envs.scene import build_xml

    xml = build_xml(env.config, env.ing)
    xml = re.sub(r'<joint name="p(\d+)x" class="pslide" axis="1 0 0"/><joint name="p\d+y" class="pslide" '
                 r'axis="0 1 0"/><joint name="p\d+z" class="pslide" axis="0 0 1"/>',
                 r'<freejoint name="p\1x"/>', xml)
    model = mujoco.MjModel.from_xml_string(xml)
    data = mujoco.MjData(model)
    p = env.physics
    for i in range(p.n):
        adr = model.jnt_qposadr[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, f"p{i}x")]
        data.qpos[adr:adr + 3] = p.particle_pos()[i]
        data.qpos[adr + 3:adr + 7] = (1, 0, 0, 0)
    data.qpos[:7] = p.arm_qpos()
    data.ctrl[:] = p.arm_qpos()
    mujoco.mj_forward(model, data)
    # free-joint bodies are placed by qpos in world coordinates: shift the body reference out
    return model, data

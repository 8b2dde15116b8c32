"""The privileged scripted expert on short episodes (few particles, fast cooking, small images)."""

from __future__ import annotations

import numpy as np
import torch
from torchrl.envs import TransformedEnv

from envs import make_egg_env
from envs.expert import PHASE_ID, ExpertTransform, ScriptedExpert, expert_policy

# (no heat-transfer jitter: a nominal egg, so a short episode still has every phase)
SHORT = dict(n_particles=40, cook_speed=2.0, time_limit_steps=250, image_size=32, heat_transfer_jitter=0.0)


def test_expert_succeeds_on_a_short_plain_episode():
    env = TransformedEnv(make_egg_env("plain", 190, seed=0, **SHORT), ExpertTransform())
    env.set_seed(0)
    td = env.rollout(SHORT["time_limit_steps"] + 5, expert_policy, break_when_any_done=True)
    out = env.base_env.last_outcome
    assert out is not None and out["success"], out
    assert out["end"] == "home" and out["steps"] < SHORT["time_limit_steps"]
    phases = set(td.get(("expert", "phase")).tolist())
    assert {PHASE_ID["rim"], PHASE_ID["stir"], PHASE_ID["flip"], PHASE_ID["return"]} <= phases
    a = td.get("action")
    assert a.dtype == torch.float32 and a.shape[-1] == 7 and torch.isfinite(a).all()
    # smooth joint commands
    assert float((a[1:] - a[:-1]).abs().max()) <= 0.1 + 1e-5
    env.close()


def _actions(seed: int, steps: int = 25) -> np.ndarray:
    env = make_egg_env("plain", 180, seed=seed, **SHORT)
    env.set_seed(seed)
    td = env.reset()
    ex = ScriptedExpert()
    ex.reset(env.physics, seed)
    out = []
    for _ in range(steps):
        q, _ = ex.act(env.physics)
        out.append(q)
        td["action"] = torch.as_tensor(q, dtype=torch.float32)
        td = env.step(td)["next"]
    env.close()
    return np.array(out)


def test_expert_is_seeded():
    a, b, c = _actions(3), _actions(3), _actions(4)
    assert np.array_equal(a, b)
    assert not np.allclose(a, c)


def test_expert_start_can_be_made_consistent():
    """approach_angle_deg / rim_direction / rim_circles fix the unobservable choices of the start."""
    from envs.expert import expert_config

    env = make_egg_env("plain", 180, seed=0, **SHORT)
    env.reset()
    c = env.physics.pan_centre()[:2]
    starts, dirs = [], []
    for seed in range(6):
        ex = ScriptedExpert(expert_config({"approach_angle_deg": [-130, -105], "rim_direction": 1, "rim_circles": [1, 1]}))
        ex.reset(env.physics, seed)
        a = np.degrees(np.arctan2(*(ex.xy_cmd - c)[::-1]))
        starts.append(a)
        dirs.append(ex.rim_dir)
        assert ex.rim_left == 1
    assert all(-130 <= a <= -105 for a in starts) and len(set(np.round(starts, 3))) > 1 and set(dirs) == {1.0}
    free = []
    for seed in range(6):
        ex = ScriptedExpert()
        ex.reset(env.physics, seed)
        free.append((np.degrees(np.arctan2(*(ex.xy_cmd - c)[::-1])), ex.rim_dir))
    assert not all(-130 <= a <= -105 for a, _ in free) and {d for _, d in free} == {1.0, -1.0}
    env.close()


ROSE = {"approach_angle_deg": [-130, -105], "rim_direction": 1, "rim_circles": [1, 1], "stroke_pattern": "rose"}


def _rose_plans(ingredient: str, heat: float, env_seed: int, overrides: dict, steps: int = 120) -> list:
    """The waypoints of every stirring plan the expert (seed 5) makes in ``steps`` steps."""
    from envs.expert import expert_config

    env = make_egg_env(ingredient, heat, seed=env_seed, **SHORT)
    env.set_seed(env_seed)
    td = env.reset()
    ex = ScriptedExpert(expert_config(overrides))
    ex.reset(env.physics, 5)
    plans, last = [], None
    for _ in range(steps):
        q, phase = ex.act(env.physics)
        if ex.plan is not last and ex.plan.phase in ("stir", "flip"):
            plans.append(np.array([p.xy for p in ex.plan.points]))
        last = ex.plan
        td["action"] = torch.as_tensor(q, dtype=torch.float32)
        td = env.step(td)["next"]
        if td["done"].item():
            break
    env.close()
    return plans


def test_rose_pattern_does_not_follow_the_egg():
    """stroke_pattern=rose: the strokes are the same whatever the egg (only the finish follows it); the
    adaptive strokes differ with the egg."""
    still = {**ROSE, "path_jitter": 0.0}
    a = _rose_plans("plain", 180, 0, still)
    b = _rose_plans("corn", 190, 1, still)
    n = min(len(a), len(b))
    assert n >= 5
    for pa, pb in zip(a[:n], b[:n]):
        assert np.allclose(pa, pb)
    # half petals: in from a tip (near the wall) to the pan centre, then out to the next tip
    env = make_egg_env("plain", 180, seed=0, **SHORT)
    env.reset()
    c, radius = env.physics.pan_centre()[:2], env.physics.pan_radius()
    env.close()
    for i, p in enumerate(a[:n]):
        r = np.linalg.norm(p - c, axis=1)
        assert r.max() > radius - 0.05
        if i % 2 == 0:
            assert r[-1] < 1e-3 and r[0] > r[-1]
        else:
            assert r[-1] > radius - 0.05 and r[0] < 0.04
    adaptive = {**still, "stroke_pattern": "adaptive"}
    a2 = _rose_plans("plain", 180, 0, adaptive)
    b2 = _rose_plans("corn", 190, 1, adaptive)
    assert any(len(pa) != len(pb) or not np.allclose(pa, pb) for pa, pb in zip(a2, b2))


def test_rose_expert_succeeds_on_a_short_plain_episode():
    from envs.expert import expert_config

    env = TransformedEnv(make_egg_env("plain", 190, seed=0, **SHORT), ExpertTransform(expert_config(ROSE)))
    env.set_seed(0)
    td = env.rollout(SHORT["time_limit_steps"] + 5, expert_policy, break_when_any_done=True)
    out = env.base_env.last_outcome
    assert out is not None and out["success"], out
    assert out["end"] == "home"
    assert PHASE_ID["cut"] not in set(td.get(("expert", "phase")).tolist())
    env.close()

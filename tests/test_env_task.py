"""The simulated egg-stirring task (envs/): real MuJoCo physics, small particle counts, fast cooking."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import envs
from envs import ik, make_egg_env
from envs.bench import CirclePolicy

SMALL = dict(n_particles=40, sim_seconds_per_step=0.05)


def _hold(env, td, n, q=None):
    for _ in range(n):
        td["action"] = torch.tensor(env.home_qpos if q is None else q, dtype=torch.float32)
        td = env.step(td)["next"]
        if td["done"].item():
            break
    return td


def _move_tip_along(env, td, points, rot=None, step=0.015, record=None):
    """Drive the tip through ``points`` (IK every step, at most ``step`` m per control step)."""
    p = env.physics
    q = p.arm_qpos()
    qf = ik.solve(p, points[0], rot, q, iters=200)
    for i in range(15):  # joint-space approach to the first point
        td["action"] = torch.tensor(q + (qf - q) * (i + 1) / 15, dtype=torch.float32)
        td = env.step(td)["next"]
    q = qf
    for a, b in zip(points[:-1], points[1:]):
        n = max(1, int(np.ceil(np.linalg.norm(b - a) / step)))
        for i in range(n):
            q = ik.solve(p, a + (b - a) * (i + 1) / n, rot, q)
            td["action"] = torch.tensor(q, dtype=torch.float32)
            td = env.step(td)["next"]
            if record is not None:
                record.append(td.clone())
            if td["done"].item():
                return td
    return td


def test_exports():
    assert envs.INGREDIENTS_TRAIN == ["plain", "seaweed", "corn", "sausage"]
    assert envs.INGREDIENTS_UNTRAINED == ["soy_sauce", "red_food_colouring", "bamboo_shoots", "cheese",
                                          "minced_meat", "spinach"]
    assert envs.HEATS == [180, 190]
    with pytest.raises(TypeError):
        make_egg_env(not_a_field=1)


def test_specs_keys_and_check_env_specs():
    from torchrl.envs.utils import check_env_specs

    env = make_egg_env(n_particles=30, sim_seconds_per_step=0.02)
    check_env_specs(env, seed=0)
    td = env.rollout(3, auto_reset=True)
    s = env.config.image_size
    assert td["next", "observation", "image", "whole"].shape == (3, 3, s, s)
    assert td["next", "observation", "image", "whole"].dtype == torch.uint8
    assert td["next", "observation", "image", "trimmed"].shape == (3, 3, s, s)
    for key, n in (("joint_angle", 7), ("joint_torque", 7), ("tactile", 4)):
        assert td["next", "observation", key].shape == (3, n)
        assert td["next", "observation", key].dtype == torch.float32
    assert td["action"].shape == (3, 7)
    assert td["next", "done"].shape == (3, 1) and td["next", "truncated"].dtype == torch.bool
    assert env.physics.n == 30 and env.home_qpos.shape == (7,)


def test_heat_cooks_faster_at_190_than_180():
    res = {}
    for heat in (180, 190):
        env = make_egg_env(heat=heat, seed=0, cook_speed=2.0, **SMALL)
        td = env.reset()
        p = env.physics
        td = _hold(env, td, 5)
        t_early = p.temperature()[p.egg_mask()].mean()
        td = _hold(env, td, 25)
        res[heat] = (p.doneness()[p.egg_mask()].mean(), p.temperature()[p.egg_mask()].mean(), t_early)
    for heat in (180, 190):
        d, t_late, t_early = res[heat]
        assert t_late > t_early + 5.0
        assert d > 0.0
    assert res[190][0] > 1.15 * res[180][0]


def test_still_pan_burns_bottom_layer():
    env = make_egg_env(seed=0, n_particles=60, cook_speed=10.0, sim_seconds_per_step=0.05)
    td = env.reset()
    p = env.physics
    for _ in range(120):
        td = _hold(env, td, 5)
        if p.burnt_mask().sum() >= 5:
            break
    burnt = p.burnt_mask()
    assert burnt.sum() >= 5
    assert np.all(p.on_floor()[burnt])  # the bottom layer burns
    assert "burn" in env.outcome_now()["reasons"]


def test_sticky_phase_untouched_egg_forms_long_block():
    env = make_egg_env(seed=1, n_particles=60, cook_speed=8.0, sim_seconds_per_step=0.1)
    td = env.reset()
    p = env.physics
    cfg = env.config
    for _ in range(60):
        td = _hold(env, td, 1)
        d = p.doneness()[p.egg_mask()]
        if p.max_block_cm() > 15.0 and np.mean(d < cfg.cooked_doneness) > 0.3:
            break
    d = p.doneness()[p.egg_mask()]
    assert p.max_block_cm() > 15.0
    assert np.mean(d < cfg.cooked_doneness) > 0.3  # still largely setting, not cooked
    assert np.mean(d >= cfg.sticky_doneness) > 0.3
    assert "block" in env.outcome_now()["reasons"]


def test_turner_pass_splits_cooked_block():
    env = make_egg_env(seed=1, n_particles=60, cook_speed=8.0, sim_seconds_per_step=0.1)
    td = env.reset()
    p = env.physics
    for _ in range(60):
        td = _hold(env, td, 1)
        if p.doneness()[p.egg_mask()].min() > env.config.cooked_doneness:
            break
    before = p.blocks()
    assert before[0].length_cm > 15.0
    c, bc = p.pan_centre(), before[0].centre
    above, low = p.pan_rim_height() + 0.03, c[2] + 0.008
    pts = [np.array([bc[0], c[1] - 0.10, above]), np.array([bc[0], c[1] - 0.10, low]),
           np.array([bc[0], c[1] + 0.10, low]), np.array([bc[0], c[1] + 0.10, above])]
    blade_down = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, 1.0], [-1.0, 0.0, 0.0]])  # edge down, face along y
    td = _move_tip_along(env, td, pts, blade_down)
    assert env.task.end_reason is None
    after = p.blocks()
    assert p.monitor.bonds_broken > 0
    assert after[0].length_cm < 0.8 * before[0].length_cm
    assert len([b for b in after if b.indices.size > 1]) >= 2 or after[0].length_cm < 10.0


def test_pushing_into_pan_wall_triggers_torque_limit():
    env = make_egg_env(seed=0, **SMALL)
    td = env.reset()
    p = env.physics
    c = p.pan_centre()
    r = p.pan_radius()
    # towards the near wall (the rim is rounded: pushed sideways along the arm's reach, the blade can ride
    # over it; pushed straight at the near wall it jams against it)
    pts = [c + np.array([0.0, 0.0, 0.08]), c + np.array([0.0, 0.0, 0.015]),
           c + np.array([-r - 0.35, 0.0, 0.015])]
    td = _move_tip_along(env, td, pts, step=0.02)
    assert td["terminated"].item()
    assert env.task.end_reason == "torque-limit"
    out = env.last_outcome
    assert out is not None and "torque-limit" in out["reasons"] and not out["success"]
    assert np.max(np.asarray(out["peak_torque"]) / np.asarray(env.config.torque_limit)) > 1.0


def test_arm_occludes_pan_in_some_poses():
    env = make_egg_env(seed=0, **SMALL)
    env.reset()
    p = env.physics
    w0, t0 = p.render_views()
    c = p.pan_centre()
    q_over = ik.solve(p, c + np.array([0.0, 0.0, 0.08]), None, p.arm_qpos(), iters=200)
    q_home = p.arm_qpos()
    p.data.qpos[p.arm_qadr] = q_over
    p.forward()
    w1, t1 = p.render_views()
    changed = (np.abs(t1.astype(int) - t0.astype(int)).max(0) > 40).mean()
    assert changed > 0.05  # the arm hides a good part of the pan in the trimmed view
    p.data.qpos[p.arm_qadr] = q_home
    p.forward()
    w2, t2 = p.render_views()
    assert (np.abs(t2.astype(int) - t0.astype(int)).max(0) > 40).mean() < 0.01  # home: pan unoccluded


def _trim_mean(ingredient, seed=0):
    env = make_egg_env(ingredient=ingredient, seed=seed, **SMALL)
    td = env.reset()
    td = _hold(env, td, 2)
    img = td["observation", "image", "trimmed"].float()
    return img.mean((1, 2)).numpy(), env


@pytest.mark.slow
def test_each_ingredient_changes_look_or_feel():
    base, env_plain = _trim_mean("plain")
    for name in envs.INGREDIENTS_TRAIN[1:] + envs.INGREDIENTS_UNTRAINED:
        mean, env = _trim_mean(name)
        ing = env.ing
        diff = np.abs(mean - base).sum()
        assert diff > 2.0, (name, mean, base)  # image statistics change
        if ing.n_pieces:
            assert env.physics.n == env.config.n_particles + ing.n_pieces
    cheese = envs.get_ingredient("cheese")
    assert cheese.bond_factor > 1.0 and cheese.sticky_pieces  # stickier


def test_hard_pieces_press_harder_on_the_turner():
    """Tactile response: the same stirring circle through plain egg and through egg with hard bamboo."""
    feel = {}
    for name in ("plain", "bamboo_shoots"):
        env = make_egg_env(ingredient=name, seed=2, n_particles=50, sim_seconds_per_step=0.05)
        td = env.reset()
        td = _hold(env, td, 5)
        p = env.physics
        c = p.pan_centre()
        pts = [c + np.array([0.0, 0.0, 0.08]), c + np.array([-0.07, 0.0, 0.022])]
        pts += [c + np.array([-0.07 * np.cos(a), 0.07 * np.sin(a), 0.022]) for a in np.linspace(0, 2 * np.pi, 14)]
        rec = []
        _move_tip_along(env, td, pts, record=rec)
        assert env.task.end_reason is None
        tac = np.stack([r["observation", "tactile"].numpy() for r in rec]) - np.asarray(env.config.tactile_grip)
        feel[name] = float(np.abs(tac).sum(1).mean())
    assert feel["bamboo_shoots"] > 1.3 * feel["plain"], feel


def test_same_seed_same_episode_different_seed_differs():
    def run(seed):
        env = make_egg_env(seed=seed, **SMALL)
        td = env.reset()
        pol = CirclePolicy(env, stir_steps=10)
        obs = []
        for _ in range(8):
            td = env.step(pol(td))["next"]
            obs.append(td.select("observation").clone())
        return torch.stack(obs), env.physics.particle_pos()

    a, pa = run(3)
    b, pb = run(3)
    c, pc = run(4)
    assert (a == b).all()
    assert np.array_equal(pa, pb)
    assert not np.allclose(pa, pc)


def test_render_images_off_gives_black_frames_and_the_same_physics():
    def run(render):
        env = make_egg_env(seed=5, render_images=render, image_size=32, **SMALL)
        td = env.reset()
        pol = CirclePolicy(env, stir_steps=10)
        for _ in range(4):
            td = env.step(pol(td))["next"]
        return td, env.physics.particle_pos()

    on, pos_on = run(True)
    off, pos_off = run(False)
    for view in ("whole", "trimmed"):
        img_on, img_off = on["observation", "image", view], off["observation", "image", view]
        assert img_off.shape == img_on.shape == (3, 32, 32) and img_off.dtype == img_on.dtype
        assert int(img_off.max()) == 0 and int(img_on.max()) > 0
    assert (on["observation", "joint_angle"] == off["observation", "joint_angle"]).all()
    assert np.array_equal(pos_on, pos_off)


def test_nonfinite_action_holds_last_command():
    env = make_egg_env(seed=0, **SMALL)
    td = env.reset()
    q = env.home_qpos.copy()
    q[0] += 0.05
    td["action"] = torch.tensor(q, dtype=torch.float32)
    td = env.step(td)["next"]
    cmd = env.physics.data.ctrl.copy()
    bad = torch.tensor(q, dtype=torch.float32)
    bad[2] = float("nan")
    td["action"] = bad
    td = env.step(td)["next"]
    assert np.allclose(env.physics.data.ctrl, cmd)
    assert env.task.nonfinite_actions == 1
    assert torch.isfinite(td["observation", "joint_angle"]).all()
    # out-of-range commands are clipped to the joint limits
    td["action"] = torch.full((7,), 100.0)
    env.step(td)
    assert np.allclose(env.physics.data.ctrl, env.physics.joint_range()[:, 1])


def test_return_home_ends_episode_with_outcome():
    env = make_egg_env(seed=0, home_hold_steps=3, min_steps_before_home_end=5, **SMALL)
    td = env.reset()
    pol = CirclePolicy(env, stir_steps=12)
    for _ in range(80):
        td = env.step(pol(td))["next"]
        if td["done"].item():
            break
    assert td["terminated"].item() and not td["truncated"].item()
    out = env.last_outcome
    for k in ("success", "reasons", "max_block_cm", "raw", "burnt", "pushed_out", "steps", "ingredient",
              "heat", "seed"):
        assert k in out
    assert out["success"] is False and "raw" in out["reasons"]  # stopped long before the egg cooked
    assert out["steps"] < 80 and out["ingredient"] == "plain" and out["heat"] == 190.0
    assert td["success"].item() is False
    assert 0 <= out["home_gap_rad"] < env.config.home_tolerance_rad  # it did come home


def test_home_gap_is_how_near_home_the_arm_came_after_leaving():
    env = make_egg_env(seed=0, time_limit_steps=30, **SMALL)
    td = env.reset()
    for _ in range(30):  # hold the home pose: it never leaves
        td = _hold(env, td, 1)
        if td["done"].item():
            break
    assert env.last_outcome["home_gap_rad"] is None
    env = make_egg_env(seed=0, time_limit_steps=40, **SMALL)
    td = env.reset()
    home = torch.tensor(env.home_qpos, dtype=torch.float32)
    away = home.clone()
    away[5] -= 0.4  # wrist pitch out, then back to 0.15 rad short of home: a stalled exit
    near = home.clone()
    near[5] -= 0.15
    for k in range(40):
        td["action"] = away if k < 15 else near
        td = env.step(td)["next"]
    assert "timeout" in env.last_outcome["reasons"]
    assert abs(env.last_outcome["home_gap_rad"] - 0.15) < 0.03
    # left home, but the episode ended before home could end it: no gap (not an infinite one in the JSON)
    env = make_egg_env(seed=0, time_limit_steps=8, min_steps_before_home_end=10, **SMALL)
    td = env.reset()
    for _ in range(8):
        td["action"] = away
        td = env.step(td)["next"]
    assert "timeout" in env.last_outcome["reasons"] and env.last_outcome["home_gap_rad"] is None


def test_time_limit_truncates():
    env = make_egg_env(seed=0, time_limit_steps=4, **SMALL)
    td = env.reset()
    n = 0
    while not td["done"].item():
        td = _hold(env, td, 1)
        n += 1
    assert n == 4
    assert td["truncated"].item() and not td["terminated"].item()
    assert "timeout" in env.last_outcome["reasons"]

"""Per-episode variation and contact details of the egg task that make feedback necessary (real MuJoCo)."""

from __future__ import annotations

import numpy as np

from envs import make_egg_env
from tests.test_env_task import _hold

SMALL = dict(n_particles=30, sim_seconds_per_step=0.05)


def test_cook_rate_differs_between_episodes_within_the_jitter():
    rates = []
    for seed in range(6):
        env = make_egg_env(seed=seed, **SMALL)
        env.reset()
        rates.append(env.task.cook_rate)
        cfg = env.config
        env.close()
    rates = np.array(rates)
    assert np.all(rates >= cfg.cook_rate * (1 - cfg.cook_rate_jitter) - 1e-12)
    assert np.all(rates <= cfg.cook_rate * (1 + cfg.cook_rate_jitter) + 1e-12)
    assert rates.max() / rates.min() > 1.1  # the egg is done at different moments
    env = make_egg_env(seed=3, cook_rate_jitter=0.0, **SMALL)
    env.reset()
    assert env.task.cook_rate == env.config.cook_rate
    env.close()


def test_faster_egg_cooks_faster_under_the_same_heat():
    """Same seed (same pour, hot spots, heat), only the cook rate differs: doneness follows it."""
    done = {}
    for rate in (0.010, 0.020):
        env = make_egg_env(seed=0, cook_speed=4.0, cook_rate=rate, cook_rate_jitter=0.0, **SMALL)
        td = env.reset()
        _hold(env, td, 30)
        p = env.physics
        done[rate] = float(p.doneness()[p.egg_mask()].mean())
        env.close()
    assert done[0.020] > 1.5 * done[0.010] > 0.0


def test_nothing_rests_on_the_rounded_rim():
    """A particle dropped onto the inner edge of the wall top rolls off (a flat top held raw egg out of the
    heat for a whole episode)."""
    env = make_egg_env(seed=0, **SMALL)
    td = env.reset()
    p = env.physics
    pos = p.particle_pos()
    c, r = p.pan_centre(), float(p.particle_radius()[0])
    ang = 0.6
    rim_r = p.pan_radius() + 0.002  # over the wall, just outside its inner face
    pos[0] = [c[0] + rim_r * np.cos(ang), c[1] + rim_r * np.sin(ang), p.pan_rim_height() + r + 0.001]
    p.set_particle_pos(pos)
    _hold(env, td, 20)  # 1 s
    assert p.particle_pos()[0, 2] < p.pan_rim_height()  # fell off the rim (in or out)
    env.close()


def _bonds_with_pieces(ingredient: str) -> tuple[int, int]:
    """(bonds touching a piece, egg-egg bonds) after a few steps with every egg particle cooked."""
    env = make_egg_env(ingredient, seed=0, **SMALL)
    td = env.reset()
    p = env.physics
    p.egg.doneness[p.is_egg] = 1.0  # cooked egg: firm, forms no new bonds by itself
    _hold(env, td, 4)
    pairs = p.bonds()
    piece = ~p.is_egg
    with_piece = int(sum(piece[a] or piece[b] for a, b in pairs))
    env.close()
    return with_piece, len(pairs) - with_piece


def test_melted_cheese_pieces_stick_to_cooked_egg():
    cheese_piece_bonds, cheese_egg_bonds = _bonds_with_pieces("cheese")
    corn_piece_bonds, corn_egg_bonds = _bonds_with_pieces("corn")
    assert cheese_piece_bonds > 0
    assert corn_piece_bonds == 0 and corn_egg_bonds == 0 and cheese_egg_bonds == 0

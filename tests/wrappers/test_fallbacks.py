"""The model-free CartPole fallback: what the guard executes once the shift alarm fires must
keep the pole up where the world changed, or guarding does harm."""

import gymnasium as gym
import numpy as np
import pytest

from uaq_monitor.envs.fallbacks import CARTPOLE_GAIN, cartpole_balance
from uaq_monitor.envs.shifts import ShiftedCartPole


@pytest.mark.parametrize("scenario", ["none", "physics-gravity", "physics-length", "length-x10",
                                      "gravity-x0.5", "cartmass-x5"])  # fmt: skip
def test_the_fallback_alone_balances_the_changed_physics_for_a_whole_episode(scenario):
    for seed in range(5):
        env = ShiftedCartPole(gym.make("CartPole-v1"), scenario, onset=0, seed=seed)
        obs, _ = env.reset(seed=seed)
        for t in range(500):
            obs, _, terminated, truncated, _ = env.step(cartpole_balance(obs))
            assert not terminated, (seed, t)
            if truncated:
                break
        assert truncated and t == 499


def test_the_gain_is_the_lqr_of_gymnasiums_linearised_cartpole():
    linalg = pytest.importorskip("scipy.linalg")
    base = gym.make("CartPole-v1").unwrapped
    g, mp, half = base.gravity, base.masspole, base.length
    total = base.masspole + base.masscart
    den = half * (4.0 / 3.0 - mp / total)  # theta'' = (g theta - u / total) / den, linearised
    a = np.array([[0, 1, 0, 0], [0, 0, -mp * half * g / (total * den), 0], [0, 0, 0, 1],
                  [0, 0, g / den, 0]])  # fmt: skip
    b = np.array([[0], [1 / total + mp * half / (total**2 * den)], [0], [-1 / (total * den)]])
    p = linalg.solve_continuous_are(a, b, np.diag([0.01, 0.01, 10.0, 1.0]), np.eye(1))
    k = -(b.T @ p).ravel()  # u = -(b'p) s: push right (u > 0) where -(b'p) . s > 0
    np.testing.assert_allclose(k / k[2], CARTPOLE_GAIN, atol=5e-4)


def test_a_missing_reading_counts_as_zero():
    assert cartpole_balance([np.nan, 0.0, 0.01, 0.0]) == cartpole_balance([0.0, 0.0, 0.01, 0.0])
    assert cartpole_balance([0.0, 0.0, -0.01, np.nan]) == 0

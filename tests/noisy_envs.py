"""Envs with noise of their own, built alike (the same construction seed), as a
calibration's ``make_env()`` builds its rows: what the tests of side-by-side and reused play
run on."""

import gymnasium as gym

from uaq_monitor.envs.shifts import NominalVariant


def obs_noise_cartpole() -> gym.Env:
    """CartPole's obs-noise nominal variant, construction seed 0."""
    return NominalVariant(gym.make("CartPole-v1"), "obs-noise", seed=0)

"""Fallback policies that need no model (numpy only), for ``Guard.load(...,
fallback_policy=...)``: what the guard executes once the shift alarm fires.

A constant fallback action is rarely safe: in CartPole, pushing one way tips the pole within
a few steps. A fallback should be a policy that keeps the system safe without the learned
model, even if it is not good at the task.
"""

from __future__ import annotations

import numpy as np

#: The gain of :func:`cartpole_balance` on (x, x_dot, theta, theta_dot), scaled to the angle's:
#: the LQR gain of gymnasium's CartPole linearised about the upright pole (gravity 9.8, cart
#: 1.0, pole 0.1 of half-length 0.5, force 10), Q = diag(0.01, 0.01, 10, 1), R = 1, rounded;
#: tests/wrappers/test_fallbacks.py derives it again.
CARTPOLE_GAIN = (0.004, 0.022, 1.0, 0.254)


def cartpole_balance(obs) -> int:
    """CartPole: a bang-bang linear-quadratic regulator, push right where
    ``CARTPOLE_GAIN . obs > 0``: mostly the pole's angle and angular velocity, a little of
    the cart's position and velocity, so that the pole stays up and the cart drifts back.
    Played alone from the reset (seeds 0..19) it keeps the pole up for 500 steps under 5x
    gravity, a 3x or a 10x longer pole, where pushing on the angle plus half its velocity
    alone (this function before 2026-12-24) fell after 200, 491 and 430 steps on average
    (the actuator fault: 257 steps against 152; a noisy sensor: 235 against 282, the one
    case where the older rule lasts longer). A missing reading (NaN) counts as 0."""
    x = np.nan_to_num(np.asarray(obs, dtype=np.float64).reshape(-1))
    return int(x @ _GAIN > 0.0)


_GAIN = np.asarray(CARTPOLE_GAIN)

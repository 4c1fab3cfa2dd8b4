"""Fallback policies that need no model (numpy only), for ``Guard.load(...,
fallback_policy=...)``: what the guard executes once the shift alarm fires.

A constant fallback action is rarely safe: in CartPole, pushing one way tips the pole within
a few steps. A fallback should be a policy that keeps the system safe without the learned
model, even if it is not good at the task.
"""

from __future__ import annotations

import numpy as np


def cartpole_balance(obs) -> int:
    """CartPole: push the cart towards where the pole is falling (angle plus half its
    angular velocity). Keeps the pole up, lets the cart drift."""
    x = np.asarray(obs, dtype=np.float64).reshape(-1)
    return int(np.nan_to_num(x[2] + 0.5 * x[3]) > 0.0)

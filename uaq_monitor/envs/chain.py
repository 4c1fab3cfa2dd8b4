"""The chain world of the paper's Section 3.1 (Figure 1a).

States 0..6 on a line. An episode starts uniformly in {1, ..., 5}; action 0 moves left, action 1
moves right. Reaching 0 or 6 gives reward 1 and terminates the episode; every other step gives 0.
The observation is the position as a float32 vector of shape [1], so that a Q-network can be
queried at any real position, in particular at positions outside [0, 6] (the OOD states).

Optimal values: ``Q*(s, a) = gamma ** d(s')`` where ``s'`` is the next position and ``d`` its
distance to the nearest end (0 when ``s'`` is an end).
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
from gymnasium import spaces

N_STATES = 7
LEFT, RIGHT = 0, 1


def optimal_q(positions, gamma: float) -> np.ndarray:
    """``Q*`` of the chain world at integer positions in 1..5, shape [n, 2]."""
    pos = np.asarray(positions, dtype=np.int64).reshape(-1)
    if np.any((pos < 1) | (pos > N_STATES - 2)):
        raise ValueError(f"Q* is defined for non-terminal positions 1..{N_STATES - 2}, got {pos}")
    nxt = np.stack([pos - 1, pos + 1], axis=1)
    dist = np.minimum(nxt, N_STATES - 1 - nxt)
    return gamma**dist


class ChainEnv(gym.Env):
    """Seven-state chain; see the module docstring."""

    metadata = {"render_modes": []}

    def __init__(self) -> None:
        # Positions are integers 0..6 in training; the space is wider so that OOD positions
        # (the paper's figure spans -10..16) are valid inputs of the same type.
        self.observation_space = spaces.Box(low=-20.0, high=26.0, shape=(1,), dtype=np.float32)
        self.action_space = spaces.Discrete(2)
        self._pos = 0

    def _obs(self) -> np.ndarray:
        return np.array([self._pos], dtype=np.float32)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self._pos = int(self.np_random.integers(1, N_STATES - 1))
        return self._obs(), {}

    def step(self, action):
        if not self.action_space.contains(action):
            raise ValueError(f"action must be 0 (left) or 1 (right), got {action!r}")
        self._pos += -1 if int(action) == LEFT else 1
        terminated = self._pos in (0, N_STATES - 1)
        return self._obs(), float(terminated), terminated, False, {}

"""Uniform experience replay that stores each observation once.

A transition ``(s_t, a_t, r_t, terminated_t, s_{t+1})`` lives at slot ``t`` of a ring buffer and
its next observation is the observation at slot ``t + 1`` (the next step's ``s``), so frames are
not stored twice (the same saving as SB3's ``optimize_memory_usage``). When an episode ends, the
final observation is written to the next slot as an observation-only entry, and the slot is
marked invalid as a transition start. Observations keep their dtype: uint8 frames stay uint8.

``terminated`` (not ``truncated``) stops bootstrapping: a time-limit cut is not a terminal state,
as in SB3's ``handle_timeout_termination``.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch


class ReplayBatch(NamedTuple):
    """A sampled batch; B = batch size."""

    obs: torch.Tensor  #: [B, *obs_shape], stored dtype
    actions: torch.Tensor  #: [B] int64
    rewards: torch.Tensor  #: [B] float32
    terminated: torch.Tensor  #: [B] float32, 1.0 where s' is terminal
    next_obs: torch.Tensor  #: [B, *obs_shape]
    masks: torch.Tensor | None  #: [B, K] float32 bootstrap masks, or None


class ReplayBuffer:
    """Ring buffer of ``capacity`` slots; see the module docstring.

    Args:
        capacity: number of slots (transitions plus one slot per episode end).
        obs_shape: shape of one observation.
        obs_dtype: storage dtype of observations (uint8 for frames).
        n_heads: if > 0, a Bernoulli(``bootstrap_prob``) mask [n_heads] is drawn per transition.
        bootstrap_prob: probability that a transition trains each ensemble member.
    """

    def __init__(
        self,
        capacity: int,
        obs_shape: tuple[int, ...],
        obs_dtype: np.dtype,
        *,
        n_heads: int = 0,
        bootstrap_prob: float = 1.0,
    ) -> None:
        if capacity < 2:
            raise ValueError(f"capacity must be >= 2, got {capacity}")
        self.capacity = int(capacity)
        self.obs = np.zeros((self.capacity, *obs_shape), dtype=obs_dtype)
        self.actions = np.zeros(self.capacity, dtype=np.int64)
        self.rewards = np.zeros(self.capacity, dtype=np.float32)
        self.terminated = np.zeros(self.capacity, dtype=np.float32)
        # valid[i]: slot i starts a transition whose next observation is in slot i + 1.
        self.valid = np.zeros(self.capacity, dtype=bool)
        self.masks = np.zeros((self.capacity, n_heads), dtype=np.float32) if n_heads > 0 else None
        self.bootstrap_prob = float(bootstrap_prob)
        self.pos = 0  # next slot to write
        self.filled = 0  # slots written so far (<= capacity)
        self._pending = False  # slot pos-1 holds s_t awaiting its action and successor

    def __len__(self) -> int:
        """Number of sampleable transitions."""
        return int(self.valid.sum())

    def _write_obs(self, obs: np.ndarray) -> int:
        slot = self.pos
        self.obs[slot] = obs
        self.valid[slot] = False  # its old successor is gone; set once the transition completes
        self.pos = (slot + 1) % self.capacity
        self.filled = min(self.filled + 1, self.capacity)
        return slot

    def add(
        self,
        obs: np.ndarray,
        action: int,
        reward: float,
        next_obs: np.ndarray,
        terminated: bool,
        episode_end: bool,
        rng: np.random.Generator | None = None,
    ) -> None:
        """Store one environment step.

        ``obs`` is written only when it is not already the pending successor of the previous
        step (i.e. at the first step of an episode). ``episode_end`` (terminated or truncated)
        writes ``next_obs`` as the final observation of the episode.
        """
        slot = (self.pos - 1) % self.capacity if self._pending else self._write_obs(obs)
        self.actions[slot] = action
        self.rewards[slot] = reward
        self.terminated[slot] = float(terminated)
        if self.masks is not None:
            gen = rng if rng is not None else np.random.default_rng()
            self.masks[slot] = gen.random(self.masks.shape[1]) < self.bootstrap_prob
        self._write_obs(next_obs)
        self.valid[slot] = True
        # The final observation of an episode is never a transition start.
        self._pending = not episode_end

    #: The arrays :meth:`state` returns (``masks`` only with bootstrap heads).
    ARRAYS = ("obs", "actions", "rewards", "terminated", "valid", "masks")

    def state(self) -> tuple[dict[str, np.ndarray], dict[str, int]]:
        """What a checkpoint needs: the arrays (by name) and the write position."""
        arrays = {n: getattr(self, n) for n in self.ARRAYS if getattr(self, n) is not None}
        return arrays, {"pos": self.pos, "filled": self.filled}

    def restore(self, arrays, position: dict[str, int]) -> None:
        """Load :meth:`state`'s record into this buffer (of the same shapes). The episode
        that was running is dropped: its last stored observation ends it."""
        for name in self.ARRAYS:
            if getattr(self, name) is not None:
                getattr(self, name)[...] = arrays[name]
        self.pos, self.filled = int(position["pos"]), int(position["filled"])
        self._pending = False

    def sample(self, batch_size: int, rng: np.random.Generator) -> ReplayBatch:
        """Uniform sample of ``batch_size`` valid transitions (with replacement)."""
        if not self.valid.any():
            raise ValueError("the replay buffer holds no complete transition yet")
        n = self.filled
        idx = rng.integers(0, n, size=batch_size)
        bad = ~self.valid[idx]
        while bad.any():  # few invalid slots (one per episode), so this rarely loops
            idx[bad] = rng.integers(0, n, size=int(bad.sum()))
            bad = ~self.valid[idx]
        nxt = (idx + 1) % self.capacity
        return ReplayBatch(
            obs=torch.from_numpy(self.obs[idx]),
            actions=torch.from_numpy(self.actions[idx]),
            rewards=torch.from_numpy(self.rewards[idx]),
            terminated=torch.from_numpy(self.terminated[idx]),
            next_obs=torch.from_numpy(self.obs[nxt]),
            masks=None if self.masks is None else torch.from_numpy(self.masks[idx]),
        )

"""Greedy rollouts: the evaluation return and the in-distribution evaluation states.

The policy is any callable mapping a batch of observations [B, *obs_shape] to actions [B], so
the same code evaluates a torch network, an exported ONNX model or a guarded policy.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

Policy = Callable[[np.ndarray], np.ndarray]
#: Evaluation episodes of run seed s start at seed EVAL_SEED_OFFSET + s, apart from training.
EVAL_SEED_OFFSET = 1_000_000


@dataclass
class RolloutResult:
    """``states`` [T, *obs_shape]: every observation the policy acted on, in visit order."""

    returns: list[float]
    lengths: list[int]
    states: np.ndarray
    seeds: list[int]

    @property
    def mean_return(self) -> float:
        return float(np.mean(self.returns))

    @property
    def std_return(self) -> float:
        return float(np.std(self.returns))


def rollout(policy: Policy, env_id: str, episodes: int, seed: int) -> RolloutResult:
    """Run ``episodes`` greedy episodes; episode i is reset with seed ``seed + i``."""
    from uaq_monitor.envs import make_env

    env = make_env(env_id)
    returns: list[float] = []
    lengths: list[int] = []
    states: list[np.ndarray] = []
    seeds = [seed + i for i in range(episodes)]
    try:
        for ep_seed in seeds:
            obs, _ = env.reset(seed=ep_seed)
            total, length, done = 0.0, 0, False
            while not done:
                states.append(np.asarray(obs))
                action = int(np.asarray(policy(np.asarray(obs)[None]))[0])
                obs, reward, terminated, truncated, _ = env.step(action)
                total += float(reward)
                length += 1
                done = terminated or truncated
            returns.append(total)
            lengths.append(length)
    finally:
        env.close()
    return RolloutResult(returns, lengths, np.stack(states), seeds)

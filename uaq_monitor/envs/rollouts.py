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
    """``states`` [T, *obs_shape]: every observation the policy acted on, in visit order;
    ``actions`` [T] the actions taken on them and ``next_states`` [T, *obs_shape] the
    observations that followed (the transitions, for the dynamics model)."""

    returns: list[float]
    lengths: list[int]
    states: np.ndarray
    seeds: list[int]
    actions: np.ndarray | None = None
    next_states: np.ndarray | None = None

    @property
    def mean_return(self) -> float:
        return float(np.mean(self.returns))

    @property
    def std_return(self) -> float:
        return float(np.std(self.returns))


def rollout(
    policy: Policy, env_id: str, episodes: int, seed: int, epsilon: float = 0.0
) -> RolloutResult:
    """Run ``episodes`` greedy episodes; episode i is reset with seed ``seed + i``. With
    ``epsilon > 0`` that share of actions is uniformly random (seeded by ``seed``): wider
    coverage of the transitions, for fitting a dynamics model."""
    from uaq_monitor.envs import make_env

    env = make_env(env_id)
    rng = np.random.default_rng(seed)
    n_actions = int(getattr(env.action_space, "n", 0))
    returns: list[float] = []
    lengths: list[int] = []
    states: list[np.ndarray] = []
    actions: list[int] = []
    nexts: list[np.ndarray] = []
    seeds = [seed + i for i in range(episodes)]
    try:
        for ep_seed in seeds:
            obs, _ = env.reset(seed=ep_seed)
            total, length, done = 0.0, 0, False
            while not done:
                states.append(np.asarray(obs))
                if epsilon > 0 and rng.random() < epsilon:
                    action = int(rng.integers(n_actions))
                else:
                    action = int(np.asarray(policy(np.asarray(obs)[None]))[0])
                obs, reward, terminated, truncated, _ = env.step(action)
                actions.append(action)
                nexts.append(np.asarray(obs))
                total += float(reward)
                length += 1
                done = terminated or truncated
            returns.append(total)
            lengths.append(length)
    finally:
        env.close()
    return RolloutResult(returns, lengths, np.stack(states), seeds, np.asarray(actions),
                         np.stack(nexts))  # fmt: skip

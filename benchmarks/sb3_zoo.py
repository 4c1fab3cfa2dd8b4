"""Stable-Baselines3 agents trained with the RL Baselines3 Zoo's CartPole hyperparameters
(Raffin 2020, ``hyperparams/{dqn,ppo,a2c}.yml``, CartPole-v1 entries), which the paper used
for its A2C / PPO baselines and its Table 3. One home for those settings in the benchmarks.

Each agent is saved as an SB3 zip under a cache folder and reused when it is there.
"""

from __future__ import annotations

import time
from pathlib import Path

#: The Zoo's CartPole-v1 settings: (constructor kwargs, n_envs, total timesteps).
ZOO = {
    "dqn": (
        dict(
            learning_rate=2.3e-3,
            batch_size=64,
            buffer_size=100_000,
            learning_starts=1000,
            gamma=0.99,
            target_update_interval=10,
            train_freq=256,
            gradient_steps=128,
            exploration_fraction=0.16,
            exploration_final_eps=0.04,
            policy_kwargs=dict(net_arch=[256, 256]),
        ),
        1,
        50_000,
    ),
    # The Zoo's learning_rate and clip_range are linear schedules (lin_0.001, lin_0.2).
    "ppo": (
        dict(
            n_steps=32,
            batch_size=256,
            gae_lambda=0.8,
            gamma=0.98,
            n_epochs=20,
            ent_coef=0.0,
            learning_rate="lin_0.001",
            clip_range="lin_0.2",
        ),
        8,
        100_000,
    ),
    "a2c": (dict(ent_coef=0.0), 8, 500_000),
}


def _schedules(kwargs: dict) -> dict:
    out = dict(kwargs)
    for key, value in kwargs.items():
        if isinstance(value, str) and value.startswith("lin_"):
            start = float(value[4:])
            out[key] = lambda progress, start=start: progress * start
    return out


def train_sb3(algo: str, env_id: str, seed: int, path: Path, steps: int | None = None) -> float:
    """Train (unless ``path`` exists) and save an SB3 agent; returns the training seconds
    (0 when reused)."""
    if path.is_file():
        return 0.0
    import torch
    from stable_baselines3 import A2C, DQN, PPO
    from stable_baselines3.common.env_util import make_vec_env

    torch.set_num_threads(1)
    kwargs, n_envs, default_steps = ZOO[algo]
    cls = {"dqn": DQN, "ppo": PPO, "a2c": A2C}[algo]
    env = make_vec_env(env_id, n_envs=n_envs, seed=seed)
    model = cls("MlpPolicy", env, seed=seed, device="cpu", **_schedules(kwargs))
    t0 = time.perf_counter()
    model.learn(total_timesteps=steps or default_steps)
    path.parent.mkdir(parents=True, exist_ok=True)
    model.save(path)
    return time.perf_counter() - t0

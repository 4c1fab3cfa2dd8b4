"""Atari 2600 games, preprocessed as Stable-Baselines3's ``AtariWrapper`` (which the paper used).

Both builders start from ``gymnasium.make(env_id)`` with the emulator's own frame skip off and
apply, in SB3's order:

* gymnasium's ``AtariPreprocessing``: up to 30 no-op actions on reset, frame skip 4 with a
  max-pool over the last two frames, 84x84 grayscale (``cv2.INTER_AREA``), uint8;
* training only: a life lost ends the episode (:class:`EpisodicLife`, SB3's
  ``EpisodicLifeEnv``: the next reset continues the same game);
* FIRE after reset on games whose second action is FIRE (SB3's ``FireResetEnv``); the
  evaluation env also presses FIRE after a lost life, since its episodes span all lives;
* training only: rewards clipped to their sign (SB3's ``ClipRewardEnv``);
* gymnasium's ``FrameStackObservation`` of the last 4 frames, zero-padded at reset like SB3's
  ``VecFrameStack``: observations are uint8 ``[4, 84, 84]`` (channel first, no scaling; the
  network and the exported graph divide by 255).

Evaluation episodes are whole games with the raw score, cut after ``EVAL_MAX_STEPS`` agent
steps (108,000 frames, the usual 30 minutes of play).

``*NoFrameskip-v4`` ids match SB3's default (no sticky actions); ``ALE/*-v5`` ids keep ALE's
sticky actions (repeat probability 0.25) and get ``frameskip=1``.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

from uaq_monitor.envs import is_atari

#: The paper's five games (Table 1).
GAMES = ("Pong", "Breakout", "Seaquest", "Qbert", "RoadRunner")
FRAME_STACK = 4
SCREEN_SIZE = 84
NOOP_MAX = 30
FRAME_SKIP = 4
#: Agent steps after which an evaluation episode is cut (108,000 emulator frames).
EVAL_MAX_STEPS = 27_000


def game_env_id(game: str) -> str:
    """The env id of one of the paper's games: ``'Pong'`` -> ``'PongNoFrameskip-v4'``."""
    if is_atari(game):
        return game
    return f"{game}NoFrameskip-v4"


def game_name(env_id: str) -> str:
    """``'PongNoFrameskip-v4'`` / ``'ALE/Pong-v5'`` -> ``'Pong'``."""
    name = env_id.removeprefix("ALE/").split("-")[0]
    return name.removesuffix("NoFrameskip")


def register_atari() -> None:
    """Register ALE's games with gymnasium; one-line errors name the ``atari`` extra."""
    from uaq_monitor.errors import require

    ale_py = require("ale_py", "atari")
    require("cv2", "atari")  # AtariPreprocessing resizes with OpenCV
    gym.register_envs(ale_py)


def _base(env_id: str, **kwargs: Any) -> gym.Env:
    if env_id.startswith("ALE/"):
        kwargs.setdefault("frameskip", 1)  # AtariPreprocessing skips frames
    from uaq_monitor.envs import make_env

    env = make_env(env_id, raw=True, **kwargs)
    return gym.wrappers.AtariPreprocessing(
        env,
        noop_max=NOOP_MAX,
        frame_skip=FRAME_SKIP,
        screen_size=SCREEN_SIZE,
        terminal_on_life_loss=False,
        grayscale_obs=True,
        scale_obs=False,
    )


def make_train_env(env_id: str, **kwargs: Any):
    """The training env: episodes end on a lost life and rewards are clipped to their sign."""
    env = EpisodicLife(_base(env_id, **kwargs))
    if needs_fire(env):
        env = FireReset(env, after_life_loss=False)
    env = gym.wrappers.TransformReward(env, lambda r: float(np.sign(r)))
    return gym.wrappers.FrameStackObservation(env, FRAME_STACK, padding_type="zero")


def make_eval_env(env_id: str, *, max_episode_steps: int = EVAL_MAX_STEPS, **kwargs: Any):
    """The evaluation env: whole games, the raw score, at most ``max_episode_steps`` steps."""
    env = _base(env_id, **kwargs)
    if needs_fire(env):
        env = FireReset(env, after_life_loss=True)
    env = gym.wrappers.FrameStackObservation(env, FRAME_STACK, padding_type="zero")
    return gym.wrappers.TimeLimit(env, max_episode_steps=max_episode_steps)


def needs_fire(env) -> bool:
    """SB3's rule: the game's action 1 is FIRE and it has at least 3 actions."""
    meanings = env.unwrapped.get_action_meanings()
    return len(meanings) >= 3 and meanings[1] == "FIRE"


class EpisodicLife(gym.Wrapper):
    """A lost life ends the episode (``terminated``); ``reset`` then continues the same game with
    one no-op step, and only starts a new game once the game is over or when ``reset`` is given
    a seed (SB3's ``EpisodicLifeEnv``; gymnasium's ``terminal_on_life_loss`` starts a new game
    on every reset instead)."""

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        self.lives = 0
        self.game_over = True

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        self.game_over = terminated or truncated
        lives = self.env.unwrapped.ale.lives()
        if 0 < lives < self.lives:
            terminated = True
        self.lives = lives
        return obs, reward, terminated, truncated, info

    def reset(self, *, seed=None, options=None):
        if self.game_over or seed is not None or options is not None:
            obs, info = self.env.reset(seed=seed, options=options)
        else:
            obs, _, terminated, truncated, info = self.env.step(0)
            if terminated or truncated:
                obs, info = self.env.reset()
        self.game_over = False
        self.lives = self.env.unwrapped.ale.lives()
        return obs, info


class FireReset(gym.Wrapper):
    """Press FIRE (then action 2, as SB3) after ``reset``; with ``after_life_loss`` also FIRE
    after each lost life: games that need FIRE to serve the ball otherwise stall."""

    def __init__(self, env: gym.Env, *, after_life_loss: bool) -> None:
        super().__init__(env)
        self.after_life_loss = after_life_loss
        self.lives = 0

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        for action in (1, 2):
            obs, _, terminated, truncated, info = self.env.step(action)
            if terminated or truncated:
                obs, info = self.env.reset(**kwargs)
        self.lives = self.env.unwrapped.ale.lives()
        return obs, info

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        lives = self.env.unwrapped.ale.lives()
        if self.after_life_loss and lives < self.lives and not (terminated or truncated):
            obs, fire_reward, terminated, truncated, info = self.env.step(1)
            reward += fire_reward
            lives = self.env.unwrapped.ale.lives()
        self.lives = lives
        return obs, reward, terminated, truncated, info


def random_policy_states(env_id: str, n: int, seed: int, *, stride: int = 4) -> np.ndarray:
    """``n`` preprocessed frame stacks uint8 [n, 4, 84, 84] from uniformly random play of the
    evaluation env: every ``stride``-th state of episodes reset with seeds ``seed``,
    ``seed + 1``, ...; the same arguments give the same states."""
    if n < 1 or stride < 1:
        raise ValueError(f"n and stride must be >= 1, got n={n}, stride={stride}")
    from uaq_monitor.envs import make_env

    env = make_env(env_id)
    rng = np.random.default_rng(seed)
    env.action_space.seed(seed)
    out = np.empty((n, *env.observation_space.shape), dtype=np.uint8)
    k, t, episode = 0, 0, 0
    try:
        obs, _ = env.reset(seed=seed)
        while k < n:
            if t % stride == 0:
                out[k] = obs
                k += 1
            obs, _, terminated, truncated, _ = env.step(int(rng.integers(env.action_space.n)))
            t += 1
            if terminated or truncated:
                episode += 1
                obs, _ = env.reset(seed=seed + episode)
    finally:
        env.close()
    return out

"""In-game shifts of an Atari agent's own game: what a deployed Atari agent meets.

Two kinds:

* **the game's settings**, for the whole game (the ALE sets them at reset): each other game
  mode and difficulty the game offers (``ale.getAvailableModes()`` /
  ``getAvailableDifficulties()``), and sticky actions (``repeat_action_probability`` 0.25:
  the emulator repeats the previous action with that probability, as in Machado et al.
  2018's evaluation protocol);
* **frame faults** from an env step on (:class:`FrameFault`, on the preprocessed uint8
  ``[4, 84, 84]`` frame stack the agent sees): Gaussian pixel noise, a frozen camera (the
  stack stops changing), a dropped stack slot (the newest frame black), brightness x0.5.

:func:`atari_scenarios` lists them for a game; :func:`make_atari_shifted` builds the
evaluation env (``uaq_monitor.envs.atari.make_eval_env``) with one switched on.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

from uaq_monitor.envs import episode_rng, wrapper_rng

#: Frame faults: name -> what it does to the stack (from the onset on).
FRAME_FAULTS = {
    "pixel-noise": "Gaussian noise of std 25 grey levels on every pixel, clipped to 0..255",
    "frozen-frame": "the camera freezes: the stack of the onset step, for ever",
    "dropped-slot": "the newest frame of the stack is black (a frame lost in transfer)",
    "brightness-0.5": "every pixel at half its grey level",
}
#: Sticky actions of the ALE's v5 protocol.
STICKY = 0.25


def atari_scenarios(env_id: str) -> tuple[str, ...]:
    """Every in-game shift of ``env_id``'s game: ``mode-M`` and ``difficulty-D`` for each
    non-default mode and difficulty, ``sticky-0.25``, then the frame faults."""
    from uaq_monitor.envs import make_env

    env = make_env(env_id, raw=True)
    try:
        ale = env.unwrapped.ale
        modes, difficulties = ale.getAvailableModes(), ale.getAvailableDifficulties()
    finally:
        env.close()
    settings = [f"mode-{m}" for m in modes[1:]] + [f"difficulty-{d}" for d in difficulties[1:]]
    return (*settings, f"sticky-{STICKY}", *FRAME_FAULTS)


def whole_game(scenario: str) -> bool:
    """A game setting (on from the reset), not a frame fault (on from its onset)."""
    return scenario not in FRAME_FAULTS


def make_atari_shifted(env_id: str, scenario: str, onset: int = 0, seed: int = 0) -> gym.Env:
    """The evaluation env of ``env_id`` with ``scenario`` on: a game setting from the reset
    (``onset`` ignored), a frame fault from env step ``onset``; ``'none'``: nominal."""
    from uaq_monitor.envs import make_env

    kwargs: dict[str, Any] = {}
    if scenario.startswith("mode-"):
        kwargs["mode"] = int(scenario.removeprefix("mode-"))
    elif scenario.startswith("difficulty-"):
        kwargs["difficulty"] = int(scenario.removeprefix("difficulty-"))
    elif scenario.startswith("sticky-"):
        kwargs["repeat_action_probability"] = float(scenario.removeprefix("sticky-"))
    elif scenario not in FRAME_FAULTS and scenario != "none":
        raise ValueError(f"unknown Atari scenario {scenario!r}; known: {atari_scenarios(env_id)}")
    env = make_env(env_id, **kwargs)
    return FrameFault(env, scenario, onset, seed) if scenario in FRAME_FAULTS else env


class FrameFault(gym.Wrapper):
    """A fault of the uint8 frame stack from env step ``onset`` (0-based) on."""

    def __init__(self, env: gym.Env, fault: str, onset: int, seed: int = 0) -> None:
        if fault not in FRAME_FAULTS:
            raise ValueError(f"unknown frame fault {fault!r}; known: {sorted(FRAME_FAULTS)}")
        if onset < 0:
            raise ValueError(f"onset must be >= 0, got {onset}")
        super().__init__(env)
        self.fault, self.onset = fault, int(onset)
        self.rng = wrapper_rng(seed, "FrameFault")
        self.t, self._frozen = 0, None

    def reset(self, **kwargs):
        self.rng = episode_rng(self.rng, kwargs.get("seed"), "FrameFault")
        obs, info = self.env.reset(**kwargs)
        self.t, self._frozen = 0, None
        return self._fault(obs), info

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        self.t += 1
        return self._fault(obs), reward, terminated, truncated, info

    def _fault(self, obs: np.ndarray) -> np.ndarray:
        if self.t < self.onset:
            return obs
        if self.fault == "pixel-noise":
            noisy = obs.astype(np.float32) + self.rng.normal(0.0, 25.0, obs.shape)
            return np.clip(np.rint(noisy), 0, 255).astype(np.uint8)
        if self.fault == "frozen-frame":
            if self._frozen is None:
                self._frozen = np.array(obs, copy=True)
            return self._frozen.copy()
        if self.fault == "dropped-slot":
            out = np.array(obs, copy=True)
            out[-1] = 0
            return out
        return (obs // 2).astype(np.uint8)  # brightness x0.5

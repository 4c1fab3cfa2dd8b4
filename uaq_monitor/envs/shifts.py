"""Distribution shifts injected into CartPole partway through an episode (``../SCENARIOS``).

``ShiftedCartPole(env, scenario, onset, seed)`` is a gymnasium wrapper: before step ``onset``
the env is untouched; from it on the scenario applies. Scenarios:

* ``paper-ood``: the observation becomes the paper's test OOD state c * (1, 1, 1, 1),
  c ~ U[-5, 5] drawn each step (the agent acts on it; the physics go on);
* ``sensor-noise`` / ``sensor-shutdown`` / ``sensor-calibration``: one sensor, chosen at
  random per episode, reads x + N(1, 2^2), 0, or 3x (Danesh & Fern 2021);
* ``physics-gravity``: gravity x5; ``physics-length``: pole length x3, with the derived
  ``polemass_length`` recomputed (Mohammed & Valdenegro-Toro 2021);
* ``wind``: an actuator fault: action 0 pushes with force 0 with probability 3/4.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np

SCENARIOS = (
    "paper-ood",
    "sensor-noise",
    "sensor-shutdown",
    "sensor-calibration",
    "physics-gravity",
    "physics-length",
    "wind",
)


class ShiftedCartPole(gym.Wrapper):
    """CartPole with ``scenario`` switched on at env step ``onset`` (0-based count of steps)."""

    def __init__(self, env: gym.Env, scenario: str, onset: int, seed: int = 0) -> None:
        if scenario not in SCENARIOS:
            raise ValueError(f"unknown scenario {scenario!r}; known: {SCENARIOS}")
        if onset < 0:
            raise ValueError(f"onset must be >= 0, got {onset}")
        super().__init__(env)
        self.scenario = scenario
        self.onset = int(onset)
        self.rng = np.random.default_rng(seed)
        base = env.unwrapped
        self._nominal = {k: getattr(base, k) for k in ("gravity", "length", "polemass_length",
                                                       "force_mag")}  # fmt: skip
        self.t = 0
        self.sensor = 0

    @property
    def active(self) -> bool:
        return self.t >= self.onset

    def _set_physics(self, on: bool) -> None:
        base = self.env.unwrapped
        for k, v in self._nominal.items():
            setattr(base, k, v)
        if not on:
            return
        if self.scenario == "physics-gravity":
            base.gravity = self._nominal["gravity"] * 5.0
        elif self.scenario == "physics-length":
            base.length = self._nominal["length"] * 3.0
            base.polemass_length = base.masspole * base.length  # derived: must follow

    def _observe(self, obs: np.ndarray) -> np.ndarray:
        if not self.active:
            return obs
        obs = np.array(obs, dtype=np.float32)
        s = self.scenario
        if s == "paper-ood":
            return np.full(4, self.rng.uniform(-5.0, 5.0), dtype=np.float32)
        if s == "sensor-noise":
            obs[self.sensor] += self.rng.normal(1.0, 2.0)
        elif s == "sensor-shutdown":
            obs[self.sensor] = 0.0
        elif s == "sensor-calibration":
            obs[self.sensor] *= 3.0
        return obs

    def reset(self, *, seed=None, options=None):
        self.t = 0
        self.sensor = int(self.rng.integers(4))
        self._set_physics(self.onset == 0)
        obs, info = self.env.reset(seed=seed, options=options)
        return self._observe(obs), info

    def step(self, action):
        base = self.env.unwrapped
        if self.active and self.scenario == "wind" and int(action) == 0:
            base.force_mag = 0.0 if self.rng.random() < 0.75 else self._nominal["force_mag"]
        obs, reward, terminated, truncated, info = self.env.step(action)
        base.force_mag = self._nominal["force_mag"]
        self.t += 1
        if self.t == self.onset:
            self._set_physics(True)
        info = dict(info)
        info["shift_active"] = self.active
        return self._observe(obs), reward, terminated, truncated, info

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

:data:`MORE_SCENARIOS` adds the rest of the literature's list (a sensor drift of +t/5000 per
step since the onset on one sensor, the physics grid of :data:`PHYSICS`, AR(1) observation
noise with coefficient 0.95 at the nominal noise strength); ``none`` is the nominal row.
:class:`NominalVariant` makes the nominal env itself noisy.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np

from uaq_monitor.envs import episode_rng, wrapper_rng

SCENARIOS = (
    "paper-ood",
    "sensor-noise",
    "sensor-shutdown",
    "sensor-calibration",
    "physics-gravity",
    "physics-length",
    "wind",
)
#: Physics changes (Mohammed & Valdenegro-Toro 2021's grid): scenario -> (attribute, factor).
#: Derived attributes (polemass_length, total_mass) are recomputed.
PHYSICS = {
    "physics-gravity": ("gravity", 5.0),
    "physics-length": ("length", 3.0),
    "gravity-x0.5": ("gravity", 0.5),
    "gravity-x2": ("gravity", 2.0),
    "length-x0.5": ("length", 0.5),
    "length-x10": ("length", 10.0),
    "cartmass-x5": ("masscart", 5.0),
    "force-x0.5": ("force_mag", 0.5),
    "force-x2": ("force_mag", 2.0),
}
#: Scenarios from the literature beyond the demo's seven (``../SCENARIOS``): a slow sensor
#: drift (Danesh & Fern 2021), the rest of the physics grid, autocorrelated observation noise
#: (DEXTER, Nasvytis et al. 2024).
MORE_SCENARIOS = ("sensor-drift", *[k for k in PHYSICS if k not in SCENARIOS], "ar1-noise")
#: Typical range of each CartPole observation: x and theta their termination bounds, the
#: velocities +-3 (beyond what a balancing policy visits). Noise levels are set from it.
CARTPOLE_RANGE = np.array([4.8, 6.0, 0.419, 6.0], dtype=np.float32)
#: Nominal observation noise: std 1% of the typical range (the ``obs-noise`` nominal variant,
#: and the strength of the ``ar1-noise`` shift).
NOISE_STD = 0.01 * CARTPOLE_RANGE


class ShiftedCartPole(gym.Wrapper):
    """CartPole with ``scenario`` switched on at env step ``onset`` (0-based count of steps)."""

    def __init__(self, env: gym.Env, scenario: str, onset: int, seed: int = 0) -> None:
        if scenario not in (*SCENARIOS, *MORE_SCENARIOS, "none"):
            raise ValueError(
                f"unknown scenario {scenario!r}; known: {(*SCENARIOS, *MORE_SCENARIOS, 'none')}"
            )
        if onset < 0:
            raise ValueError(f"onset must be >= 0, got {onset}")
        super().__init__(env)
        self.scenario = scenario
        self.onset = int(onset)
        self.rng = wrapper_rng(seed, "ShiftedCartPole")
        base = env.unwrapped
        physics = ("gravity", "length", "polemass_length", "force_mag", "masscart", "total_mass")
        self._nominal = {k: getattr(base, k) for k in physics}
        self.t = 0
        self.sensor = 0
        self._ar = np.zeros(4, dtype=np.float32)

    @property
    def active(self) -> bool:
        return self.t >= self.onset

    def _set_physics(self, on: bool) -> None:
        base = self.env.unwrapped
        for k, v in self._nominal.items():
            setattr(base, k, v)
        if not on or self.scenario not in PHYSICS:
            return
        attr, factor = PHYSICS[self.scenario]
        setattr(base, attr, self._nominal[attr] * factor)
        base.polemass_length = base.masspole * base.length  # derived: must follow
        base.total_mass = base.masspole + base.masscart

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
        elif s == "sensor-drift":
            obs[self.sensor] += (self.t - self.onset + 1) / 5000.0
        elif s == "ar1-noise":
            rho = 0.95
            step = self.rng.normal(0.0, 1.0, 4).astype(np.float32) * NOISE_STD
            self._ar = rho * self._ar + np.sqrt(1 - rho**2) * step
            obs += self._ar
        return obs

    def reset(self, *, seed=None, options=None):
        self.rng = episode_rng(self.rng, seed, "ShiftedCartPole")
        self.t = 0
        self.sensor = int(self.rng.integers(4))
        if self.scenario == "ar1-noise":  # (other scenarios keep their random streams)
            self._ar = self.rng.normal(0.0, 1.0, 4).astype(np.float32) * NOISE_STD
        self._set_physics(self.onset == 0)
        obs, info = self.env.reset(seed=seed, options=options)
        return self._observe(obs), info

    def step(self, action):
        base = self.env.unwrapped
        force = base.force_mag  # the current physics' (a force shift changes it)
        if self.active and self.scenario == "wind" and int(action) == 0:
            base.force_mag = 0.0 if self.rng.random() < 0.75 else force
        obs, reward, terminated, truncated, info = self.env.step(action)
        base.force_mag = force
        self.t += 1
        if self.t == self.onset:
            self._set_physics(True)
        info = dict(info)
        info["shift_active"] = self.active
        return self._observe(obs), reward, terminated, truncated, info


class NominalVariant(gym.Wrapper):
    """CartPole made non-deterministic, so that no monitor is tuned to a perfect fit:

    * ``deterministic``: unchanged;
    * ``obs-noise``: Gaussian observation noise, std :data:`NOISE_STD` (1% of each
      dimension's typical range), fresh each step;
    * ``force-jitter``: the push force is scaled by ``1 + N(0, 0.1^2)`` each step.

    Wrap it *inside* :class:`ShiftedCartPole`, so that the shifts apply on top.
    """

    VARIANTS = ("deterministic", "obs-noise", "force-jitter")

    def __init__(self, env: gym.Env, variant: str, seed: int = 0) -> None:
        if variant not in self.VARIANTS:
            raise ValueError(f"unknown nominal variant {variant!r}; known: {self.VARIANTS}")
        super().__init__(env)
        self.variant = variant
        self.rng = wrapper_rng(seed, "NominalVariant")

    def _noisy(self, obs):
        if self.variant != "obs-noise":
            return obs
        return (np.asarray(obs, np.float32) + self.rng.normal(0, 1, 4) * NOISE_STD).astype(
            np.float32
        )

    def reset(self, *, seed=None, options=None):
        self.rng = episode_rng(self.rng, seed, "NominalVariant")
        obs, info = self.env.reset(seed=seed, options=options)
        return self._noisy(obs), info

    def step(self, action):
        base = self.env.unwrapped
        force = base.force_mag
        if self.variant == "force-jitter":
            base.force_mag = force * (1.0 + 0.1 * float(self.rng.normal()))
        try:
            obs, reward, terminated, truncated, info = self.env.step(action)
        finally:
            base.force_mag = force
        return self._noisy(obs), reward, terminated, truncated, info

"""The peers' benchmark worlds, re-implemented from their code (``benchmarks/peers.py``).

DEXTER (Nasvytis et al., AAMAS 2024, ``LinasNas/DEXTER``, ``src/envs_discrete/cartpole.py``):
CartPole with 200-step episodes and Gaussian noise of a given strength, either on the
observation (**ARNO**: the agent sees ``state + noise``; a POMDP) or on the state after each
physics step (**ARNS**: the world itself is noisy). Nominal noise is white; the anomaly is the
same noise made autocorrelated from an injection step on: AR(1) with coefficient 0.95
(``(0.95,)``) or AR(2) with coefficients (0, 0.95) (``(0.0, 0.95)``). Each dimension's noise
sequence is drawn for the whole episode at reset and normalised to unit sample std (so the
marginal variance does not change; only the correlation does), times the per-dimension std
``NOISE_STD[kind] * strength``.

Registered ids (nominal, white noise): ``uaq/ARNO-CartPole-{Light,Medium,Strong}-v0`` and
``uaq/ARNS-CartPole-{Light,Medium,Strong}-v0`` at DEXTER's strengths (:data:`STRENGTHS`).
The benchmark builds the anomalous variant with ``gym.make(id, ar=(0.95,), injection=t)``.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
from gymnasium.envs.classic_control.cartpole import CartPoleEnv

from uaq_monitor.envs import episode_rng

#: Per-dimension noise std before the strength factor (DEXTER's ``mod_noise_std``).
NOISE_STD = {
    "ARNO": 0.25 * np.array([0.75, 0.5, 0.25, 0.4]),
    "ARNS": 0.025 * np.array([0.25, 0.45, 0.06, 0.5]),
}
#: DEXTER's noise strengths (README table): Light, Medium, Strong.
STRENGTHS = {
    "ARNO": {"Light": 1.5, "Medium": 5.0, "Strong": 7.0},
    "ARNS": {"Light": 1.0, "Medium": 10.0, "Strong": 17.5},
}
#: The anomalies: AR coefficients of the noise from the injection step on.
ANOMALIES = {"AR1": (0.95,), "AR2": (0.0, 0.95)}
#: DEXTER's episode length.
EPISODE_STEPS = 200


def env_id(kind: str, level: str) -> str:
    """The registered id of DEXTER's ``kind`` ('ARNO' / 'ARNS') at ``level``."""
    return f"uaq/{kind}-CartPole-{level}-v0"


def ar_noise(coeffs: tuple[float, ...], n: int, rng: np.random.Generator) -> np.ndarray:
    """An AR process ``x_t = sum_i coeffs[i] x_{t-1-i} + e_t`` of length ``n`` from
    ``x = 0`` (statsmodels' ``ArmaProcess.generate_sample``, which DEXTER uses), normalised to
    unit sample std; white noise for all-zero ``coeffs``."""
    from scipy.signal import lfilter

    e = rng.standard_normal(n)
    x = lfilter([1.0], np.r_[1.0, -np.asarray(coeffs, float)], e) if any(coeffs) else e
    return x / x.std()


class ARNoiseCartPole(CartPoleEnv):
    """DEXTER's ARNO / ARNS CartPole (see the module). ``kind``: 'ARNO' or 'ARNS';
    ``strength``: the noise strength; ``ar``: the AR coefficients from step ``injection`` on
    (``()``: white noise throughout, the nominal env). The noise is seeded by ``reset``'s
    seed. ``info["shift_active"]`` says whether the anomaly is on."""

    def __init__(self, kind: str = "ARNO", strength: float = 1.5, ar: tuple[float, ...] = (),
                 injection: int = 0, render_mode: str | None = None) -> None:  # fmt: skip
        if kind not in NOISE_STD:
            raise ValueError(f"kind must be one of {tuple(NOISE_STD)}, got {kind!r}")
        if not strength >= 0:
            raise ValueError(f"strength must be >= 0, got {strength}")
        if injection < 0:
            raise ValueError(f"injection must be >= 0, got {injection}")
        super().__init__(render_mode=render_mode)
        self.kind, self.strength = kind, float(strength)
        self.ar, self.injection = tuple(float(c) for c in ar), int(injection)
        self.std = NOISE_STD[kind] * self.strength
        self._rng = np.random.default_rng()
        self.t = 0

    def _draw(self) -> None:
        n = EPISODE_STEPS + 1
        white = np.stack([ar_noise((), n, self._rng) for _ in range(4)], axis=1)
        if self.ar:
            shifted = np.stack([ar_noise(self.ar, n, self._rng) for _ in range(4)], axis=1)
        else:
            shifted = white
        # DEXTER's counters: white noise until the injection step, then the AR sequence
        # from its start
        k = min(self.injection, n)
        self._noise = np.concatenate([white[:k], shifted[: n - k]]) * self.std

    @property
    def active(self) -> bool:
        return bool(self.ar) and self.t >= self.injection

    def _noisy(self, state) -> np.ndarray:
        return (np.asarray(state, np.float64) + self._noise[min(self.t, EPISODE_STEPS)]).astype(
            np.float32
        )

    def reset(self, *, seed=None, options=None):
        self._rng = episode_rng(self._rng, seed, "ARNoiseCartPole")
        obs, info = super().reset(seed=seed, options=options)
        self.t = 0
        self._draw()
        # both kinds observe the first state with noise (DEXTER's reset)
        return self._noisy(obs), {**info, "shift_active": self.active}

    def step(self, action):
        obs, reward, terminated, truncated, info = super().step(action)
        self.t += 1
        info = {**info, "shift_active": self.active}
        if self.kind == "ARNS":
            # the state itself is perturbed (termination was judged on the unperturbed one,
            # as in DEXTER's step)
            self.state = self._noisy(self.state)
            return np.array(self.state, np.float32), reward, terminated, truncated, info
        return self._noisy(obs), reward, terminated, truncated, info


def register() -> None:
    """Register the nominal ids (:func:`env_id`); safe to call more than once."""
    for kind, levels in STRENGTHS.items():
        for level, strength in levels.items():
            name = env_id(kind, level)
            if name not in gym.registry:
                gym.register(id=name, entry_point="uaq_monitor.envs.peers:ARNoiseCartPole",
                             max_episode_steps=EPISODE_STEPS,
                             kwargs={"kind": kind, "strength": strength})  # fmt: skip

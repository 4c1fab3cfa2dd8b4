"""Test-time OOD state sets (numpy only).

These are *evaluation* sets. They are kept apart from the training OOD sources of the energy
regulariser (:mod:`uaq_monitor.train.ood`): the paper trains on one kind of synthetic state and
tests on another.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np


def cartpole_diagonal(n: int, rng: np.random.Generator) -> np.ndarray:
    """The paper's CartPole test OOD states (Appendix F): ``c ~ U[-5, 5]`` in all four dims.

    Returns float32 [n, 4].
    """
    c = rng.uniform(-5.0, 5.0, size=(n, 1))
    return np.repeat(c, 4, axis=1).astype(np.float32)


def chain_outside(n: int, rng: np.random.Generator) -> np.ndarray:
    """Chain world test OOD states: integer positions in -10..-1 and 7..16 (Figure 1's span).

    Returns float32 [n, 1], drawn uniformly from those 20 positions.
    """
    positions = np.concatenate([np.arange(-10, 0), np.arange(7, 17)])
    return rng.choice(positions, size=(n, 1)).astype(np.float32)


#: Named test OOD sets; each entry takes (n, rng) and returns float32 states [n, *obs_shape].
TEST_OOD_SETS: dict[str, Callable[[int, np.random.Generator], np.ndarray]] = {
    "cartpole-diagonal": cartpole_diagonal,
    "chain-outside": chain_outside,
}

#: The paper's test OOD set for each env id.
DEFAULT_TEST_OOD: dict[str, str] = {
    "CartPole-v0": "cartpole-diagonal",
    "CartPole-v1": "cartpole-diagonal",
    "uaq/Chain-v0": "chain-outside",
}


def draw_ood_states(name: str, n: int, seed: int) -> np.ndarray:
    """Draw ``n`` states of the named test OOD set with ``np.random.default_rng(seed)``."""
    try:
        fn = TEST_OOD_SETS[name]
    except KeyError:
        raise ValueError(f"unknown OOD set {name!r}; known: {sorted(TEST_OOD_SETS)}") from None
    return fn(n, np.random.default_rng(seed))


# --- sensor faults on any vector observation space ---------------------------------------


def _one_sensor(id_states: np.ndarray, n: int, rng: np.random.Generator):
    """n ID states drawn with replacement, and one sensor (dimension) per state."""
    x = np.asarray(id_states, dtype=np.float32).reshape(len(id_states), -1)
    rows = rng.integers(len(x), size=n)
    dims = rng.integers(x.shape[1], size=n)
    return x[rows].copy(), dims


def _scale(id_states: np.ndarray) -> np.ndarray:
    """Per-dimension spread of the ID states: the std, or 1 where a dimension is constant."""
    x = np.asarray(id_states, dtype=np.float64).reshape(len(id_states), -1)
    std = x.std(axis=0)
    return np.where(std > 0, std, 1.0)


def sensor_noise(id_states, n, rng):
    """One sensor reads x + N(0, (3 sigma)^2), sigma its ID spread."""
    x, dims = _one_sensor(id_states, n, rng)
    x[np.arange(n), dims] += rng.normal(0.0, 3.0, n) * _scale(id_states)[dims]
    return x


def sensor_stuck(id_states, n, rng):
    """One sensor is stuck at 0 (a shut-down sensor)."""
    x, dims = _one_sensor(id_states, n, rng)
    x[np.arange(n), dims] = 0.0
    return x


def sensor_scaled(id_states, n, rng):
    """One sensor reads 3x its value (a calibration fault)."""
    x, dims = _one_sensor(id_states, n, rng)
    x[np.arange(n), dims] *= 3.0
    return x


#: Sensor-fault OOD sets derived from ID states of any vector observation space (Danesh &
#: Fern 2021's sensor faults, scaled to each dimension's ID spread): (id_states, n, rng) ->
#: float32 [n, d]. Faults of a sensor whose value the agent never uses are not OOD for it.
SENSOR_FAULTS: dict[str, Callable[[np.ndarray, int, np.random.Generator], np.ndarray]] = {
    "sensor-noise": sensor_noise,
    "sensor-stuck": sensor_stuck,
    "sensor-scaled": sensor_scaled,
}


def sensor_fault_states(id_states: np.ndarray, n: int, seed: int) -> dict[str, np.ndarray]:
    """Each :data:`SENSOR_FAULTS` set, ``n`` states from ``id_states`` [m, d] (vector
    observations only), reshaped like them; the same seed gives the same states."""
    x = np.asarray(id_states)
    if x.ndim != 2 or len(x) == 0:
        raise ValueError(f"sensor faults need ID states of shape [m, d], got {list(x.shape)}")
    rng = np.random.default_rng(seed)
    return {name: fn(x, n, rng) for name, fn in SENSOR_FAULTS.items()}

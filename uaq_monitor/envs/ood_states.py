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

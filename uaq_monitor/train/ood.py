"""Sources of synthetic OOD *training* states, the set U of eq. 7.

A source is called as ``source(id_obs, rng)`` with replay observations ``id_obs``
[B, *obs_shape] (numpy, stored dtype) and returns as many OOD states of the same dtype and
shape: each gradient step regularises an OOD batch as large as its replay batch. Vector
sources use ``id_obs`` only for its length and dtype; the image source corrupts a copy of it.

These sets are for training only; evaluation OOD sets live in
:mod:`uaq_monitor.envs.ood_states` and are generated differently, as in the paper.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from uaq_monitor.errors import ConfigError
from uaq_monitor.train.config import NOISE_LOCATIONS

OODSource = Callable[[np.ndarray, np.random.Generator], np.ndarray]

#: std used by the 'box' default for dimensions whose bounds are infinite.
BOX_DEFAULT_STD = 5.0


class GaussianStates:
    """Independent zero-mean Gaussians per dimension, clamped to the observation bounds.

    The paper's CartPole source (Appendix F): std (2.0, 5.0, 0.2, 5.0), clamped to cart
    position +-4.8 and pole angle +-0.418 rad (the velocities are unbounded).
    """

    def __init__(self, std, low, high) -> None:
        self.std = np.asarray(std, dtype=np.float64)
        self.low = np.asarray(low, dtype=np.float64)
        self.high = np.asarray(high, dtype=np.float64)
        if self.std.shape != self.low.shape or np.any(self.std <= 0):
            raise ConfigError(
                f"ood_std must be positive with the observation's shape {self.low.shape}, "
                f"got {self.std.tolist()}"
            )

    def __call__(self, id_obs: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        x = rng.standard_normal((len(id_obs), *self.std.shape)) * self.std
        return np.clip(x, self.low, self.high).astype(id_obs.dtype, copy=False)


class UniformStates(GaussianStates):
    """Independent zero-mean uniforms per dimension with the same std as
    :class:`GaussianStates` (U[-sqrt(3) std, sqrt(3) std]), clamped to the bounds: the vector
    analogue of the paper's uniform-vs-Gaussian noise ablation (Table 8)."""

    def __call__(self, id_obs: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        half = np.sqrt(3.0) * self.std
        x = rng.uniform(-1.0, 1.0, (len(id_obs), *self.std.shape)) * half
        return np.clip(x, self.low, self.high).astype(id_obs.dtype, copy=False)


class AnchoredStates:
    """ID-anchored states, the vector analogue of the paper's image source (a square of an ID
    frame replaced by noise): each replay state keeps its other dimensions and has a random
    non-empty subset of them (each with probability 1/2) replaced by the ``gaussian``
    source's noise or scaled by a factor in [2, 5] with a random sign (half the states each),
    clamped to the bounds. A broken sensor on a working system looks like this; the paper's
    independent Gaussians put every dimension far away at once."""

    def __init__(self, noise: GaussianStates) -> None:
        self.noise = noise

    def __call__(self, id_obs: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        x = np.asarray(id_obs, dtype=np.float64).copy()
        n, d = x.shape
        hit = rng.random((n, d)) < 0.5
        none = ~hit.any(axis=1)
        hit[none, rng.integers(d, size=int(none.sum()))] = True  # at least one dimension
        noise = self.noise(id_obs, rng).astype(np.float64)
        factor = rng.uniform(2.0, 5.0, (n, 1)) * rng.choice([-1.0, 1.0], (n, 1))
        replace = rng.random((n, 1)) < 0.5
        x = np.where(hit, np.where(replace, noise, x * factor), x)
        return np.clip(x, self.noise.low, self.noise.high).astype(id_obs.dtype, copy=False)


class MixedStates:
    """Half the batch from each of two sources (the first gets the odd one)."""

    def __init__(self, first: OODSource, second: OODSource) -> None:
        self.first, self.second = first, second

    def __call__(self, id_obs: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        k = (len(id_obs) + 1) // 2
        return np.concatenate([self.first(id_obs[:k], rng), self.second(id_obs[k:], rng)])


def box_default(low, high) -> GaussianStates:
    """Default for any Box space: zero-mean Gaussians whose std is the half-width of each
    dimension's bounds where they are finite, and ``BOX_DEFAULT_STD`` where they are not,
    clamped to the bounds. On CartPole this gives std (4.8, 5, 0.418, 5), close to the paper's.
    """
    low = np.asarray(low, dtype=np.float64)
    high = np.asarray(high, dtype=np.float64)
    finite = np.isfinite(low) & np.isfinite(high)
    half = np.where(finite, (high - low) / 2.0, BOX_DEFAULT_STD)
    return GaussianStates(np.where(half > 0, half, BOX_DEFAULT_STD), low, high)


class ChainStates:
    """Chain world: positions uniform on [-20, -1] U [7, 26] (floats), outside the chain 0..6.

    The test set (integer positions -10..-1 and 7..16) is drawn differently.
    """

    def __call__(self, id_obs: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        u = rng.uniform(0.0, 38.0, size=(len(id_obs), 1))  # two intervals of length 19
        return np.where(u < 19.0, u - 20.0, u - 19.0 + 7.0).astype(id_obs.dtype, copy=False)


class NoiseSquareStates:
    """Image states with a random square replaced by noise (the paper's Atari source).

    For each ID frame [C, H, W], a square of side ``w ~ U{ceil(alpha * W), ..., W}`` at a
    uniformly random place ('random') or against a corner / in the middle (``location``) is
    filled, in every channel, with uniform noise in [0, 255] ('uniform') or with the frame plus
    N(0, 1) noise on the [0, 1] scale ('gaussian').
    """

    def __init__(
        self, alpha: float = 0.25, noise: str = "uniform", location: str = "random"
    ) -> None:
        if not 0.0 < alpha <= 1.0:
            raise ConfigError(f"alpha must be in (0, 1], got {alpha}")
        if noise not in ("uniform", "gaussian"):
            raise ConfigError(f"noise must be 'uniform' or 'gaussian', got {noise!r}")
        if location not in NOISE_LOCATIONS:
            raise ConfigError(f"location must be one of {NOISE_LOCATIONS}, got {location!r}")
        self.alpha = alpha
        self.noise = noise
        self.location = location

    def _corner(self, rng: np.random.Generator, h: int, w: int, s: int) -> tuple[int, int]:
        if self.location == "random":
            return int(rng.integers(0, h - s + 1)), int(rng.integers(0, w - s + 1))
        if self.location == "middle":
            return (h - s) // 2, (w - s) // 2
        vertical, horizontal = self.location.split("-")
        return (0 if vertical == "upper" else h - s), (0 if horizontal == "left" else w - s)

    def __call__(self, id_obs: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        if id_obs.ndim != 4:
            raise ValueError(f"noise_square needs [B, C, H, W] frames, got {id_obs.shape}")
        out = id_obs.copy()
        b, _, h, w = out.shape
        side_max = min(h, w)
        side_min = max(1, int(np.ceil(self.alpha * side_max)))
        sides = rng.integers(side_min, side_max + 1, size=b)
        for i, s in enumerate(sides):
            y, x = self._corner(rng, h, w, int(s))
            patch = out[i, :, y : y + s, x : x + s]
            if self.noise == "uniform":
                noisy = rng.uniform(0.0, 256.0, size=patch.shape)
            else:
                noisy = patch.astype(np.float64) + 255.0 * rng.standard_normal(patch.shape)
            out[i, :, y : y + s, x : x + s] = np.clip(noisy, 0, 255).astype(out.dtype)
        return out


def make_ood_source(
    name: str,
    *,
    env_id: str,
    obs_shape: tuple[int, ...],
    low: np.ndarray | None,
    high: np.ndarray | None,
    std: tuple[float, ...] | None = None,
    alpha: float = 0.25,
    noise: str = "uniform",
    location: str = "random",
    image: bool = False,
) -> OODSource | None:
    """Build the source named in the config; 'auto' picks by env and observation type.

    'auto': 'chain' on the chain world, 'noise_square' for images, 'gaussian' when ``std``
    is given, else 'box'. 'anchored' (:class:`AnchoredStates` around the 'gaussian' noise)
    and 'mixed' (half 'gaussian', half 'anchored') are beyond the paper. 'none' returns
    None.
    """
    if name == "auto":
        if env_id == "uaq/Chain-v0":
            name = "chain"
        elif image:
            name = "noise_square"
        else:
            name = "gaussian" if std is not None else "box"
    if name == "none":
        return None
    if name == "chain":
        return ChainStates()
    if name == "noise_square":
        if not image:
            raise ConfigError(f"noise_square needs image observations, got shape {obs_shape}")
        return NoiseSquareStates(alpha, noise, location)
    if low is None or high is None:
        raise ConfigError(f"ood source {name!r} needs a Box observation space")
    if name in ("gaussian", "uniform", "anchored", "mixed"):
        if std is None:
            raise ConfigError(f"the {name!r} OOD source needs ood_std (one std per dimension)")
        if name == "uniform":
            return UniformStates(std, low, high)
        gaussian = GaussianStates(std, low, high)
        if name == "gaussian":
            return gaussian
        anchored = AnchoredStates(gaussian)
        return anchored if name == "anchored" else MixedStates(gaussian, anchored)
    if name == "box":
        return box_default(low, high)
    raise ConfigError(f"unknown OOD source {name!r}")

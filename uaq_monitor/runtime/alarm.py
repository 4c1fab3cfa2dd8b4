"""Episode-level alarms from per-state decisions and scores.

A per-state detector calibrated at 95% TPR flags about 5% of in-distribution states; over a
long episode that is many false alarms, and temporally correlated shifts are easy to miss
state by state (Nasvytis et al., 2024). ``WindowAlarm`` raises an alarm when at least
``min_ood`` of the last ``window`` decisions were OOD; ``CusumAlarm`` accumulates how far a
score runs below its nominal level (Page's CUSUM) and is calibrated on nominal episodes for a
false-alarm rate.
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np


def cusum_step(s, score, mu, sigma, k, max_z):
    """One step of Page's one-sided CUSUM on a score that is higher for in-distribution, the
    one place the recursion is written (floats, or arrays that broadcast: parts, streams)::

        z = min((mu - score) / sigma, max_z),   S' = max(0, S + z - k)

    A non-finite score (NaN: the model could not score the state) counts as ``z = max_z``,
    the largest step, so that it can neither hide a shift nor reset the sum. A score that is
    *missing* (no transition yet: a stream's first step) is not a score: callers leave the
    part's sum as it is (:meth:`ShiftAlarm.update`, :class:`~uaq_monitor.runtime.stream`).
    """
    if type(score) is float and type(s) is float:  # one stream's part: no numpy overhead
        z = (mu - score) / sigma if math.isfinite(score) else max_z
        return max(0.0, s + min(z, max_z) - k)
    score = np.asarray(score, float)
    with np.errstate(invalid="ignore", over="ignore"):
        z = np.where(np.isfinite(score), (mu - score) / sigma, max_z)
    return np.maximum(0.0, s + np.minimum(z, max_z) - k)


def upper_rank(values: np.ndarray, p: float) -> float:
    """The threshold t among m nominal ``values`` (episode maxima) that a fresh nominal value
    exceeds with probability at most ``p``: the k-th smallest with ``k = ceil((1 - p)(m +
    1))`` (exchangeable values: ``P(fresh > t) = (m + 1 - k) / (m + 1) <= p``); the largest
    where m is too small for ``p`` (then the rate is about 1 / (m + 1), above the ask)."""
    v = np.sort(np.asarray(values, float))
    k = math.ceil((1.0 - p) * (len(v) + 1) - 1e-9)
    return float(v[min(max(k, 1), len(v)) - 1])


class WindowAlarm:
    """``update(is_ood) -> alarm``: True when >= ``min_ood`` of the last ``window`` were OOD."""

    def __init__(self, window: int = 5, min_ood: int = 3) -> None:
        if not 1 <= min_ood <= window:
            raise ValueError(f"need 1 <= min_ood <= window, got min_ood={min_ood}, window={window}")
        self.window = window
        self.min_ood = min_ood
        self._recent: deque[bool] = deque(maxlen=window)
        self._n = 0

    def reset(self) -> None:
        self._recent.clear()
        self._n = 0

    def update(self, is_ood: bool) -> bool:
        if len(self._recent) == self.window and self._recent[0]:
            self._n -= 1
        self._recent.append(bool(is_ood))
        self._n += bool(is_ood)
        return self._n >= self.min_ood


class CusumAlarm:
    """``update(score) -> alarm``: a one-sided CUSUM (Page, 1954) on a score that is higher
    for in-distribution (energy, transition score), latched once it fires:

        z_t = (mu - score_t) / sigma,   S_t = max(0, S_{t-1} + z_t - k),   alarm: S_t > h

    ``mu`` and ``sigma`` standardise the nominal score (its median and a robust scale); ``k``
    is the drift allowed per step, in nominal scales; ``h`` is calibrated by
    :meth:`calibrate` for a false-alarm rate on nominal episodes. A non-finite score counts
    as ``z = max_z`` (the largest step, so a NaN cannot hide a shift or reset the sum).
    """

    def __init__(self, mu: float, sigma: float, h: float, k: float = 0.5, max_z: float = 50.0):
        if not (np.isfinite(mu) and np.isfinite(sigma) and sigma > 0):
            raise ValueError(f"need a finite mu and sigma > 0, got mu={mu}, sigma={sigma}")
        if not (np.isfinite(h) and h > 0 and k >= 0 and max_z > 0):
            raise ValueError(f"need h > 0, k >= 0, max_z > 0; got h={h}, k={k}, max_z={max_z}")
        self.mu, self.sigma, self.h, self.k, self.max_z = (
            float(mu), float(sigma), float(h), float(k), float(max_z))  # fmt: skip
        self.s = 0.0
        self.fired = False

    def reset(self) -> None:
        self.s, self.fired = 0.0, False

    def update(self, score: float) -> bool:
        self.s = float(cusum_step(self.s, score, self.mu, self.sigma, self.k, self.max_z))
        self.fired = self.fired or self.s > self.h
        return self.fired

    def to_dict(self) -> dict[str, float]:
        return {"mu": self.mu, "sigma": self.sigma, "h": self.h, "k": self.k,
                "max_z": self.max_z}  # fmt: skip

    @staticmethod
    def statistic(scores: np.ndarray, mu: float, sigma: float, k: float, max_z: float = 50.0):
        """The CUSUM path S_t of one episode's scores [T] (float64 [T])."""
        values = np.asarray(scores, float).tolist()  # Python floats: cusum_step's scalar path
        out = np.empty(len(values))
        s = 0.0
        for t, v in enumerate(values):
            s = out[t] = cusum_step(s, v, float(mu), float(sigma), float(k), float(max_z))
        return out

    @classmethod
    def calibrate(
        cls, episodes: list[np.ndarray], rate_per_1000: float, k: float = 0.5
    ) -> CusumAlarm:
        """Fit ``mu``, ``sigma`` and ``h`` on nominal episodes (each an array of scores).

        The alarm latches, so a nominal episode false-alarms at most once: ``h`` is the
        ``1 - p`` quantile of the episode maxima of S (DEXTER's calibration: Nasvytis et al.,
        2024) with ``p = rate_per_1000 * mean episode length / 1000``, the share of nominal
        episodes allowed to alarm, by :func:`upper_rank` (a fresh episode exceeds ``h`` with
        probability at most p). Ask for p >= 1 / (len(episodes) + 1).
        """
        mu, sigma, maxima = cls.nominal_maxima(episodes, k)
        lengths = [len(e) for e in episodes if len(e)]
        p = float(np.clip(rate_per_1000 * np.mean(lengths) / 1000.0, 0.0, 1.0))
        return cls(mu, sigma, max(upper_rank(maxima, p), 1e-9), k)

    @classmethod
    def nominal_maxima(cls, episodes: list[np.ndarray], k: float = 0.5):
        """``(mu, sigma, maxima [m])``: the nominal score's median and robust scale, and the
        maximum of S over each of the m non-empty episodes."""
        eps = [np.asarray(e, float) for e in episodes if len(e)]
        if len(eps) < 2:
            raise ValueError(f"need at least 2 nominal episodes, got {len(eps)}")
        allv = np.concatenate(eps)
        allv = allv[np.isfinite(allv)]
        if allv.size == 0:
            raise ValueError("the nominal episodes hold no finite score")
        mu = float(np.median(allv))
        sigma = float(1.4826 * np.median(np.abs(allv - mu))) or float(allv.std()) or 1.0
        return mu, sigma, np.array([cls.statistic(e, mu, sigma, k).max() for e in eps])


class ShiftAlarm:
    """The recommended episode-level alarm (``benchmarks/shifts.py``): a CUSUM on the energy
    OR on the one-step transition score OR on the observer score
    (:mod:`uaq_monitor.train.dynamics`), calibrated jointly for the false-alarm budget of the
    whole (:meth:`calibrate`).

    ``update(energy, transition_score=None, observer_score=None) -> alarm``; a transition
    score is None on the first step of an episode (no transition yet) or without a transition
    model. Latched until :meth:`reset`. One instance per stream (episode, robot, client): it
    holds that stream's sums.
    """

    PARTS = ("energy", "transition", "observer")

    def __init__(
        self,
        energy: CusumAlarm,
        transition: CusumAlarm | None = None,
        observer: CusumAlarm | None = None,
    ) -> None:
        self.energy, self.transition, self.observer = energy, transition, observer

    def _parts(self) -> list[CusumAlarm]:
        return [c for c in (self.energy, self.transition, self.observer) if c is not None]

    def reset(self) -> None:
        for c in self._parts():
            c.reset()

    def update(
        self,
        energy: float,
        transition_score: float | None = None,
        observer_score: float | None = None,
    ) -> bool:
        self.energy.update(energy)
        for c, v in ((self.transition, transition_score), (self.observer, observer_score)):
            if c is not None and v is not None:
                c.update(v)
        return self.fired

    @property
    def fired(self) -> bool:
        return any(c.fired for c in self._parts())

    @property
    def part_names(self) -> tuple[str, ...]:
        """The parts this alarm has, in :attr:`PARTS` order."""
        parts = (self.energy, self.transition, self.observer)
        return tuple(n for n, c in zip(self.PARTS, parts, strict=True) if c is not None)

    def params(self) -> np.ndarray:
        """The parts' ``(mu, sigma, h, k, max_z)`` as float64 [5, P] (P parts, in
        :attr:`part_names` order): what a stream of :func:`cusum_step` calls needs."""
        return np.array([[c.mu, c.sigma, c.h, c.k, c.max_z] for c in self._parts()], float).T

    def to_dict(self) -> dict:
        parts = (self.energy, self.transition, self.observer)
        return {
            k: None if c is None else c.to_dict() for k, c in zip(self.PARTS, parts, strict=True)
        }

    @classmethod
    def from_dict(cls, d: dict) -> ShiftAlarm:
        """From :meth:`to_dict`'s record (one without ``observer``, written before the
        observer existed, loads without it)."""
        try:
            parts = {k: d.get(k) for k in cls.PARTS}
            if parts["energy"] is None:
                raise KeyError("energy")
            return cls(**{k: None if v is None else CusumAlarm(**v) for k, v in parts.items()})
        except (KeyError, TypeError, ValueError, AttributeError) as exc:
            raise ValueError(f"malformed alarm settings: {exc}") from exc

    @classmethod
    def calibrate(
        cls,
        energy_episodes: list[np.ndarray],
        transition_episodes: list[np.ndarray] | None,
        rate_per_1000: float,
        k: float = 0.5,
        observer_episodes: list[np.ndarray] | None = None,
    ) -> ShiftAlarm:
        """The parts' CUSUMs, calibrated together so that the alarm as a whole (any part)
        fires on a share ``p = rate_per_1000 * mean episode length / 1000`` of nominal
        episodes at most.

        Each part's thresholds sit at one common quantile level ``u`` of its own episode
        maxima: with ``F_j`` part j's empirical distribution of maxima, episode i fires iff
        ``U_i = max_j F_j(M_ij) > u``, so ``u`` is the ``1 - p`` quantile of the U_i. This
        spends the whole budget on the union (the parts' maxima are correlated, so an even
        split, p / parts each, is conservative, and on 100 episodes a split of 5 episodes
        into thirds is not resolved). The episodes must be the same ones for every part
        (same count; a part's scores may be empty where an episode has no transition).
        Precision: that of a quantile of len(episodes) values; ask for p >= 1 / episodes.
        """
        eps = {"energy": energy_episodes, "transition": transition_episodes,
               "observer": observer_episodes}  # fmt: skip
        given = {name: e for name, e in eps.items() if e is not None}
        m = len(energy_episodes)
        if any(len(e) != m for e in given.values()):
            raise ValueError("every part needs the same nominal episodes")
        keep = [i for i in range(m) if all(len(e[i]) for e in given.values())]
        fits = {name: CusumAlarm.nominal_maxima([e[i] for i in keep], k)
                for name, e in given.items()}  # fmt: skip
        maxima = np.array([f[2] for f in fits.values()])  # [parts, episodes]
        n = maxima.shape[1]
        # F_j(M_ij): the share of part j's maxima at or below episode i's
        ranks = (maxima[:, :, None] >= maxima[:, None, :]).sum(axis=2) / n
        levels = ranks.max(axis=0)  # U_i
        mean_len = np.mean([len(energy_episodes[i]) for i in keep])
        p = float(np.clip(rate_per_1000 * mean_len / 1000.0, 0.0, 1.0))
        u = upper_rank(levels, p)
        parts = {}
        for j, (name, (mu, sigma, _)) in enumerate(fits.items()):
            below = maxima[j][ranks[j] <= u]
            h = float(below.max()) if below.size else float(maxima[j].min())
            parts[name] = CusumAlarm(mu, sigma, max(h, 1e-9), k)
        return cls(**parts)

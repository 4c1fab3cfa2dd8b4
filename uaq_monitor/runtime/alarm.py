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

from uaq_monitor.runtime.transition import CHANGE_LAGS, WHITENESS_LAGS


def cusum_step(s, score, mu, sigma, k, max_z, leak=0.0):
    """One step of Page's one-sided CUSUM on a score that is higher for in-distribution, the
    one place the recursion is written (floats, or arrays that broadcast: parts, streams)::

        z = min((mu - score) / sigma, max_z),   S' = max(0, (1 - leak) S + z - k)

    ``leak`` 0 is Page's CUSUM, whose sum keeps all the evidence since it last stood at 0; a
    leak in (0, 1) forgets it at that rate per step (a memory of about 1 / leak steps), so a
    long nominal stretch that runs a little low cannot build a sum that only the largest
    shifts exceed (:data:`LEAKS`).

    A non-finite score (NaN: the model could not score the state) counts as ``z = max_z``,
    the largest step, so that it can neither hide a shift nor reset the sum. A score that is
    *missing* (no transition yet: a stream's first step) is not a score: callers leave the
    part's sum as it is (:meth:`ShiftAlarm.update`, :class:`~uaq_monitor.runtime.stream`).
    """
    if type(score) is float and type(s) is float:  # one stream's part: no numpy overhead
        z = (mu - score) / sigma if math.isfinite(score) else max_z
        return max(0.0, (1.0 - leak) * s + min(z, max_z) - k)
    score = np.asarray(score, float)
    with np.errstate(invalid="ignore", over="ignore"):
        z = np.where(np.isfinite(score), (mu - score) / sigma, max_z)
    return np.maximum(0.0, (1.0 - leak) * s + np.minimum(z, max_z) - k)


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


#: The sides of a CUSUM: 'lower' alarms when the score runs below its nominal level (the
#: energy, the residual scores: higher = nominal), 'upper' when it runs above.
SIDES = ("lower", "upper")


class CusumAlarm:
    """``update(score) -> alarm``: a one-sided CUSUM (Page, 1954), latched once it fires:

        z_t = (mu - score_t) / sigma,   S_t = max(0, S_{t-1} + z_t - k),   alarm: S_t > h

    on the ``'lower'`` side (a score that is higher for in-distribution, running low: the
    energy, the transition score); ``'upper'`` flips the sign, ``z_t = (score_t - mu) /
    sigma`` (a residual that is too small, a correlation that runs high). ``mu`` and
    ``sigma`` standardise the nominal score (its median and a robust scale); ``k`` is the
    drift allowed per step, in nominal scales; ``h`` is calibrated by :meth:`calibrate` for
    a false-alarm rate on nominal episodes. A non-finite score counts as ``z = max_z`` (the
    largest step, so a NaN cannot hide a shift or reset the sum). ``leak``: the share of the
    sum forgotten per step (0: Page's CUSUM; see :func:`cusum_step`).
    """

    def __init__(self, mu: float, sigma: float, h: float, k: float = 0.5, max_z: float = 50.0,
                 side: str = "lower", leak: float = 0.0):  # fmt: skip
        if not (np.isfinite(mu) and np.isfinite(sigma) and sigma > 0):
            raise ValueError(f"need a finite mu and sigma > 0, got mu={mu}, sigma={sigma}")
        if not (np.isfinite(h) and h > 0 and k >= 0 and max_z > 0):
            raise ValueError(f"need h > 0, k >= 0, max_z > 0; got h={h}, k={k}, max_z={max_z}")
        if side not in SIDES:
            raise ValueError(f"side must be one of {SIDES}, got {side!r}")
        if not 0.0 <= leak < 1.0:
            raise ValueError(f"need 0 <= leak < 1, got leak={leak}")
        self.mu, self.sigma, self.h, self.k, self.max_z = (
            float(mu), float(sigma), float(h), float(k), float(max_z))  # fmt: skip
        self.side = side
        self.leak = float(leak)
        self.s = 0.0
        self.fired = False

    @property
    def signed_sigma(self) -> float:
        """sigma with the side's sign: what :func:`cusum_step` takes (``(mu - score) /
        -sigma`` is the upper side's step)."""
        return self.sigma if self.side == "lower" else -self.sigma

    def reset(self) -> None:
        self.s, self.fired = 0.0, False

    def update(self, score: float) -> bool:
        self.s = float(cusum_step(self.s, score, self.mu, self.signed_sigma, self.k, self.max_z,
                                  self.leak))  # fmt: skip
        self.fired = self.fired or self.s > self.h
        return self.fired

    def to_dict(self) -> dict[str, float | str]:
        return {"mu": self.mu, "sigma": self.sigma, "h": self.h, "k": self.k,
                "max_z": self.max_z, "side": self.side, "leak": self.leak}  # fmt: skip

    @staticmethod
    def statistic(scores: np.ndarray, mu: float, sigma: float, k: float, max_z: float = 50.0,
                  leak: float = 0.0):  # fmt: skip
        """The CUSUM path S_t of one episode's scores [T] (float64 [T]); ``sigma`` signed as
        :attr:`signed_sigma`."""
        values = np.asarray(scores, float).tolist()  # Python floats: cusum_step's scalar path
        out = np.empty(len(values))
        s = 0.0
        mu, sigma, k, max_z, leak = float(mu), float(sigma), float(k), float(max_z), float(leak)
        for t, v in enumerate(values):
            s = out[t] = cusum_step(s, v, mu, sigma, k, max_z, leak)
        return out

    @classmethod
    def calibrate(
        cls, episodes: list[np.ndarray], rate_per_1000: float, k: float = 0.5,
        side: str = "lower", leak: float = 0.0,
    ) -> CusumAlarm:  # fmt: skip
        """Fit ``mu``, ``sigma`` and ``h`` on nominal episodes (each an array of scores).

        The alarm latches, so a nominal episode false-alarms at most once: ``h`` is the
        ``1 - p`` quantile of the episode maxima of S (DEXTER's calibration: Nasvytis et al.,
        2024) with ``p = rate_per_1000 * mean episode length / 1000``, the share of nominal
        episodes allowed to alarm, by :func:`upper_rank` (a fresh episode exceeds ``h`` with
        probability at most p). Ask for p >= 1 / (len(episodes) + 1).
        """
        mu, sigma, maxima = cls.nominal_maxima(episodes, k, side, leak)
        lengths = [len(e) for e in episodes if len(e)]
        p = float(np.clip(rate_per_1000 * np.mean(lengths) / 1000.0, 0.0, 1.0))
        return cls(mu, sigma, max(upper_rank(maxima, p), 1e-9), k, side=side, leak=leak)

    @classmethod
    def nominal_maxima(cls, episodes: list[np.ndarray], k: float = 0.5, side: str = "lower",
                       leak: float = 0.0):  # fmt: skip
        """``(mu, sigma, maxima [m])``: the nominal score's median and robust scale, and the
        maximum of S over each of the m episodes (0 for an episode without a score: the sum
        never moves there; a short episode has no whiteness). Raises ValueError where fewer
        than 2 episodes hold a score, none is finite, or there is no spread to scale it by."""
        eps = [np.asarray(e, float) for e in episodes]
        scored = [e for e in eps if len(e)]
        if len(scored) < 2:
            raise ValueError(f"need at least 2 nominal episodes with a score, got {len(scored)}")
        allv = np.concatenate(scored)
        allv = allv[np.isfinite(allv)]
        if allv.size == 0:
            raise ValueError("the nominal episodes hold no finite score")
        mu = float(np.median(allv))
        sigma = float(1.4826 * np.median(np.abs(allv - mu))) or float(allv.std())
        if not (np.isfinite(sigma) and sigma > 0):
            raise ValueError("the nominal score does not vary: there is no scale to watch it on")
        signed = sigma if side == "lower" else -sigma
        maxima = [cls.statistic(e, mu, signed, k, leak=leak).max() if len(e) else 0.0
                  for e in eps]  # fmt: skip
        return mu, sigma, np.array(maxima)


#: The whiteness scores, one per lag of
#: :data:`~uaq_monitor.runtime.transition.WHITENESS_LAGS` (``whiteness1``, ``whiteness2``).
WHITENESS_SCORES = tuple(f"whiteness{lag}" for lag in WHITENESS_LAGS)
#: The change scores, one per lag of :data:`~uaq_monitor.runtime.transition.CHANGE_LAGS`
#: (``change1`` / ``change2``).
CHANGE_SCORES = tuple(f"change{lag}" for lag in CHANGE_LAGS)
#: A record's per-lag fields and the named scores they hold (``StepRecord.whiteness`` ->
#: ``whiteness1``, ``whiteness2``; ``StepRecord.change`` -> ``change1``, ``change2``).
LAGGED: dict[str, tuple[str, ...]] = {"whiteness": WHITENESS_SCORES, "change": CHANGE_SCORES}
#: :func:`lag_scores` of a record with neither (every named lag score missing)
_NO_LAG_SCORES: dict[str, None] = dict.fromkeys(WHITENESS_SCORES + CHANGE_SCORES)
#: The parts a shift alarm can have, in this order: name -> (the score it watches, the side
#: that alarms). Scores: ``energy`` (every step), ``transition`` and ``observer`` (the
#: dynamics model's one-step and observer scores), ``whiteness1`` / ``whiteness2`` (how
#: likely its innovations are correlated at lag 1 / 2, a likelihood ratio,
#: :func:`~uaq_monitor.runtime.transition.whiteness`). The energy and the residual scores
#: alarm low (a state or a transition unlike nominal); the one-step score also alarms high
#: (residuals persistently *smaller* than nominal: autocorrelated observation noise, a
#: frozen sensor), and each whiteness on both sides (the innovations' correlation changed:
#: DEXTER's anomalies keep the variance and change the correlation), and each change score
#: (``change1`` / ``change2``, how far the observation moved in 1 / 2 steps,
#: :func:`~uaq_monitor.runtime.transition.change_scores`) on its low side (the observation
#: moves less than nominal: observation noise that became correlated, a frozen sensor;
#: ``benchmarks/peers.py``), and ``tail`` the contact tail count (-1 where a transition leaves a
#: counted cell of its contact mode: :class:`~uaq_monitor.train.dynamics.ContactTail`;
#: where the observation has contact flags). The ``*_fast`` parts watch the energy and the
#: residual scores again with a short memory (:data:`LEAKS`).
PARTS: dict[str, tuple[str, str]] = {
    "energy": ("energy", "lower"),
    "transition": ("transition", "lower"),
    "observer": ("observer", "lower"),
    "tail": ("tail", "lower"),
    "transition_upper": ("transition", "upper"),
    **{f"{w}_{side}": (w, side) for w in WHITENESS_SCORES for side in SIDES},
    **{c: (c, "lower") for c in CHANGE_SCORES},
    **{f"{s}_fast": (s, "lower") for s in ("energy", "transition", "observer")},
}
#: The fast parts (the energy and the residual scores watched with a short memory).
FAST = tuple(n for n in PARTS if n.endswith("_fast"))
#: The parts whose sums forget (:func:`cusum_step`'s ``leak``; the others keep everything).
#: Where a world has nominal stretches the dynamics model fits less well (LunarLander's leg
#: contacts, the end of Acrobot's swing-up), Page's sum builds up over them, and the
#: threshold set on those episodes' maxima lets only the largest shifts through; a memory of
#: about five steps bounds what a stretch adds, and a shift whose scores run low for a few
#: steps still crosses (``benchmarks/worlds.py``). The full-memory parts stay for the slow
#: drifts that only a long sum shows.
LEAKS: dict[str, float] = dict.fromkeys(FAST, 0.2)
#: The scores the parts watch, in the order of :data:`PARTS`' first use.
SCORES = tuple(dict.fromkeys(score for score, _ in PARTS.values()))
#: The parts that watch the noise's structure (a residual too small, a correlation that
#: changed) rather than a state or a transition unlike nominal.
TEMPORAL = ("transition_upper", *[n for n in PARTS if n.startswith("whiteness")],
            *CHANGE_SCORES)  # fmt: skip
#: Their share of the false-alarm budget. All parts at one common quantile level raise
#: every threshold towards the sample maximum of the nominal maxima (on deterministic
#: CartPole: the paper's OOD states caught in 55% of episodes instead of 100%,
#: ``benchmarks/shifts.py``); a fixed small share keeps the other parts' thresholds close
#: to where they were without these parts.
TEMPORAL_SHARE = 0.2


#: A group's budget must hold one episode per part (each part's largest sum may lie in an
#: episode of its own) and RESOLVE_EPISODES - 1 more (:func:`resolving_episodes`); with
#: fewer episodes its thresholds are the parts' largest nominal sums.
RESOLVE_EPISODES = 3


def budget_groups(part_names) -> list[tuple[tuple[str, ...], float]]:
    """The groups of these parts that share the false-alarm budget, each with its share
    (:meth:`ShiftAlarm.calibrate`): the :data:`TEMPORAL` parts :data:`TEMPORAL_SHARE` of it
    and the others the rest, where there are both; else one group with all of it."""
    temporal = tuple(n for n in part_names if n in TEMPORAL)
    others = tuple(n for n in part_names if n not in TEMPORAL)
    if temporal and others:
        return [(others, 1.0 - TEMPORAL_SHARE), (temporal, TEMPORAL_SHARE)]
    return [(temporal or others, 1.0)]


def allowed_episodes(m: int, p: float, confidence: float | None = None) -> float:
    """How many of m calibration episodes may reach the common rank of
    :func:`_joint_thresholds` at a share ``p``: ``p (m + 1)``, a rate that holds on average
    over calibrations (conformal); with a ``confidence``, the largest k with ``P(Binomial(m,
    p) >= k) >= confidence`` (the energy threshold's rule,
    :func:`~uaq_monitor.runtime.calibration.binomial_count`), a rate that holds for
    this calibration with that probability (exact for one part: its threshold is then the
    (m + 1 - k)-th smallest maximum, and ``P(rate <= p) = P(Binomial(m, p) >= k)``); 0 where
    no k is."""
    if confidence is None or p >= 1.0:
        return p * (m + 1)
    if p <= 0.0 or m < 1:
        return 0.0
    from uaq_monitor.runtime.calibration import binomial_count

    return float(binomial_count(m, p, confidence))


def resolving_episodes(p: float, parts: int, confidence: float | None = None) -> int:
    """The nominal episodes m at which a group of ``parts`` parts sharing a share ``p`` of
    them can set thresholds below its largest sums (:func:`_joint_thresholds`): each part's
    largest sum may lie in an episode of its own, so the episodes allowed to reach the rank
    (:func:`allowed_episodes`, ``p (m + 1)`` without a ``confidence``) must hold ``parts``
    of them, and :data:`RESOLVE_EPISODES` - 1 more."""
    need = parts + RESOLVE_EPISODES - 1
    m = math.ceil(need / max(p, 1e-12))
    if confidence is None:
        return m
    hi = m
    while allowed_episodes(hi, p, confidence) < need:
        hi *= 2
    lo = m
    while lo < hi:  # the allowed count grows with m: the smallest m that holds need
        mid = (lo + hi) // 2
        lo, hi = (mid + 1, hi) if allowed_episodes(mid, p, confidence) < need else (lo, mid)
    return hi


def _joint_thresholds(maxima: np.ndarray, p: float,
                      confidence: float | None = None) -> tuple[list[float], bool]:  # fmt: skip
    """Thresholds for parts whose nominal episode maxima are ``maxima`` [parts, m] such that
    a fresh nominal episode fires any of them with probability at most ``p``, and whether m
    episodes resolve ``p``. Below, the rule on average over calibrations; with a
    ``confidence`` the count ``p (m + 1)`` becomes :func:`allowed_episodes`' (the rate holds
    for this calibration with that probability: exact for one part, and the same count of
    calibration episodes for several).

    Each part's threshold is its c-th smallest maximum, one rank c for all (the parts' own
    scales do not matter); an episode *reaches* rank c where its maximum in some part ranks
    c or higher (ties broken at random: a fresh episode exceeds a threshold only by ranking
    above every tied value), and c is the smallest rank that at most ``p (m + 1)``
    calibration episodes reach. Why that holds the rate: put the fresh episode among
    the m and rank all m + 1; it alarms iff it ranks above c in some part. Joining moves a
    calibration episode's ranks up by at most one, so when it alarms at most ``p (m + 1) +
    1`` of the m + 1 rank above c somewhere, and c is at least c*, the smallest rank with
    that property among the m + 1, a symmetric function of them: the fresh episode, one of
    m + 1 exchangeable ones, ranks above c* with probability at most ``p + 1 / (m + 1)``.
    For one part the rank of the fresh episode's own part settles it: at most p, exactly
    :func:`upper_rank`. Counting only the episodes *above* rank c (a union of per-part
    quantiles, the rule before) misses those at it, up to one per part, and a fresh episode
    fired more often than that (``tests/unit/test_alarm.py``). Where even c = m is reached
    by more, the thresholds are the parts' largest maxima, and the second value is False.
    A rank moves the count of episodes that reach it by up to one per part, so the rate met
    lies up to parts / (m + 1) below the share.
    """
    m = maxima.shape[1]
    ordered = np.sort(maxima, axis=1)
    # ordinal ranks 1..m, ties broken at random (a fixed draw: the same maxima, the same
    # thresholds), so that a block of equal maxima (a leaking sum at its ceiling) spreads
    # over its ranks instead of all reaching the top one
    order = np.random.default_rng(0).random(m)
    ranks = np.empty(maxima.shape, np.int64)
    for j, x in enumerate(maxima):
        ranks[j, np.lexsort((order, x))] = np.arange(1, m + 1)
    top = np.sort(ranks.max(axis=0))
    reaching = m - np.searchsorted(top, np.arange(1, m + 1), side="left")  # reach rank c
    ok = np.flatnonzero(reaching <= allowed_episodes(m, p, confidence) + 1e-9)
    c = int(ok[0]) + 1 if ok.size else m
    return [float(v) for v in ordered[:, c - 1]], bool(ok.size)


def lag_scores(whiteness, change=None) -> dict[str, float | None]:
    """A record's ``whiteness`` and ``change`` (one value per lag, None / NaN where missing;
    or None) as the named scores of :data:`WHITENESS_SCORES` and :data:`CHANGE_SCORES`."""
    if whiteness is None and change is None:  # a stream's first steps, every stateless call
        return dict(_NO_LAG_SCORES)
    out = {}
    for names, values in zip(LAGGED.values(), (whiteness, change), strict=True):
        if values is None:
            out.update(dict.fromkeys(names))
        else:
            out.update({n: None if v is None or v != v else float(v)
                        for n, v in zip(names, values, strict=True)})  # fmt: skip
    return out


class ShiftAlarm:
    """The recommended episode-level alarm (``benchmarks/shifts.py``): a CUSUM per part of
    :data:`PARTS` that the scores given support (the energy always; the residual and
    whiteness parts with a dynamics model), any part firing fires the alarm; calibrated
    jointly for the false-alarm budget of the whole (:meth:`calibrate`).

    ``update(energy, transition_score=None, observer_score=None, whiteness=None,
    change=None, tail_score=None) -> alarm`` (``whiteness``, ``change``: one score per lag,
    or None); a score is None where it is missing (a stream's first steps, no dynamics
    model): the parts that watch it keep their sums.
    Latched until :meth:`reset`. One instance per stream (episode, robot, client): it holds
    that stream's sums. A part is also an
    attribute (``alarm.observer``: its :class:`CusumAlarm`, or None).
    """

    PARTS = tuple(PARTS)

    def __init__(
        self,
        energy: CusumAlarm,
        transition: CusumAlarm | None = None,
        observer: CusumAlarm | None = None,
        **more: CusumAlarm | None,
    ) -> None:
        unknown = set(more) - set(PARTS)
        if unknown:
            raise ValueError(f"unknown alarm parts {sorted(unknown)}; known: {list(PARTS)}")
        given = {"energy": energy, "transition": transition, "observer": observer, **more}
        self.parts: dict[str, CusumAlarm] = {n: given[n] for n in PARTS if given.get(n) is not None}

    def __getattr__(self, name: str):
        if name in PARTS:
            return self.__dict__.get("parts", {}).get(name)
        raise AttributeError(name)

    def reset(self) -> None:
        for c in self.parts.values():
            c.reset()

    def update(
        self,
        energy: float,
        transition_score: float | None = None,
        observer_score: float | None = None,
        whiteness=None,
        change=None,
        tail_score: float | None = None,
    ) -> bool:
        given = {"energy": energy, "transition": transition_score, "observer": observer_score,
                 "tail": tail_score, **lag_scores(whiteness, change)}  # fmt: skip
        for name, c in self.parts.items():
            v = given[PARTS[name][0]]
            if v is not None:
                c.update(v)
        return self.fired

    @property
    def fired(self) -> bool:
        return any(c.fired for c in self.parts.values())

    @property
    def part_names(self) -> tuple[str, ...]:
        """The parts this alarm has, in :data:`PARTS` order."""
        return tuple(self.parts)

    @property
    def part_scores(self) -> tuple[str, ...]:
        """The score each part watches (:data:`PARTS`), in :attr:`part_names` order."""
        return tuple(PARTS[n][0] for n in self.parts)

    def params(self) -> np.ndarray:
        """The parts' ``(mu, signed sigma, h, k, max_z, leak)`` as float64 [6, P] (P parts, in
        :attr:`part_names` order): what a stream of :func:`cusum_step` calls needs."""
        return np.array([[c.mu, c.signed_sigma, c.h, c.k, c.max_z, c.leak]
                         for c in self.parts.values()], float).T  # fmt: skip

    def to_dict(self) -> dict:
        return {n: c.to_dict() for n, c in self.parts.items()}

    @classmethod
    def from_dict(cls, d: dict) -> ShiftAlarm:
        """From :meth:`to_dict`'s record (records written before a part existed load
        without it; a part set to None is absent)."""
        try:
            if not isinstance(d, dict) or d.get("energy") is None:
                raise KeyError("energy")
            unknown = set(d) - set(PARTS)
            if unknown:
                raise KeyError(f"unknown parts {sorted(unknown)}")
            return cls(**{k: CusumAlarm(**v) for k, v in d.items() if v is not None})
        except (KeyError, TypeError, ValueError, AttributeError) as exc:
            raise ValueError(f"malformed alarm settings: {exc}") from exc

    @classmethod
    def calibrate(
        cls,
        episodes: dict[str, list[np.ndarray]],
        rate_per_1000: float,
        k: float = 0.5,
        notes: list[str] | None = None,
        parts: tuple[str, ...] | None = None,
        confidence: float | None = None,
    ) -> ShiftAlarm:
        """The parts' CUSUMs on nominal ``episodes`` (score name of :data:`SCORES` -> one
        array of scores per episode; ``energy`` required), calibrated together so that the
        alarm as a whole (any part) fires on a share ``p = rate_per_1000 * mean episode
        length / 1000`` of nominal episodes at most.

        The budget is split between the groups of :func:`budget_groups`, the
        :data:`TEMPORAL` parts getting :data:`TEMPORAL_SHARE` of it (where there are any)
        and the others the rest (a union bound). Within a group the parts' thresholds sit at
        one common rank of their own episode maxima, chosen so that a fresh nominal episode
        fires the group with probability at most its share of p (:func:`_joint_thresholds`).
        This spends the group's budget on its union (the parts' maxima are correlated, so an
        even split, p / parts each, is conservative). The episodes must be the same ones for
        every score (same count; a score may be empty where an episode has none). A part
        whose nominal scores are all missing or constant is left out, with a line in
        ``notes`` (the energy's is an error). ``parts``: only these of :data:`PARTS`
        (default: every part the scores support). Precision: a group of P parts at a share q
        of p needs :func:`resolving_episodes` episodes, about (P + 2) / (q p); with fewer its
        thresholds are its largest nominal sums and ``notes`` gets a warning. ``confidence``
        (None: the rate holds on average over calibrations): the rate holds for this
        calibration with that probability (:func:`allowed_episodes`; more episodes resolve
        it).
        """
        if confidence is not None and not 0.0 < confidence < 1.0:
            raise ValueError(f"confidence must be in (0, 1), got {confidence}")
        if parts is not None and (set(parts) - set(PARTS) or "energy" not in parts):
            raise ValueError(f"parts must include 'energy' and be among {list(PARTS)}, "
                             f"got {list(parts)}")  # fmt: skip
        if "energy" not in episodes or episodes["energy"] is None:
            raise ValueError("the alarm needs the energy's nominal episodes")
        given = {n: e for n, e in episodes.items() if e is not None}
        unknown = set(given) - set(SCORES)
        if unknown:
            raise ValueError(f"unknown scores {sorted(unknown)}; known: {list(SCORES)}")
        m = len(given["energy"])
        if any(len(e) != m for e in given.values()):
            raise ValueError("every score needs the same nominal episodes")
        keep = [i for i in range(m) if len(given["energy"][i])]
        fits = {}
        for name, (score, side) in PARTS.items():
            if score not in given or (parts is not None and name not in parts):
                continue
            try:
                fits[name] = CusumAlarm.nominal_maxima([given[score][i] for i in keep], k, side,
                                                       LEAKS.get(name, 0.0))  # fmt: skip
            except ValueError as exc:
                if name == "energy":
                    raise
                if notes is not None:
                    notes.append(f"note: the alarm leaves out its {name} part: {exc}")
        mean_len = np.mean([len(given["energy"][i]) for i in keep])
        p = float(np.clip(rate_per_1000 * mean_len / 1000.0, 0.0, 1.0))
        parts = {}
        for group, share in budget_groups(fits):
            maxima = np.array([fits[n][2] for n in group])
            hs, resolved = _joint_thresholds(maxima, share * p, confidence)
            if not resolved and notes is not None:
                notes.append(
                    f"warning: {len(keep)} nominal episodes do not resolve {share * p:.2%} of "
                    f"them for {len(group)} alarm parts ({', '.join(group)}): their "
                    "thresholds are their largest nominal sums and a fresh nominal episode "
                    "may alarm more often than asked; calibrate on "
                    f"{resolving_episodes(share * p, len(group), confidence)} or more"
                    + ("" if confidence is None else f" (confidence {confidence})"))  # fmt: skip
            for name, h in zip(group, hs, strict=True):
                mu, sigma, _ = fits[name]
                parts[name] = CusumAlarm(mu, sigma, max(h, 1e-9), k, side=PARTS[name][1],
                                         leak=LEAKS.get(name, 0.0))  # fmt: skip
        return cls(**parts)

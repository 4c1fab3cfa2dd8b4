"""Scoring recorded shifted episodes: when an alarm fires along them, and the per-step AUROC
of each score (the benchmarks' common parts: ``benchmarks/peers.py``, ``benchmarks/
worlds.py``)."""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np

#: The per-step scores of a record (``StepRecord``) the shift alarm watches, in the order
#: :meth:`~uaq_monitor.runtime.alarm.ShiftAlarm.update` takes them.
ALARM_ARGS = ("energy", "transition_score", "observer_score", "whiteness", "change",
              "tail_score")  # fmt: skip
#: The per-step scores the benchmarks report, each a :func:`score_column`.
STEP_SCORES = ("energy", "transition_score", "observer_score", "whiteness1", "whiteness2",
               "change1", "change2")  # fmt: skip
#: The scores with one direction (higher = nominal); the whiteness has none, and a change
#: score alarms low (correlated noise) where a shift can also move it high (more noise).
ORIENTED = ("energy", "transition_score", "observer_score", "tail_score")


def score_column(episode, score: str) -> np.ndarray:
    """One per-step score of a ``GuardedEpisode`` as float64 [T] (NaN: missing): a record
    field, or ``whiteness1`` / ``whiteness2`` / ``change1`` / ``change2`` (a lag of its
    ``whiteness`` / ``change``)."""
    from uaq_monitor.runtime.alarm import LAGGED

    for field, names in LAGGED.items():
        if score in names:
            i = names.index(score)
            return np.array([np.nan if (v := getattr(r, field)) is None or v[i] is None
                             else v[i] for r in episode.records], float)  # fmt: skip
    return episode.column(score)


def replay(settings: dict, records):
    """The alarm of ``settings`` (``ShiftAlarm.to_dict()``) stepped along recorded steps as
    the stream steps it (a missing score leaves its parts alone), so that several alarms can
    be replayed on one set of episodes: yields ``(fired, ratios)`` per step, ``ratios`` each
    part's sum over its threshold ``S_j / h_j`` (above 1: that part is over its threshold),
    in the order of the alarm's parts."""
    from uaq_monitor.runtime.alarm import ShiftAlarm

    a = ShiftAlarm.from_dict(settings)
    parts = list(a.parts.values())
    for r in records:
        fired = a.update(*(getattr(r, k, None) for k in ALARM_ARGS))  # older records: None
        yield fired, [c.s / c.h for c in parts]


def first_alarm(settings: dict, records) -> int | None:
    """The step at which the alarm of ``settings`` fires along recorded steps
    (:func:`replay`), or None."""
    return next((t for t, (fired, _) in enumerate(replay(settings, records)) if fired), None)


class AlarmTrace(NamedTuple):
    """One replay of an alarm along an episode (:func:`alarm_trace`)."""

    #: the step at which it first fires (None: never)
    first: int | None
    #: [T, parts]: each part's sum over its threshold at each step
    ratios: np.ndarray
    #: the parts' names, the columns of ``ratios``
    parts: tuple[str, ...]

    @property
    def statistic(self) -> np.ndarray:
        """The alarm's statistic at each step (float64 [T]): ``max_j S_j / h_j``, a causal
        per-step score that sees the episode's past (the peers' window scores: their
        window)."""
        return self.ratios.max(axis=1) if self.ratios.shape[1] else np.zeros(len(self.ratios))


def alarm_trace(settings: dict, episode) -> AlarmTrace:
    """The alarm of ``settings`` replayed once along a ``GuardedEpisode`` (:func:`replay`):
    where it fires, and where each part stood at each step."""
    from uaq_monitor.runtime.alarm import ShiftAlarm

    names = tuple(ShiftAlarm.from_dict(settings).parts)
    first, rows = None, []
    for t, (fired, ratios) in enumerate(replay(settings, episode.records)):
        if fired and first is None:
            first = t
        rows.append(ratios)
    return AlarmTrace(first, np.array(rows, float).reshape(len(rows), len(names)), names)


def columns_auroc(columns, onsets, oriented: bool = True) -> tuple[float, float] | None:
    """The per-step AUROC of score columns (float [T] per episode, higher = nominal where
    ``oriented``; NaN: missing, left out) pooled over episodes, the steps from each onset on
    the positives: ``(max(A, 1 - A), one-sided A with low scores as shifted, NaN where not
    ``oriented``)``; None where the score is missing throughout or one class is empty."""
    from sklearn.metrics import roc_auc_score

    col = np.concatenate(columns)
    labels = np.concatenate([np.arange(len(c)) >= t for c, t in zip(columns, onsets, strict=True)])
    ok = np.isfinite(col)
    if not ok.any() or labels[ok].all() or not labels[ok].any():
        return None
    a = float(roc_auc_score(labels[ok], -col[ok]))
    return max(a, 1.0 - a), (a if oriented else float("nan"))


def matched_columns_auroc(columns, onsets, nominal_columns, nominal_onsets,
                          oriented: bool = True) -> tuple[float, float] | None:  # fmt: skip
    """:func:`columns_auroc` with the negatives taken from nominal episodes instead of the
    shifted episodes' own steps before their onsets: the steps of ``columns`` from their
    ``onsets`` on against those of ``nominal_columns`` from theirs on (onsets drawn the same
    way: the same phase of an episode on both sides). Where a score's nominal level moves
    along an episode (a world's descent and landing), :func:`columns_auroc` reads that move
    as evidence on a nominal episode too; this one does not."""
    pos = [np.asarray(c, float)[t:] for c, t in zip(columns, onsets, strict=True)]
    neg = [np.asarray(c, float)[t:] for c, t in zip(nominal_columns, nominal_onsets, strict=True)]
    return columns_auroc(pos + neg, [0] * len(pos) + [len(c) for c in neg], oriented)


def drawn_onsets(episodes, lo: int, hi: int, seed: int, min_after: int = 5):
    """The null's split of nominal ``episodes``: an onset for each drawn uniformly in [lo,
    hi) (``numpy.random.default_rng(seed)``, one draw per episode in order), the episodes
    that end within ``min_after`` steps of theirs left out, as a benchmark leaves out such
    shifted episodes. Returns ``(episodes, onsets)`` of those kept."""
    rng = np.random.default_rng(seed)
    drawn = [int(rng.integers(lo, hi)) for _ in episodes]
    kept = [(ep, t) for ep, t in zip(episodes, drawn, strict=True) if ep.length - t >= min_after]
    return [ep for ep, _ in kept], [t for _, t in kept]


def columns_aurocs(columns: dict[str, list], onsets, against=None) -> dict[str, tuple]:
    """:func:`columns_auroc` of each named score's columns (``name -> [float [T] per
    episode]``, higher = nominal), two-sided for the :data:`STEP_SCORES` without a direction
    (the whiteness, the change scores) and one-sided for every other name (the oriented
    scores, an alarm's statistic, a peer's negated score); ``against`` (a null's columns by
    the same names, and its onsets): :func:`matched_columns_auroc` instead. A name whose
    AUROC cannot be had is left out."""
    two_sided = set(STEP_SCORES) - set(ORIENTED)
    out = {}
    for name, cols in columns.items():
        oriented = name not in two_sided
        if against is None:
            v = columns_auroc(cols, onsets, oriented)
        else:
            v = matched_columns_auroc(cols, onsets, against[0][name], against[1], oriented)
        if v is not None:
            out[name] = v
    return out


def alarm_outcome(settings: dict, episodes, onsets, hits=None) -> dict:
    """The alarm of ``settings`` replayed on shifted ``episodes``: detected (an alarm at or
    after the onset), early (before it: a false alarm), the median delay in steps. ``hits``:
    the episodes' first alarms where the caller has replayed them already
    (:attr:`AlarmTrace.first`)."""
    if hits is None:
        hits = [first_alarm(settings, ep.records) for ep in episodes]
    delays = [h - t for h, t in zip(hits, onsets, strict=True) if h is not None and h >= t]
    early = sum(h is not None and h < t for h, t in zip(hits, onsets, strict=True))
    return {"detected": len(delays), "early": early, "n": len(episodes),
            "median_delay": float(np.median(delays)) if delays else None}  # fmt: skip


def rate_interval(alarmed: int, episodes: int, steps: int) -> tuple[float, float]:
    """The 95% Clopper-Pearson interval of a latched alarm's false alarms per 1,000 steps,
    ``alarmed`` of ``episodes`` nominal episodes (``steps`` in all) having alarmed: the
    interval on the share of episodes, scaled by episodes per 1,000 steps."""
    from scipy.stats import binomtest

    ci = binomtest(int(alarmed), int(episodes)).proportion_ci(0.95)
    per = 1000.0 * episodes / steps
    return float(ci.low * per), float(ci.high * per)


#: The share of nominal episodes with the lowest return that :func:`false_alarm_check` counts
#: apart: do the false alarms fall on the agent's own failures (a nominal LunarLander crash
#: is a transition unlike the nominal ones, ``benchmarks/worlds.py``)?
LOW_RETURN_SHARE = 0.1


def false_alarm_check(played, rate_per_1000: float, seeds: list[int],
                      settings: dict | None = None) -> dict[str, Any]:  # fmt: skip
    """The realised false alarms of an alarm on nominal episodes it was not calibrated on
    (``GuardedEpisode``s): per 1,000 steps, with a 95% interval (:func:`rate_interval`; it
    latches, so an episode alarms at most once). The alarm is the one the episodes were
    played with (their records' ``alarm``), or ``settings`` (``ShiftAlarm.to_dict()``)
    replayed on their records (:func:`first_alarm`): several alarms checked on one set of
    episodes. The one count of nominal false alarms: ``uaq calibrate``'s check and every
    benchmark's. ``low_return``: the alarmed among the :data:`LOW_RETURN_SHARE` of episodes
    with the lowest return (at least one episode)."""
    if settings is None:
        hit = np.array([ep.first_alarm() is not None for ep in played], bool)
    else:
        hit = np.array([first_alarm(settings, ep.records) is not None for ep in played], bool)
    fired = int(hit.sum())
    steps = sum(ep.length for ep in played)
    low = np.argsort([ep.ret for ep in played], kind="stable")
    low = low[: max(1, round(LOW_RETURN_SHARE * len(played)))]
    return {"episodes": len(played), "seeds": [seeds[0], seeds[-1]], "steps": int(steps),
            "alarmed": fired, "per_1000": 1000.0 * fired / steps,
            "interval_per_1000": list(rate_interval(fired, len(played), steps)),
            "asked_per_1000": float(rate_per_1000),
            "low_return": {"share": LOW_RETURN_SHARE, "episodes": int(len(low)),
                           "alarmed": int(hit[low].sum())}}  # fmt: skip

"""The transition monitor at run time (onnxruntime + numpy): how unlike the nominal
transitions is ``obs --action--> next_obs``? The model is written by
:mod:`uaq_monitor.train.dynamics`; its scores are higher for nominal transitions.

:class:`TransitionMonitor` scores single transitions (the one-step ``transition_score``:
stateless, what the service returns). :class:`TransitionTrack` follows one stream (an
episode, a robot) and adds the ``observer_score``, whose estimate is that stream's state:
one track per stream, reset when the stream starts again. Schema 1 files (no observer)
still load; their tracks give the one-step score only."""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from uaq_monitor.errors import ArtifactError, ObservationError
from uaq_monitor.versioned import parse_versioned

METADATA_KEY = "uaq_monitor_transition"
#: 2 adds the observer (output ``observer_score``, metadata ``observer_gain``); 3 the
#: innovations (output ``innovation``) and the observer's ``estimate_bounds``.
SCHEMA_VERSION = 3
SCORE_OUTPUT = "transition_score"
OBSERVER_OUTPUT = "observer_score"
INNOVATION_OUTPUT = "innovation"
#: The contact tail count's output: -1 where a transition leaves a counted cell of its
#: contact mode, else 0 (higher = nominal): :class:`uaq_monitor.train.dynamics.ContactTail`.
TAIL_OUTPUT = "tail_score"
#: The vector dynamics models :func:`uaq_monitor.train.dynamics.fit_dynamics` can fit;
#: ``auto`` fits the three and keeps the ridge model unless the more likely of the learned
#: ones (the ensemble, the hybrid) is clearly more likely on held-out runs
#: (:data:`uaq_monitor.train.dynamics.ENSEMBLE_MARGIN`). Here, torch-free, for ``uaq
#: calibrate``'s check of ``--dynamics``.
DYNAMICS_KINDS = ("auto", "ridge", "ensemble", "hybrid")
#: The lags of the whiteness score: the correlation of a stream's innovations with those
#: 1 and 2 steps before (AR(2) observation noise moves lag 2 only, ``benchmarks/peers.py``).
WHITENESS_LAGS = (1, 2)
#: The lags of the change scores: how far the observation moved in 1 and in 2 steps
#: (:func:`change_scores`).
CHANGE_LAGS = (1, 2)
#: Innovations are clipped to +-this before the whiteness scores, so that one heavy-tailed
#: residual (a contact, a wall) does not dominate the correlation.
INNOVATION_CLIP = 4.0
#: The alternative the whiteness scores weigh white innovations against: an autoregression
#: with this coefficient at the score's lag. Chosen between 0.5 and 0.8 on DEXTER's Medium
#: worlds (each lag's CUSUM alone at one false-alarm share): alike on ARNS, 0.8 ahead on
#: ARNO; both far ahead of the bare product the scores were before.
WHITENESS_RHO = 0.8
#: The ratio's constant term and variance under the alternative, computed once (the score
#: runs on every step of every stream).
_AR_CONST, _AR_VAR = -0.5 * math.log(1.0 - WHITENESS_RHO**2), 1.0 - WHITENESS_RHO**2


def model_choice_text(fit: dict[str, Any]) -> str:
    """The dynamics model a fit kept and why, in words: ``"ensemble (held-out
    log-likelihood per transition: ridge 4.66, ensemble 16.53)"`` (``fit``: the file's
    ``fit`` record)."""
    choice = fit["model_choice"]
    liks = ", ".join(f"{k} {v:.2f}" for k, v in choice["heldout_loglik"].items())
    return f"{choice['chosen']} (held-out log-likelihood per transition: {liks})"


class TransitionStep(NamedTuple):
    """One step of B streams (:meth:`TransitionMonitor.step_batch`): float64 [B] scores, the
    observer's estimates float32 [B, d] (NaN rows: restarted, see :func:`bound_estimate`),
    the innovations float32 [B, d] (the whitened one-step residuals: N(0, I) for nominal
    transitions), ``restarted`` bool [B] and the contact tail score float64 [B]
    (:data:`TAIL_OUTPUT`). The observer's, the innovations' and the tail's parts are None
    where the model has none (schema 1 / 2; a world without contact flags)."""

    transition_score: np.ndarray
    observer_score: np.ndarray | None
    estimate: np.ndarray | None
    innovation: np.ndarray | None
    restarted: np.ndarray | None
    tail_score: np.ndarray | None = None


def bound_estimate(estimate: np.ndarray, bounds) -> tuple[np.ndarray, np.ndarray]:
    """The observer's rule against divergence, the one place it is written: an estimate row
    that is not finite or leaves ``bounds`` (``(low [d], high [d])``, the fit's range widened,
    or None) is a restart, NaN, and the stream's next observation starts the estimate again.
    Returns ``(estimate [B, d], restarted bool [B])``."""
    est = np.asarray(estimate, np.float32)
    with np.errstate(invalid="ignore"):
        bad = ~np.isfinite(est).all(axis=1)
        if bounds is not None:
            lo, hi = bounds
            bad |= ((est < lo) | (est > hi)).any(axis=1)
    if bad.any():
        est = est.copy()
        est[bad] = np.nan
    return est, bad


def whiteness(innovation: np.ndarray, history: np.ndarray) -> np.ndarray:
    """The whiteness scores of B streams, one per lag L of :data:`WHITENESS_LAGS`: the mean
    over dimensions of the log-likelihood ratio of the innovation ``z_t`` under a lag-L
    autoregression with coefficient r (:data:`WHITENESS_RHO`) against white noise::

        -log(1 - r^2) / 2 - ((z_t - r z_{t-L})^2 / (1 - r^2) - z_t^2) / 2

    (z clipped to +-:data:`INNOVATION_CLIP`; -1.27 a step on average for white innovations,
    +0.51 where they are that correlated, and higher beyond). The ratio weighs the product
    ``z_t z_{t-L}`` against the two innovations' sizes, so that a large nominal residual
    alone does not read as correlation (a bare product's heavy tails set a CUSUM's
    thresholds high, and correlated noise took many steps to cross them: DEXTER's worlds,
    ``benchmarks/peers.py``). ``innovation`` [B, d];
    ``history`` [B, len(lags), d] the streams' earlier innovations (lag 1 first; NaN: none
    yet). float64 [B, len(lags)], NaN where a lag has no innovation yet (a missing score).
    The alarm watches both sides: high, the correlation at that lag grew (DEXTER's AR(1)
    noise moves lag 1 and 2, AR(2) noise lag 2); low, it fell or turned negative."""
    c, r = INNOVATION_CLIP, WHITENESS_RHO
    z = np.clip(np.asarray(innovation, np.float64), -c, c)[:, None, :]
    h = np.clip(np.asarray(history, np.float64), -c, c)[:, np.asarray(WHITENESS_LAGS) - 1]
    llr = _AR_CONST - ((z - r * h) ** 2 / _AR_VAR - z * z) / 2.0
    return llr.mean(axis=2)


def change_scores(difference: np.ndarray, earlier: np.ndarray | None,
                  scale: np.ndarray | float) -> np.ndarray:  # fmt: skip
    """The change scores of B streams, one per lag L of :data:`CHANGE_LAGS`: ``log(1 +
    mean over dimensions of (D_L / scale)^2)``, ``D_1`` the observation's one-step difference
    ``difference`` (``obs_t - obs_{t-1}``) and ``D_2 = difference + earlier`` (``obs_t -
    obs_{t-2}``; ``earlier`` the stream's previous difference, NaN: none yet, None: none
    kept, the lag-2 score NaN); ``scale`` [d]
    the nominal one-step differences' scale (the dynamics file's ``change_scale``). Model-free:
    a fitted model that observes its world through strong white noise predicts little of the
    next observation, so its residual hardly changes when the noise becomes correlated, while
    the observation's own steps shrink (AR(1) noise moves lag 1, AR(2) noise with a lag-2
    coefficient lag 2; a frozen sensor both). float64 [B, len(CHANGE_LAGS)], NaN where a lag
    has no difference yet; higher = more change; the alarm watches the low side."""
    d1 = np.asarray(difference, np.float64) / scale
    with np.errstate(invalid="ignore", over="ignore"):
        lag1 = (d1 * d1).mean(axis=1)
        if earlier is None:  # no lag 2 kept (frames): missing
            lag2 = np.full_like(lag1, np.nan)
        else:
            d2 = d1 + np.asarray(earlier, np.float64) / scale
            lag2 = (d2 * d2).mean(axis=1)
        return np.log1p(np.stack([lag1, lag2], axis=1))


def frame_change(difference: np.ndarray) -> np.ndarray:
    """The change scores of B streams of frames (observations with more than one axis: an
    Atari frame stack), which no dynamics model scores: :func:`change_scores` of the
    one-step difference of the whole observation, flattened ([B, n] in grey levels), at unit
    scale (the alarm standardises each score on its nominal values), lag 1 only (keeping a
    frame stack's difference for lag 2 would double a stream's state for little: the lag-2
    score is NaN, missing). A frozen camera moves it to 0, a darker picture below nominal
    (``benchmarks/atari_shifts.py``). float64 [B, len(CHANGE_LAGS)]."""
    return change_scores(difference, None, 1.0)


def difference_scale(obs: np.ndarray, next_obs: np.ndarray) -> np.ndarray:
    """The per-dimension scale of nominal one-step observation differences ``next_obs -
    obs`` ([n, d] each): their robust scale (1.4826 MAD), their std where that is 0 (a
    dimension that mostly stands still: a contact flag), 1 where that is 0 too. float64
    [d], what :func:`change_scores` divides by (the dynamics file's ``change_scale``)."""
    d = np.asarray(next_obs, np.float64) - np.asarray(obs, np.float64)
    d = d[np.isfinite(d).all(axis=1)]
    mad = 1.4826 * np.median(np.abs(d - np.median(d, axis=0)), axis=0)
    sd = d.std(axis=0)
    return np.where(mad > 0, mad, np.where(sd > 0, sd, 1.0))


def push_innovation(history: np.ndarray | None, innovation: np.ndarray) -> np.ndarray:
    """One stream's innovation history after a transition: ``innovation`` [d] first, then
    the earlier ones, :data:`WHITENESS_LAGS`'s longest lag kept (float32 [k, d])."""
    z = np.asarray(innovation, np.float32)[None]
    if history is None:
        return z
    return np.concatenate([z, np.asarray(history, np.float32)])[: max(WHITENESS_LAGS)]


@dataclass
class TransitionMonitor:
    """A loaded dynamics model: ``score(obs, action, next_obs)`` and ``score_batch``."""

    path: Path
    metadata: dict[str, Any]
    sha256: str
    session: Any = field(repr=False)

    @classmethod
    def load(cls, path: str | Path) -> TransitionMonitor:
        import onnxruntime as ort

        from uaq_monitor.artifact import session_options

        p = Path(path)
        try:
            data = p.read_bytes()
            sess = ort.InferenceSession(data, sess_options=session_options(),
                                        providers=["CPUExecutionProvider"])  # fmt: skip
        except Exception as exc:  # OSError, or onnxruntime's own exception types
            raise ArtifactError(f"{p} is not a loadable ONNX model: {exc}") from exc
        raw = sess.get_modelmeta().custom_metadata_map.get(METADATA_KEY)
        if raw is None:
            raise ArtifactError(f"{p} is not a uaq-monitor transition model (no {METADATA_KEY!r})")
        meta = parse_versioned(raw, f"{p}: the {METADATA_KEY!r} metadata",
                               version=tuple(range(1, SCHEMA_VERSION + 1)), error=ArtifactError,
                               version_key="schema_version")  # fmt: skip
        return cls(p, meta, hashlib.sha256(data).hexdigest(), sess)

    def __getstate__(self) -> dict[str, Any]:
        # a session cannot be pickled: reload from the path, refusing a changed file
        state = dict(self.__dict__)
        state.pop("session")
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        fresh = TransitionMonitor.load(state["path"])
        if fresh.sha256 != state["sha256"]:
            raise ArtifactError(f"{state['path']} changed since it was loaded")
        self.__dict__.update(state, session=fresh.session)

    @property
    def obs_dim(self) -> int:
        return int(self.metadata["obs_dim"])

    @property
    def observer_gain(self) -> float | None:
        """The observer's gain; None for a schema 1 model (no observer)."""
        g = self.metadata.get("observer_gain")
        return None if g is None else float(g)

    @cached_property
    def has_innovation(self) -> bool:
        """The graph gives the innovations (schema 3): the whiteness scores can be had."""
        return INNOVATION_OUTPUT in {o.name for o in self.session.get_outputs()}

    @cached_property
    def has_tail(self) -> bool:
        """The graph gives the contact tail score (:data:`TAIL_OUTPUT`): the observation has
        contact flags."""
        return TAIL_OUTPUT in {o.name for o in self.session.get_outputs()}

    @cached_property
    def change_scale(self) -> np.ndarray | None:
        """The nominal one-step observation differences' scale, float64 [d]
        (:func:`difference_scale`); None in a file written before it (no change scores)."""
        c = self.metadata.get("change_scale")
        return None if c is None else np.asarray(c, np.float64)

    @property
    def estimate_bounds(self) -> tuple[np.ndarray, np.ndarray] | None:
        """The observer's bounds (schema 3), ``(low [d], high [d])`` float32; None before."""
        b = self.metadata.get("estimate_bounds")
        if b is None:
            return None
        return np.asarray(b[0], np.float32), np.asarray(b[1], np.float32)

    def _check(self, obs, actions, next_obs) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        x = np.asarray(obs, np.float32)
        y = np.asarray(next_obs, np.float32)
        a = np.asarray(actions, np.int64).reshape(-1)
        d = self.obs_dim
        if x.ndim != 2 or x.shape[1] != d or y.shape != x.shape or a.shape[0] != x.shape[0]:
            raise ObservationError(
                f"expected obs [B, {d}], actions [B], next_obs [B, {d}]; got {list(x.shape)}, "
                f"{list(a.shape)}, {list(y.shape)}"
            )
        n_act = int(self.metadata["n_actions"])
        if a.size and (a.min() < 0 or a.max() >= n_act):
            raise ObservationError(f"actions must be in 0..{n_act - 1}")
        return x, a, y

    def outputs(self, names: list[str], obs, actions, next_obs) -> list[np.ndarray]:
        """The graph's outputs ``names`` for B transitions (shapes and actions checked)."""
        x, a, y = self._check(obs, actions, next_obs)
        return self.session.run(names, {"obs": x, "action": a, "next_obs": y})

    def score_batch(self, obs, actions, next_obs) -> np.ndarray:
        """One-step transition scores float64 [B] (higher = nominal) of B transitions."""
        return self.outputs([SCORE_OUTPUT], obs, actions, next_obs)[0].astype(np.float64)

    def step_batch(self, estimates, obs, actions, next_obs) -> TransitionStep:
        """One step of B streams from the observer's estimates [B, d] of ``obs`` (None, or
        NaN rows: streams that start here, estimated by their observation): one graph call
        of 2B rows. A new estimate that diverges restarts (:func:`bound_estimate`), so no
        NaN or inf ever comes from finite observations."""
        x, a, y = self._check(obs, actions, next_obs)
        g = self.observer_gain
        innov, tail = self.has_innovation, self.has_tail
        names = ([SCORE_OUTPUT] + ([INNOVATION_OUTPUT] if innov else [])
                 + ([TAIL_OUTPUT] if tail else []))  # fmt: skip
        if g is None:
            out = self.outputs(names, x, a, y)
            return TransitionStep(out[0].astype(np.float64), None, None,
                                  out[1] if innov else None, None,
                                  out[-1].astype(np.float64) if tail else None)  # fmt: skip
        est = x if estimates is None else np.asarray(estimates, np.float32)
        est = np.where(np.isfinite(est), est, x)
        rows = np.concatenate([x, est + g * (x - est)])
        out = self.outputs(["pred_mean", OBSERVER_OUTPUT, *names], rows, np.r_[a, a],
                           np.concatenate([y, y]))  # fmt: skip
        b = len(x)
        new, restarted = bound_estimate(out[0][b:], self.estimate_bounds)
        obs_score = out[1][b:].astype(np.float64)
        # a diverged estimate's score is the worst finite one, never NaN or inf
        obs_score = np.where(np.isfinite(obs_score), obs_score, np.finfo(np.float32).min)
        return TransitionStep(out[2][:b].astype(np.float64), obs_score, new,
                              out[3][:b] if innov else None, restarted,
                              out[-1][:b].astype(np.float64) if tail else None)  # fmt: skip

    def step_one(self, estimate, obs, action: int, next_obs) -> TransitionStep:
        """One stream's transition ``obs --action--> next_obs`` from the observer's
        ``estimate`` of ``obs`` (None: the stream starts here): :meth:`step_batch`'s fields
        for one row (floats, a [d] estimate and innovation). A non-finite observation gives
        NaN scores and no estimate (the observer restarts at the next finite one)."""
        x = np.asarray(obs, np.float32).reshape(1, -1)
        y = np.asarray(next_obs, np.float32).reshape(1, -1)
        observer = self.observer_gain is not None
        if not (np.isfinite(x).all() and np.isfinite(y).all()):
            nan = float("nan")
            return TransitionStep(nan, nan if observer else None, None, None, None,
                                  nan if self.has_tail else None)  # fmt: skip
        est = None if estimate is None else np.asarray(estimate, np.float32).reshape(1, -1)
        r = self.step_batch(est, x, [int(action)], y)
        new = None if r.estimate is None or not np.isfinite(r.estimate[0]).all() else r.estimate[0]
        return TransitionStep(
            float(r.transition_score[0]),
            None if r.observer_score is None else float(r.observer_score[0]), new,
            None if r.innovation is None else r.innovation[0],
            None if r.restarted is None else bool(r.restarted[0]),
            None if r.tail_score is None else float(r.tail_score[0]),
        )  # fmt: skip

    def episode_scores(self, obs, actions, next_obs) -> tuple[np.ndarray, np.ndarray | None]:
        """The one-step and the observer scores float64 [T] along one run of T consecutive
        transitions (an episode); the observer's are None for a schema 1 model."""
        x, a, y = self._check(obs, actions, next_obs)
        if self.observer_gain is None:
            return self.score_batch(x, a, y), None
        track = TransitionTrack(self)  # each step gives both scores: one call per transition
        pairs = [track.update(x[t], int(a[t]), y[t]) for t in range(len(x))]
        both = np.array(pairs, float).reshape(-1, 2)
        return both[:, 0], both[:, 1]

    def score(self, obs, action: int, next_obs) -> float:
        """The score of one transition (NaN for non-finite observations)."""
        x = np.asarray(obs, np.float32).reshape(1, -1)
        y = np.asarray(next_obs, np.float32).reshape(1, -1)
        if not (np.isfinite(x).all() and np.isfinite(y).all()):
            return float("nan")
        return float(self.score_batch(x, [int(action)], y)[0])


class TransitionTrack:
    """One stream's transition scores: ``update(obs, action, next_obs) -> (transition_score,
    observer_score)`` for consecutive transitions of the stream (``observer_score`` None for
    a schema 1 model). Keeps the observer's estimate; :meth:`reset` when the stream starts
    again (a new episode). A non-finite observation gives NaN scores and restarts the
    estimate at the next finite one."""

    def __init__(self, monitor: TransitionMonitor) -> None:
        self.monitor = monitor
        self.estimate: np.ndarray | None = None

    def reset(self) -> None:
        self.estimate = None

    def update(self, obs, action: int, next_obs) -> tuple[float, float | None]:
        r = self.monitor.step_one(self.estimate, obs, action, next_obs)
        self.estimate = r.estimate
        return r.transition_score, r.observer_score

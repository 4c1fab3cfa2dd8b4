"""The guarded step, written once: decide, score the transition, update the shift alarm,
choose the action to execute (onnxruntime + numpy).

Every path that runs a policy under the Guard steps a stream: the wrappers
(:mod:`uaq_monitor.wrappers.guarded`), ``POST /v1/act`` (stateless: the stream's state comes in
the request's ``previous`` and goes back in the answer), the demo, the benchmarks and the
calibration's nominal rollouts (so that the alarm is calibrated on the behaviour it will watch).

A stream is one episode, robot or client. Its state: the previous observation and the action
executed on it, the observer's estimate, and the alarm's CUSUM sums (latched once it fires).
:class:`GuardStream` is one stream; :class:`GuardStreams` is B of them stepped with one
batched Guard call (a vector env).

What the step executes (``executed_action``; None = abstain):

1. once the shift alarm has fired and ``on_alarm`` is not 'report': the Guard's fallback
   ('fallback') or None ('abstain'), for the rest of the stream;
2. else, on an OOD decision with ``on_ood`` 'fallback' / 'noop' / 'abstain': the Guard's
   fallback / ``noop_action`` / None;
3. else the requested action (the caller's policy, else the model's greedy action). Where
   there is none (the model could not be run: a non-finite observation), the fallback.

The defaults, ``on_ood='report'`` and ``on_alarm='fallback'`` (where the Guard has a
fallback), intervene on the episode-level
alarm (calibrated for a false-alarm rate) and report every per-state decision: a threshold at
95% TPR flags one nominal state in twenty by design, and acting on each flag drives a
balancing agent into states that really are OOD (``benchmarks/guard_price.py`` measures it).
``on_ood='report'`` with ``on_alarm='report'`` is the shadow mode: every decision, score and
alarm reported and counted, no action changed.

One rule for the scores the alarm is given: a missing one (a stream's first step, or no
dynamics model) leaves that part's sum alone; a non-finite one counts as the largest step
(:func:`~uaq_monitor.runtime.alarm.cusum_step`). Frames (observations with more than one
axis) get the model-free change score of
:func:`~uaq_monitor.runtime.transition.frame_change` (:func:`scores_frames`), and where the
calibration has one, the transition score of the inverse-dynamics model
(:mod:`uaq_monitor.train.inverse`) beside it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, NamedTuple

import numpy as np

from uaq_monitor.errors import ConfigError
from uaq_monitor.runtime.alarm import (
    CHANGE_SCORES,
    WHITENESS_SCORES,
    ShiftAlarm,
    cusum_step,
    lag_scores,
)
from uaq_monitor.runtime.guard import Guard
from uaq_monitor.runtime.transition import (
    CHANGE_LAGS,
    WHITENESS_LAGS,
    change_scores,
    frame_change,
    push_innovation,
    whiteness,
)

if TYPE_CHECKING:  # the serve extra; the stream only calls its methods
    from uaq_monitor.serve.metrics import Metrics

#: What to execute on a per-state OOD decision (before the alarm fires).
ON_OOD = ("report", "fallback", "noop", "abstain")
#: What to execute once the shift alarm has fired.
ON_ALARM = ("report", "fallback", "abstain")
#: The default on a per-state OOD decision: report it.
DEFAULT_ON_OOD = "report"


def default_on_alarm(guard: Guard) -> str:
    """The default once the alarm fires: the Guard's fallback where it has one, else
    'report' (an abstaining Guard has nothing to execute instead)."""
    return "fallback" if guard.has_fallback else "report"


#: Reasons whose observation cannot start a transition (it did not reach the model).
_UNREADABLE = ("non_finite_observation", "float32_overflow")


#: The fields of ``info["uaq"]`` (:meth:`StepRecord.to_info`, :meth:`BatchStepRecord.to_info`).
INFO_FIELDS = (
    "energy",
    "threshold",
    "in_distribution",
    "requested_action",
    "executed_action",
    "fallback_used",
    "reason",
    "transition_score",
    "observer_score",
    "whiteness",
    "change",
    "tail_score",
    "alarm",
)


def _finite_or_none(v: float | None) -> float | None:
    return v if v is not None and math.isfinite(v) else None


class StepRecord(NamedTuple):
    """What one guarded step decided and saw. Scores: higher = in-distribution / nominal.

    ``transition_score`` / ``observer_score``: of the transition into this observation (None
    on a stream's first step or without a dynamics model); ``whiteness``: how likely its
    innovation is correlated with those of the previous transitions (an autoregression's
    log-likelihood ratio against white noise), one per lag
    (:func:`~uaq_monitor.runtime.transition.whiteness`; a lag's None until the stream has
    had that many transitions; None with a dynamics model without innovations); ``change``:
    how far the observation moved in 1 and in 2 steps
    (:func:`~uaq_monitor.runtime.transition.change_scores`; None on the first step or with a
    dynamics file without ``change_scale``, the lag-2 one None until the third; on frames
    :func:`~uaq_monitor.runtime.transition.frame_change`, lag 1
    only); ``tail_score``: -1 where the transition left a counted cell of its contact mode,
    else 0 (:class:`~uaq_monitor.train.dynamics.ContactTail`; None without contact flags, or
    on the first step).
    ``alarm``: the shift alarm, latched (None without one); ``alarm_new``: it fired at this
    step. ``estimate``, ``innovations``, ``difference`` and ``cusum``: the stream's state
    after the step (the observer's estimate of this observation, the innovations of the
    latest transitions, the latest first, the observation's latest one-step difference, the
    alarm's sums in
    ``ShiftAlarm.part_names`` order), what a stateless client sends back with its next
    observation. ``observer_restarted``: the observer's estimate diverged at this step and
    restarts from the next observation.
    """

    energy: float
    threshold: float
    in_distribution: bool
    reason: str
    requested_action: int | None
    executed_action: int | None
    fallback_used: bool
    transition_score: float | None
    observer_score: float | None
    alarm: bool | None
    alarm_new: bool
    estimate: np.ndarray | None
    cusum: tuple[float, ...] | None
    whiteness: tuple[float | None, ...] | None = None
    innovations: np.ndarray | None = None
    observer_restarted: bool = False
    change: tuple[float | None, ...] | None = None
    difference: np.ndarray | None = None
    tail_score: float | None = None

    def to_info(self) -> dict[str, Any]:
        """``info["uaq"]`` of the wrappers: the :data:`INFO_FIELDS`."""
        return {k: getattr(self, k) for k in INFO_FIELDS}

    def to_json(self, transitions: bool = True) -> dict[str, Any]:
        """A ``/v1/act`` decision: JSON values, non-finite numbers as null. The stream's
        fields where the Guard has them: ``transition_score``, ``observer_score`` and
        ``estimate`` (null without an observer, or before its first transition) with a
        dynamics model (``transitions``), ``tail_score`` where the model has a contact tail
        count (present once the stream has a transition), ``alarm`` and ``cusum`` with a
        shift alarm."""
        out = {
            "action": self.executed_action,
            "requested_action": self.requested_action,
            "energy": _finite_or_none(self.energy),
            "in_distribution": self.in_distribution,
            "fallback_used": self.fallback_used,
            "reason": self.reason,
        }
        if transitions:
            out["transition_score"] = _finite_or_none(self.transition_score)
            out["observer_score"] = _finite_or_none(self.observer_score)
            w = self.whiteness
            out["whiteness"] = None if w is None else [_finite_or_none(v) for v in w]
            c = self.change
            out["change"] = None if c is None else [_finite_or_none(v) for v in c]
            if self.tail_score is not None:
                out["tail_score"] = _finite_or_none(self.tail_score)
            for name in ("estimate", "innovations", "difference"):
                e = getattr(self, name)
                out[name] = e.tolist() if e is not None and np.isfinite(e).all() else None
            if self.observer_restarted:
                out["observer_restarted"] = True
        if self.cusum is not None:
            out["alarm"] = self.alarm
            out["cusum"] = list(self.cusum)
        return out


@dataclass
class StreamState:
    """A stream's state between steps: the previous observation and the action executed on
    it (None: the stream starts), the observer's estimate of that observation, the
    innovations of the latest transitions ([k, d], the latest first), the observation's
    latest one-step difference ([d]: the change scores' lag 2), the alarm's sums and whether
    it fired."""

    observation: np.ndarray | None = None
    action: int | None = None
    estimate: np.ndarray | None = None
    #: the alarm's sums, one per part (a list or an array of floats)
    cusum: Any = None
    fired: bool = False
    innovations: np.ndarray | None = None
    difference: np.ndarray | None = None


def scores_frames(guard: Guard) -> bool:
    """Whether the stream gives ``guard``'s observations the model-free frame change score
    (:func:`~uaq_monitor.runtime.transition.frame_change`): frames (more than one axis),
    with or without a model (an inverse-dynamics model of frames,
    :mod:`uaq_monitor.train.inverse`, gives the transition score beside it)."""
    return guard.artifact.frames


def check_modes(guard: Guard, on_ood: str, on_alarm: str, noop_action: int | None) -> None:
    """The one check of a stream's modes, raised where a wrapper or the service is built."""
    if on_ood not in ON_OOD:
        raise ConfigError(f"on_ood must be one of {ON_OOD}, got {on_ood!r}")
    if on_alarm not in ON_ALARM:
        raise ConfigError(f"on_alarm must be one of {ON_ALARM}, got {on_alarm!r}")
    n = guard.artifact.n_actions
    if on_ood == "noop" and (noop_action is None or not 0 <= int(noop_action) < n):
        raise ConfigError(f"on_ood='noop' needs noop_action in 0..{n - 1}, got {noop_action!r}")
    needs = [m for m, v in (("on_ood", on_ood), ("on_alarm", on_alarm)) if v == "fallback"]
    if needs and not guard.has_fallback:
        raise ConfigError(
            f"{needs[0]}='fallback' needs a Guard with a fallback_action or fallback_policy "
            f"(Guard.load(..., fallback_policy=...)); or {needs[0]}='report' (shadow mode)"
        )


def deployment_mismatch(guard: Guard, on_ood: str) -> str | None:
    """A one-line warning when the calibration's alarm was calibrated on episodes played
    with another ``on_ood`` than this deployment's (its false-alarm rate then does not hold:
    other behaviour, other episodes); None when they agree or nothing is recorded."""
    alarm = None if guard.calibration is None else guard.calibration.alarm
    calibrated = ((alarm or {}).get("deployment") or {}).get("on_ood")
    if calibrated is None or calibrated == on_ood:
        return None
    return (
        f"the shift alarm was calibrated on episodes played with on_ood={calibrated!r}; with "
        f"on_ood={on_ood!r} its false-alarm rate does not hold: recalibrate with "
        f"`uaq calibrate ... --on-ood {on_ood}`"
    )


class _Alarm:
    """The calibration's alarm as arrays: its parts' names and ``(mu, sigma, h, k, max_z,
    leak)``."""

    def __init__(self, alarm: ShiftAlarm) -> None:
        self.parts = alarm.part_names
        #: the score each part watches
        self.scores = alarm.part_scores
        params = alarm.params()
        self.mu, self.sigma, self.h, self.k, self.max_z, self.leak = params
        #: per part, (score, mu, signed sigma, h, k, max_z, leak) as Python floats: one stream's
        #: update
        self.rows = [(p, *col) for p, col in zip(self.scores, params.T.tolist(), strict=True)]


def _alarm_of(guard: Guard) -> _Alarm | None:
    """The Guard's alarm as arrays, built once per calibration record (the service builds a
    stream per request)."""
    record = None if guard.calibration is None else guard.calibration.alarm
    key = (id(record), guard.transition is None)
    cached = guard.__dict__.get("_stream_alarm")
    if cached is not None and cached[0] == key:
        return cached[1]
    a = guard.new_alarm()
    out = None if a is None else _Alarm(a)
    guard.__dict__["_stream_alarm"] = (key, out)
    return out


class Observed(NamedTuple):
    """:meth:`GuardStream.observe`'s result, the input of :meth:`GuardStream.act`."""

    obs: Any
    decision: Any
    transition_score: float | None
    observer_score: float | None
    alarm: bool | None
    alarm_new: bool
    whiteness: tuple[float | None, ...] | None = None
    restarted: bool = False
    change: tuple[float | None, ...] | None = None
    tail_score: float | None = None

    def to_info(self) -> dict[str, Any]:
        """The record's fields before an action is chosen: the model's own action as the
        requested one, none executed yet (``reset``'s info)."""
        d = self.decision
        return StepRecord(
            d.energy, d.threshold, d.in_distribution, d.reason, d.requested_action, None,
            False, self.transition_score, self.observer_score, self.alarm, self.alarm_new,
            None, None, self.whiteness, change=self.change, tail_score=self.tail_score,
        ).to_info()  # fmt: skip


class GuardStream:
    """One stream of guarded steps: ``step(obs, requested=None) -> StepRecord``.

    Args:
        guard: a loaded :class:`~uaq_monitor.runtime.guard.Guard`.
        on_ood: 'report' (default), 'fallback', 'noop' or 'abstain' (see the module).
        on_alarm: 'fallback', 'report' or 'abstain'; by default 'fallback' where the Guard
            has a fallback, else 'report'.
        noop_action: the action of ``on_ood='noop'``.
        metrics: optional ``uaq_monitor.serve.metrics.Metrics``: every step is counted.

    ``step`` takes the observation and the caller's own action for it (None: the model's
    greedy action) and returns the record, ``executed_action`` the one to execute. The
    stream then takes that action as executed on ``obs``: the next ``step`` scores the
    transition into its observation. Call :meth:`reset` when the stream starts again.
    """

    def __init__(
        self,
        guard: Guard,
        *,
        on_ood: str = DEFAULT_ON_OOD,
        on_alarm: str | None = None,
        noop_action: int | None = None,
        metrics: Metrics | None = None,
        state: StreamState | None = None,
    ) -> None:
        on_alarm = default_on_alarm(guard) if on_alarm is None else on_alarm
        check_modes(guard, on_ood, on_alarm, noop_action)
        self.guard, self.on_ood, self.on_alarm = guard, on_ood, on_alarm
        self.noop_action = None if noop_action is None else int(noop_action)
        self.metrics = metrics
        self._alarm = _alarm_of(guard)
        self.state = self._started(state)

    def _started(self, state: StreamState | None) -> StreamState:
        """``state`` (None: a new stream's) with the alarm's sums at 0 where it has none."""
        state = state if state is not None else StreamState()
        if self._alarm is not None and state.cusum is None:
            state.cusum = [0.0] * len(self._alarm.parts)
        return state

    def fork(self, state: StreamState | None = None) -> GuardStream:
        """Another stream of this one's Guard, modes and metrics, from ``state`` (None: a
        new stream), without checking the modes again: the service forks one per stateless
        request from a stream it built once."""
        new = object.__new__(GuardStream)
        new.__dict__.update(self.__dict__)
        new.state = self._started(state)
        return new

    @property
    def has_alarm(self) -> bool:
        return self._alarm is not None

    def reset(self) -> None:
        """The stream starts again (a new episode): no previous observation, sums at 0."""
        self.state = self._started(None)

    def _transition(self, obs):
        """The transition into ``obs``: ``(transition, observer, whiteness, change,
        restarted, tail)`` scores (None where missing); updates the observer's estimate, the
        innovations and the difference."""
        st, monitor = self.state, self.guard.transition
        if st.observation is None:
            return None, None, None, None, False, None
        change = None
        if scores_frames(self.guard):
            with np.errstate(over="ignore", invalid="ignore"):
                diff = np.asarray(obs, np.float32).reshape(1, -1) - st.observation.reshape(1, -1)
            c = frame_change(diff)[0] if np.isfinite(diff).all() else (math.nan,) * 2
            change = tuple(None if v != v else float(v) for v in c)
        if monitor is None:
            return None, None, None, change, False, None
        if monitor.change_scale is not None:
            with np.errstate(over="ignore", invalid="ignore"):
                diff = np.asarray(obs, np.float32).reshape(-1) - st.observation.reshape(-1)
            if np.isfinite(diff).all():
                earlier = st.difference if st.difference is not None else np.full_like(diff, np.nan)
                c = change_scores(diff[None], earlier[None], monitor.change_scale)[0].tolist()
                change = tuple(None if v != v else v for v in c)
                st.difference = diff
            else:
                st.difference = None
        r = monitor.step_one(st.estimate, st.observation, st.action, obs)
        w = None
        hist = st.innovations
        if r.innovation is not None and hist is not None:
            lags = max(WHITENESS_LAGS)
            padded = np.full((1, lags, len(r.innovation)), np.nan)
            padded[0, : len(hist)] = hist[:lags]
            with np.errstate(invalid="ignore"):
                w = tuple(None if v != v else v for v in
                          whiteness(r.innovation[None], padded)[0].tolist())  # fmt: skip
        st.estimate = r.estimate
        st.innovations = None if r.innovation is None else push_innovation(hist, r.innovation)
        return r.transition_score, r.observer_score, w, change, bool(r.restarted), r.tail_score

    def _update_alarm(self, given: dict[str, float | None]) -> tuple[bool | None, bool]:
        a, st = self._alarm, self.state
        if a is None:
            return None, False
        sums, fired = list(st.cusum), st.fired
        for i, (part, mu, sigma, h, k, max_z, leak) in enumerate(a.rows):
            score = given[part]
            if score is not None:  # a missing score leaves the part's sum alone
                sums[i] = cusum_step(float(sums[i]), float(score), mu, sigma, k, max_z, leak)
                fired = fired or sums[i] > h
        was, st.cusum, st.fired = st.fired, sums, fired
        return fired, fired and not was

    def step(self, obs, requested: int | None = None) -> StepRecord:
        """:meth:`observe` then :meth:`act`: the whole guarded step."""
        return self.act(self.observe(obs), requested)

    def observe(self, obs) -> Observed:
        """The part of the step that does not depend on the action: the decision, the
        transition into ``obs`` and the alarm. Follow each call with one :meth:`act`."""
        d = self.guard.decide(obs)
        transition, observer, white, change, restarted, tail = self._transition(obs)
        scores = {"energy": d.energy, "transition": transition, "observer": observer,
                  "tail": tail, **lag_scores(white, change)}  # fmt: skip
        alarm, alarm_new = self._update_alarm(scores)
        return Observed(obs, d, transition, observer, alarm, alarm_new, white, restarted, change,
                        tail)  # fmt: skip

    def act(self, seen: Observed, requested: int | None = None) -> StepRecord:
        """The action to execute on :meth:`observe`'s observation, given the caller's own
        ``requested`` action (None: the model's); the stream takes it as executed."""
        guard, st = self.guard, self.state
        obs, d, transition, observer, alarm, alarm_new, white, restarted, change, tail = seen
        want = d.requested_action if requested is None else int(requested)
        fallback_used = False
        if alarm and self.on_alarm != "report":
            executed = guard.fallback(obs) if self.on_alarm == "fallback" else None
            fallback_used = executed is not None
        elif d.in_distribution or self.on_ood == "report":
            executed = want
            if executed is None:  # the model could not act on this observation
                executed = guard.fallback(obs)
                fallback_used = executed is not None
        elif self.on_ood == "fallback":
            executed = guard.fallback(obs)
            fallback_used = executed is not None
        elif self.on_ood == "noop":
            executed = self.noop_action
        else:
            executed = None
        if self.metrics is not None:
            self.metrics.observe_one(d.reason, d.energy, fallback_used)
            self.metrics.observe_transition(transition, alarm_new, observer=observer)
        if executed is not None and d.reason not in _UNREADABLE:
            st.observation, st.action = np.asarray(obs, np.float32), int(executed)
        else:
            st.observation = st.action = st.estimate = st.innovations = st.difference = None
        monitor = guard.transition
        return StepRecord(
            d.energy, d.threshold, d.in_distribution, d.reason, want, executed, fallback_used,
            transition, observer, alarm, alarm_new,
            None if monitor is None or monitor.observer_gain is None else st.estimate,
            None if st.cusum is None else tuple(map(float, st.cusum)), white,
            st.innovations, restarted, change, st.difference, tail,
        )  # fmt: skip


class BatchStepRecord(NamedTuple):
    """:class:`StepRecord` of B streams as arrays: actions int64 (-1 = abstain / none), scores
    float64 (NaN = none), ``alarm`` bool [B] or None without an alarm."""

    energy: np.ndarray
    threshold: float
    in_distribution: np.ndarray
    reason: np.ndarray
    requested_action: np.ndarray
    executed_action: np.ndarray
    fallback_used: np.ndarray
    transition_score: np.ndarray
    observer_score: np.ndarray
    alarm: np.ndarray | None
    alarm_new: np.ndarray | None
    #: [B, lags]
    whiteness: np.ndarray | None = None
    #: [B, lags]
    change: np.ndarray | None = None
    tail_score: np.ndarray | None = None

    def to_info(self) -> dict[str, Any]:
        """``infos["uaq"]`` of the vector wrapper: the fields of :meth:`StepRecord.to_info`,
        each an array over the sub-envs."""
        return {k: getattr(self, k) for k in INFO_FIELDS}

    def to_json(self) -> list[dict[str, Any]]:
        """The rows as ``/v1/act`` decisions of a batch (independent observations: no stream
        fields), built from whole columns."""
        cols = zip(self.executed_action.tolist(), self.requested_action.tolist(),
                   self.energy.tolist(), self.in_distribution.tolist(),
                   self.fallback_used.tolist(), self.reason.tolist(), strict=True)  # fmt: skip
        return [
            {"action": None if a < 0 else a, "requested_action": None if r < 0 else r,
             "energy": e if math.isfinite(e) else None, "in_distribution": i,
             "fallback_used": f, "reason": why}
            for a, r, e, i, f, why in cols
        ]  # fmt: skip

    def __getitem__(self, i: int) -> StepRecord:
        def opt(v: float) -> float | None:
            return None if np.isnan(v) else float(v)

        def act(v: int) -> int | None:
            return None if v < 0 else int(v)

        return StepRecord(
            float(self.energy[i]), self.threshold, bool(self.in_distribution[i]),
            str(self.reason[i]), act(self.requested_action[i]), act(self.executed_action[i]),
            bool(self.fallback_used[i]), opt(self.transition_score[i]),
            opt(self.observer_score[i]), None if self.alarm is None else bool(self.alarm[i]),
            False if self.alarm_new is None else bool(self.alarm_new[i]), None, None,
            None if self.whiteness is None else tuple(opt(v) for v in self.whiteness[i]),
            change=None if self.change is None else tuple(opt(v) for v in self.change[i]),
            tail_score=None if self.tail_score is None else opt(self.tail_score[i]),
        )  # fmt: skip


class GuardStreams:
    """B streams stepped together (a vector env): one batched Guard call, one batched
    transition call and one array update of the alarms per step; the same rule as
    :class:`GuardStream`, row by row.

    ``step(obs [B, ...], requested [B] or None, starts=None)``: ``starts`` (bool [B]) marks the
    streams whose observation begins an episode (they are reset first). A fallback that is
    None (an abstaining Guard) is -1 in ``executed_action``; a vector env must step every
    sub-env, so :class:`~uaq_monitor.wrappers.GuardedVectorEnv` refuses such a Guard.
    """

    def __init__(
        self,
        guard: Guard,
        n: int,
        *,
        on_ood: str = DEFAULT_ON_OOD,
        on_alarm: str | None = None,
        noop_action: int | None = None,
        metrics=None,
    ) -> None:
        on_alarm = default_on_alarm(guard) if on_alarm is None else on_alarm
        check_modes(guard, on_ood, on_alarm, noop_action)
        self.guard, self.n, self.on_ood, self.on_alarm = guard, int(n), on_ood, on_alarm
        self.noop_action = None if noop_action is None else int(noop_action)
        self.metrics = metrics
        self._alarm = _alarm_of(guard)
        self._frames = scores_frames(guard)
        self.reset()

    def reset(self, rows=None) -> None:
        """Start the streams ``rows`` (all by default) again."""
        if rows is None:
            d = int(np.prod(self.guard.artifact.obs_shape))
            self._prev = np.full((self.n, d), np.nan, np.float32)
            self._prev_action = np.full(self.n, -1, np.int64)
            self._estimate = np.full((self.n, d), np.nan, np.float32)
            self._innov = np.full((self.n, max(WHITENESS_LAGS), d), np.nan, np.float32)
            self._diff = np.full((self.n, d), np.nan, np.float32)
            p = 0 if self._alarm is None else len(self._alarm.parts)
            self._cusum = np.zeros((self.n, p))
            self._fired = np.zeros(self.n, bool)
            return
        rows = np.asarray(rows)
        self._prev[rows] = np.nan
        self._prev_action[rows] = -1
        self._estimate[rows] = np.nan
        self._innov[rows] = np.nan
        self._diff[rows] = np.nan
        self._cusum[rows] = 0.0
        self._fired[rows] = False

    def _fallbacks(self, obs: np.ndarray, rows: np.ndarray) -> np.ndarray:
        g = self.guard
        if g.fallback_policy is None:
            return np.full(rows.size, -1 if g.fallback_action is None else g.fallback_action)
        return np.array([-1 if (a := g.fallback(obs[i])) is None else a for i in rows], np.int64)

    def step(self, obs, requested=None, starts=None) -> BatchStepRecord:
        g = self.guard
        if starts is not None and np.any(starts):
            self.reset(np.flatnonzero(starts))
        b = g.decide_batch(obs)
        with np.errstate(over="ignore"):  # float32 overflow: the decision's reason says so
            x = np.asarray(obs, np.float32).reshape(self.n, self._prev.shape[1])
        # the transitions into obs: streams with a previous observation
        trans = np.full(self.n, np.nan)
        observer = np.full(self.n, np.nan)
        white = np.full((self.n, len(WHITENESS_LAGS)), np.nan)
        change = np.full((self.n, len(CHANGE_LAGS)), np.nan)
        tail = np.full(self.n, np.nan)
        has_prev = self._prev_action >= 0
        monitor = g.transition
        if monitor is not None and has_prev.any():
            ok = has_prev & np.isfinite(x).all(axis=1)
            if monitor.change_scale is not None:
                with np.errstate(over="ignore", invalid="ignore"):
                    diff = np.where(ok[:, None], x - self._prev, np.nan)
                ok_d = np.isfinite(diff).all(axis=1)
                change[ok_d] = change_scores(diff[ok_d], self._diff[ok_d], monitor.change_scale)
                self._diff = np.where(ok_d[:, None], diff, np.nan).astype(np.float32)
            # the observer's estimates and the innovations, where the model has them
            new_est = None if monitor.observer_gain is None else np.full_like(self._estimate,
                                                                              np.nan)  # fmt: skip
            new_innov = np.full_like(self._innov, np.nan) if monitor.has_innovation else None
            if ok.any():
                est = None if new_est is None else self._estimate[ok]
                r = monitor.step_batch(est, self._prev[ok], self._prev_action[ok], x[ok])
                trans[ok] = r.transition_score
                if r.tail_score is not None:
                    tail[ok] = r.tail_score
                if r.observer_score is not None:
                    observer[ok], new_est[ok] = r.observer_score, r.estimate
                if r.innovation is not None:
                    with np.errstate(invalid="ignore"):
                        white[ok] = whiteness(r.innovation, self._innov[ok])
                    new_innov[ok] = np.concatenate([r.innovation[:, None],
                                                    self._innov[ok][:, :-1]], axis=1)  # fmt: skip
            bad = has_prev & ~ok  # a non-finite observation: NaN scores, the estimate restarts
            trans[bad] = tail[bad] = np.nan
            if monitor.observer_gain is not None:
                observer[bad] = np.nan
            if new_est is not None:
                self._estimate = new_est
            if new_innov is not None:
                self._innov = new_innov
        if self._frames and has_prev.any():
            with np.errstate(over="ignore", invalid="ignore"):
                diff = x[has_prev] - self._prev[has_prev]
            change[has_prev] = frame_change(diff)
        scored_t = has_prev & (monitor is not None)
        scored_o = scored_t & (monitor is not None and monitor.observer_gain is not None)
        scored_l = scored_t & (monitor is not None and monitor.has_tail)
        scored_w = scored_t[:, None] & np.isfinite(white)  # a lag without one is missing
        scored_c = (scored_t | (has_prev & self._frames))[:, None] & np.isfinite(change)
        alarm = alarm_new = None
        if self._alarm is not None:
            a = self._alarm
            cols = {"energy": (b.energy, np.ones(self.n, bool)),
                    "transition": (trans, scored_t), "observer": (observer, scored_o),
                    "tail": (tail, scored_l),
                    **{n: (white[:, i], scored_w[:, i]) for i, n in enumerate(WHITENESS_SCORES)},
                    **{n: (change[:, i], scored_c[:, i])
                       for i, n in enumerate(CHANGE_SCORES)}}  # fmt: skip
            scores = np.stack([cols[p][0] for p in a.scores], axis=1)
            present = np.stack([cols[p][1] for p in a.scores], axis=1)
            new = cusum_step(self._cusum, scores, a.mu, a.sigma, a.k, a.max_z, a.leak)
            self._cusum = np.where(present, new, self._cusum)
            was = self._fired
            self._fired = was | (self._cusum > a.h).any(axis=1)
            alarm, alarm_new = self._fired.copy(), self._fired & ~was
        want = b.requested_action.copy() if requested is None else np.asarray(requested, np.int64)
        executed = want.copy()
        fallback_used = np.zeros(self.n, bool)
        ood = ~b.in_distribution
        rows = np.flatnonzero(ood)
        if self.on_ood == "fallback":
            executed[rows] = self._fallbacks(x, rows)
            fallback_used[rows] = True
        elif self.on_ood == "noop":
            executed[rows] = self.noop_action
        elif self.on_ood == "abstain":
            executed[rows] = -1
        else:  # report: where the model could not act, the fallback
            missing = np.flatnonzero(executed < 0)
            executed[missing] = self._fallbacks(x, missing)
            fallback_used[missing] = True
        if alarm is not None and self.on_alarm != "report":
            rows = np.flatnonzero(alarm)
            executed[rows] = self._fallbacks(x, rows) if self.on_alarm == "fallback" else -1
            fallback_used[rows] = self.on_alarm == "fallback"
        fallback_used &= executed >= 0
        if self.metrics is not None:
            self.metrics.observe(b.reason, b.energy, fallback_used)
            new = np.zeros(self.n, bool) if alarm_new is None else alarm_new
            for i in np.flatnonzero(scored_t | new):
                self.metrics.observe_transition(
                    None if not scored_t[i] else float(trans[i]),
                    bool(new[i]),
                    observer=None if not scored_o[i] else float(observer[i]),
                )
        keep = (executed >= 0) & ~np.isin(b.reason, _UNREADABLE)
        self._prev = np.where(keep[:, None], x, np.nan).astype(np.float32)
        self._prev_action = np.where(keep, executed, -1)
        if monitor is not None:
            self._estimate[~keep] = np.nan
            self._innov[~keep] = np.nan
            self._diff[~keep] = np.nan
        return BatchStepRecord(
            b.energy, b.threshold, b.in_distribution, b.reason, want, executed, fallback_used,
            np.where(scored_t, trans, np.nan), np.where(scored_o, observer, np.nan), alarm,
            alarm_new, np.where(scored_w, white, np.nan), np.where(scored_c, change, np.nan),
            np.where(scored_l, tail, np.nan),
        )  # fmt: skip

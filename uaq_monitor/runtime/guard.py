"""The Guard: the policy's action plus its OOD score, with a fallback when the state is OOD.

onnxruntime + numpy only. Score direction: higher = in-distribution; a state is accepted when
``score >= threshold``. Decision reasons:

* ``in_distribution``: score at or above the threshold; the policy's action is returned;
* ``below_threshold``: score below the threshold (OOD);
* ``non_finite_observation``: NaN or infinity in the observation; the model is not run;
* ``float32_overflow``: a finite number beyond float32's range (the model's input type), which
  would reach the model as infinity; the model is not run;
* ``out_of_bounds``: a component outside the calibration's observation bounds
  (:func:`~uaq_monitor.runtime.calibration.observation_bounds`: the ID range widened by one
  range on each side), whatever its score; the model is run, for the requested action and
  the score, but the state is OOD;
* ``non_finite_output``: the model returned NaN or infinity;
* ``inference_error``: onnxruntime raised.

Every reason but the first is an OOD decision: the fallback is taken (``on_ood="fallback"``) or
the action is None (``on_ood="abstain"``), and the reason is counted. With ``strict=True`` the
last two raise instead. A wrong shape raises :class:`ObservationError`: that is a bug in the
caller, not a state of the world.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import threading
import weakref
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import numpy as np

from uaq_monitor.artifact import ModelArtifact, load_artifact
from uaq_monitor.errors import CalibrationError, ConfigError, UAQError
from uaq_monitor.runtime.alarm import ShiftAlarm
from uaq_monitor.runtime.calibration import Calibration, accepts
from uaq_monitor.runtime.scoring import check_observations
from uaq_monitor.runtime.transition import TransitionMonitor, TransitionTrack

REASONS = (
    "in_distribution",
    "below_threshold",
    "non_finite_observation",
    "non_finite_output",
    "inference_error",
    "float32_overflow",
    "out_of_bounds",
)
ON_OOD = ("fallback", "abstain")
_CODE = {r: i for i, r in enumerate(REASONS)}
_REASON_ARRAY = np.array(REASONS)
_BELOW = np.int8(_CODE["below_threshold"])
#: what ``Guard.counts`` reports: the decisions by reason, and fallback-policy failures
COUNTED = (*REASONS, "fallback_error")


class _Lane:
    """What one thread keeps of a Guard: its single-observation binding and its counts.
    Only that thread writes them, so a decision is counted without a lock (the keys are
    fixed: a reader summing the lanes never sees a dict change size). ``thread``: a weak
    reference to its thread (None: the lane of counts from before, which no thread owns)."""

    __slots__ = ("binding", "counts", "thread")

    def __init__(self, counts: dict[str, int] | None = None, thread=None) -> None:
        self.binding: OneBinding | bool | None = None  # None: not made yet; False: unbindable
        self.counts = dict.fromkeys(COUNTED, 0)
        self.counts.update(counts or {})
        self.thread = None if thread is None else weakref.ref(thread)

    @property
    def ended(self) -> bool:
        """Nothing writes the lane any more: its thread ended, or it has none."""
        if self.thread is None:
            return True
        t = self.thread()
        return t is None or not t.is_alive()


class Decision(NamedTuple):
    """One guarded decision (a NamedTuple: cheap to build on the per-step path).

    ``energy`` is the model's OOD score (the energy ``logsumexp_a Q``; for the ensemble
    baseline its ``-Var`` score; for an imported actor-critic model V(s) or the negative
    entropy, whichever the guard thresholds), higher = in-distribution; NaN where the model
    was not run.
    """

    action: int | None
    requested_action: int | None
    energy: float
    threshold: float
    in_distribution: bool
    fallback_used: bool
    reason: str


@dataclass(frozen=True)
class BatchDecision:
    """Decisions for a batch of B observations, as arrays. ``action`` is -1 where abstaining,
    ``requested_action`` -1 where the model was not (or could not be) run."""

    action: np.ndarray  #: int64 [B]
    requested_action: np.ndarray  #: int64 [B]
    energy: np.ndarray  #: float64 [B], NaN where unavailable
    threshold: float
    in_distribution: np.ndarray  #: bool [B]
    fallback_used: np.ndarray  #: bool [B]
    #: int8 [B]: each row's reason as its index in ``REASONS`` (``reason`` spells it)
    code: np.ndarray
    #: float32 [B, A] with ``q_values=True`` (an actor-critic model's logits), NaN rows where
    #: the model was not run; else None
    q_values: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.action)

    @functools.cached_property
    def reason(self) -> np.ndarray:
        """str [B]: each row's reason (spelled on first use: on a large batch the strings
        cost more than the decisions' arithmetic)."""
        return _REASON_ARRAY[self.code]

    def __getitem__(self, i: int) -> Decision:
        a, r = int(self.action[i]), int(self.requested_action[i])
        return Decision(
            action=None if a < 0 else a,
            requested_action=None if r < 0 else r,
            energy=float(self.energy[i]),
            threshold=self.threshold,
            in_distribution=bool(self.in_distribution[i]),
            fallback_used=bool(self.fallback_used[i]),
            reason=str(self.reason[i]),
        )


def _rows_any(mask: np.ndarray) -> np.ndarray:
    """``mask.reshape(B, -1).any(axis=1)``; for short rows as a matrix-vector product, which
    costs a fifth of numpy's row-wise reduction on [4096, 4] (counts stay exact in float32
    far beyond 64 per row)."""
    rows = mask.reshape(len(mask), math.prod(mask.shape[1:]))  # -1 fails on zero rows
    if rows.shape[1] > 64:
        return rows.any(axis=1)
    return (rows.astype(np.float32) @ np.ones(rows.shape[1], np.float32)) > 0


def _finite_rows(x: np.ndarray) -> np.ndarray:
    """bool [B]: which rows of a batch are finite; the whole-array check first, the row-wise
    one (which costs more) only when something is not."""
    finite = np.isfinite(x)
    return np.ones(len(x), bool) if finite.all() else ~_rows_any(~finite)


def _all_finite(x: np.ndarray) -> bool:
    """True iff every element is finite. A dot product is NaN or inf whenever an element is,
    and costs a fraction of ``np.isfinite(x).all()`` on small arrays; only when it overflows
    (or an element is not finite) is the exact check needed."""
    flat = x.reshape(-1)
    return math.isfinite(flat.dot(flat)) or bool(np.isfinite(flat).all())


class Guard:
    """Runs a model artifact and applies a calibrated threshold. Thread-safe."""

    def __init__(
        self,
        artifact: ModelArtifact,
        threshold: float,
        *,
        calibration: Calibration | None = None,
        on_ood: str = "fallback",
        fallback_action: int | None = None,
        fallback_policy: Callable[[np.ndarray], int] | None = None,
        strict: bool = False,
    ) -> None:
        if on_ood not in ON_OOD:
            raise ConfigError(f"on_ood must be one of {ON_OOD}, got {on_ood!r}")
        if not np.isfinite(threshold):
            raise ConfigError(f"threshold must be finite, got {threshold!r}")
        n_actions = artifact.n_actions
        if fallback_action is not None and not 0 <= int(fallback_action) < n_actions:
            raise ConfigError(
                f"fallback_action must be in 0..{n_actions - 1}, got {fallback_action!r}"
            )
        if on_ood == "fallback" and fallback_action is None and fallback_policy is None:
            raise ConfigError(
                "on_ood='fallback' needs fallback_action or fallback_policy; "
                "or use on_ood='abstain'"
            )
        self.artifact = artifact
        self.threshold = float(threshold)
        self.calibration = calibration
        self.on_ood = on_ood
        self.fallback_action = None if fallback_action is None else int(fallback_action)
        self.fallback_policy = fallback_policy
        self.strict = strict
        self._obs_shape = artifact.obs_shape
        self._outputs = ["action", artifact.score_output]
        self._run = artifact.session.run
        self._local = threading.local()  # per thread: its _Lane
        self._lock = threading.Lock()  # guards the list of lanes, not the counting
        self._lanes: list[_Lane] = []
        self._low, self._high = _bounds(calibration, self._obs_shape)
        #: finite bounds: "inside the bounds" also means "finite" (NaN compares False), so
        #: one check does both on the common path
        self._finite_bounds = self._low is not None and bool(
            np.isfinite(self._low).all() and np.isfinite(self._high).all()
        )
        # small observations: the bounds as Python floats (a loop beats three numpy calls)
        small = self._finite_bounds and len(self._obs_shape) == 1 and self._obs_shape[0] <= 16
        self._bounds_py = ((tuple(np.broadcast_to(self._low, self._obs_shape).tolist()),
                            tuple(np.broadcast_to(self._high, self._obs_shape).tolist()))
                           if small else None)  # fmt: skip
        #: the dynamics model of the calibration's shift alarm (None: energy only, or none)
        self.transition: TransitionMonitor | None = None

    @classmethod
    def load(
        cls,
        model: str | Path,
        calibration: str | Path | Calibration | None = None,
        *,
        on_ood: str = "fallback",
        fallback_action: int | None = None,
        fallback_policy: Callable[[np.ndarray], int] | None = None,
        threshold: float | None = None,
        strict: bool = False,
        intra_op_threads: int = 1,
        spinning: bool = False,
        score: str | None = None,
        name: str | None = None,
    ) -> Guard:
        """Load ``model`` (a path or a bundled name); on an OOD state the Guard takes the
        fallback (``on_ood='fallback'``, the default; ``uaq serve`` abstains by default) or
        abstains. ``name`` overrides the model's name (``artifact.resolve_model``).

        A bundled model comes with its calibration, used when neither is given. An explicit
        ``threshold`` overrides the calibration's. ``score`` picks the output to threshold
        among the model's ``score_outputs``; by default the calibration's, else the model's.
        """
        options = {"intra_op_threads": intra_op_threads, "spinning": spinning}
        artifact = load_artifact(model, score=score, name=name, **options)
        if calibration is None and threshold is None:
            default = artifact.path.parent / "calibration.json"
            if artifact.path.name == "model.onnx" and default.is_file():
                calibration = default
        cal = None
        cal_dir = Path.cwd()
        if calibration is not None:
            if isinstance(calibration, Calibration):
                cal = calibration
            else:
                cal, cal_dir = Calibration.load(calibration), Path(calibration).parent
            cal.check_model(artifact.sha256, artifact.name)
            if (
                score is None
                and cal.score_output != artifact.score_output
                and cal.score_output in artifact.score_outputs
            ):
                # the same session, thresholding another of its outputs: no second load
                artifact = dataclasses.replace(
                    artifact,
                    score_output=cal.score_output,
                    options={**artifact.options, "score": cal.score_output},
                )
            if cal.score_output != artifact.score_output:
                raise CalibrationError(
                    f"calibration thresholds {cal.score_output!r}, the model scores with "
                    f"{artifact.score_output!r}"
                )
        if threshold is None:
            if cal is None:
                raise CalibrationError(
                    f"no threshold for {artifact.name}: calibrate it first, e.g. "
                    f"`uaq calibrate {artifact.path} --env {artifact.metadata['env_id']} "
                    f"-o calibration.json`, then pass calibration='calibration.json' "
                    "(on the command line: --calibration calibration.json), or an explicit "
                    "threshold="
                )
            threshold = cal.threshold
        guard = cls(
            artifact,
            float(threshold),
            calibration=cal,
            on_ood=on_ood,
            fallback_action=fallback_action,
            fallback_policy=fallback_policy,
            strict=strict,
        )
        tm = (cal.alarm or {}).get("transition_model") if cal is not None else None
        if tm:
            guard.transition = _load_transition(cal_dir / tm["file"], tm["sha256"])
        return guard

    @property
    def has_fallback(self) -> bool:
        """Whether an OOD decision has something to execute: a fallback action or policy."""
        return self.fallback_action is not None or self.fallback_policy is not None

    def __getstate__(self) -> dict:
        state = dict(self.__dict__)
        del state["_lock"], state["_run"], state["_local"], state["_lanes"]
        state["_counted"] = self.counts
        return state

    def __setstate__(self, state: dict) -> None:
        counted = state.pop("_counted")
        self.__dict__.update(state)
        self._lock = threading.Lock()
        self._run = self.artifact.session.run
        self._local = threading.local()
        self._lanes = [_Lane(counted)]  # what was counted before, in no thread's lane

    def _lane(self) -> _Lane:
        """This thread's lane, made on its first decision; the lanes of threads that ended
        are folded into one then (their counts kept, their bindings let go), so that a
        program starting a thread per task does not grow the list."""
        try:
            return self._local.lane
        except AttributeError:
            lane = self._local.lane = _Lane(thread=threading.current_thread())
            with self._lock:
                ended = [ln.ended for ln in self._lanes]  # once: a thread may end meanwhile
                if sum(ended) > 1:
                    gone = [ln for ln, e in zip(self._lanes, ended, strict=True) if e]
                    kept = _Lane({r: sum(ln.counts[r] for ln in gone) for r in COUNTED})
                    self._lanes = [kept, *(ln for ln, e in zip(self._lanes, ended,
                                                               strict=True) if not e)]  # fmt: skip
                self._lanes.append(lane)
            return lane

    def _run_one(self, x: np.ndarray, lane: _Lane) -> tuple[int, float]:
        """The model on one observation: (action, score), through the lane's
        :class:`OneBinding` (no output allocated per call), or ``session.run`` where the
        outputs cannot be bound."""
        one = lane.binding
        if one is None:
            one = lane.binding = OneBinding.for_session(
                self.artifact.session, self._outputs, self._obs_shape
            )
        if one is False:
            action, score = self._run(self._outputs, {"obs": x[None]})
            return action.item(0), score.item(0)
        return one.run(x)

    # --- observations -------------------------------------------------------------------

    def _check(self, obs, batched: bool) -> np.ndarray:
        return check_observations(obs, self._obs_shape, batched=batched)

    # --- decisions ----------------------------------------------------------------------

    def _non_finite_reason(self, obs) -> str:
        """Why a float32 observation (or row) is not finite: its own NaN / infinity, or a
        finite number that overflowed float32."""
        with np.errstate(over="ignore", invalid="ignore"):
            finite64 = np.isfinite(np.asarray(obs, dtype=np.float64)).all()
        return "float32_overflow" if finite64 else "non_finite_observation"

    def out_of_bounds(self, x: np.ndarray) -> np.ndarray | bool:
        """Whether ``x`` (one observation, or a batch [B, *obs_shape] -> bool [B]) has a
        component outside the calibration's bounds; False without bounds."""
        if self._low is None:
            return False if x.ndim == len(self._obs_shape) else np.zeros(len(x), bool)
        out = (x < self._low) | (x > self._high)
        if x.ndim == len(self._obs_shape):
            return bool(out.any())
        return _rows_any(out)

    def _inside(self, x: np.ndarray) -> bool | None:
        """For one small observation with finite bounds: whether every component lies within
        them (so it is also finite); None where that check does not apply (decide then checks
        finiteness and bounds in two steps)."""
        if self._bounds_py is None:
            return None
        # a loop, not all(generator): this runs on every decision and the generator costs
        for v, lo, hi in zip(x.tolist(), *self._bounds_py):  # noqa: B905, SIM110
            if not lo <= v <= hi:  # False for NaN
                return False
        return True

    def decide(self, obs) -> Decision:
        """Decide for one observation of shape ``obs_shape``."""
        x = self._check(obs, batched=False)
        lane = self._lane()
        inside = self._inside(x)
        finite = inside or (_all_finite(x) if inside is None else bool(np.isfinite(x).all()))
        if not finite:
            return self._ood(x, None, float("nan"), self._non_finite_reason(obs), lane)
        try:
            a, e = self._run_one(x, lane)
        except Exception as exc:
            if self.strict:
                raise UAQError(f"inference failed: {exc}") from exc
            return self._ood(x, None, float("nan"), "inference_error", lane)
        if not math.isfinite(e):
            if self.strict:
                raise UAQError(f"model returned a non-finite score {e!r}")
            return self._ood(x, a, e, "non_finite_output", lane)
        if inside is False or (inside is None and self._low is not None and self.out_of_bounds(x)):
            return self._ood(x, a, e, "out_of_bounds", lane)
        if accepts(e, self.threshold):
            lane.counts["in_distribution"] += 1
            return Decision(a, a, e, self.threshold, True, False, "in_distribution")
        return self._ood(x, a, e, "below_threshold", lane)

    def _ood(self, x: np.ndarray, requested: int | None, e: float, reason: str,
             lane: _Lane) -> Decision:  # fmt: skip
        lane.counts[reason] += 1
        action = self._fallback(x) if self.on_ood == "fallback" else None
        return Decision(action, requested, e, self.threshold, False, action is not None, reason)

    def fallback(self, obs) -> int | None:
        """The fallback action for ``obs`` (None = abstain), as taken on an OOD decision."""
        return self._fallback(self._check(obs, batched=False))

    def _fallback(self, x: np.ndarray) -> int | None:
        """The fallback action for ``x``: ``fallback_policy(x)``, else ``fallback_action``.

        A fallback policy that raises, or returns something that is not a valid action, is
        counted as ``fallback_error`` and replaced by ``fallback_action`` (None = abstain);
        with ``strict=True`` it raises.
        """
        if self.fallback_policy is None:
            return self.fallback_action
        try:
            a = int(self.fallback_policy(x))
            if not 0 <= a < self.artifact.n_actions:
                raise ValueError(
                    f"fallback policy returned {a}, not in 0..{self.artifact.n_actions - 1}"
                )
            return a
        except Exception as exc:
            if self.strict:
                raise UAQError(f"fallback policy failed: {exc}") from exc
            self._lane().counts["fallback_error"] += 1
            return self.fallback_action

    def score(self, obs) -> np.ndarray:
        """The score (energy) of each observation of a batch [B, *obs_shape], float64,
        higher = in-distribution; NaN where the observation is not finite or the model
        fails. Scores only: no decision is counted and no fallback runs (``/v1/score``)."""
        x = self._check(obs, batched=True)
        b = x.shape[0]
        energy = np.full(b, np.nan)
        rows = np.flatnonzero(_finite_rows(x))
        if len(rows):
            try:
                out = self._run(self._outputs, {"obs": x if len(rows) == b else x[rows]})
            except Exception as exc:
                if self.strict:
                    raise UAQError(f"inference failed: {exc}") from exc
            else:
                energy[rows] = out[1]
        return energy

    def _all_ok(self, x: np.ndarray) -> bool:
        """Whether every row of a batch is finite and within the bounds, in whole-array
        reductions (row-wise ones cost more than the model call on small observations);
        False sends the batch through the exact row-by-row checks."""
        if self._low is None:
            return bool(np.isfinite(x).all())
        if not self._finite_bounds:
            return False
        # NaN fails both comparisons
        return bool((x >= self._low).all() and (x <= self._high).all())

    def decide_batch(self, obs, *, q_values: bool = False) -> BatchDecision:
        """Decide for a batch [B, *obs_shape] in one model call (B may be 0); with
        ``q_values=True`` the same call also returns the Q-values."""
        x = self._check(obs, batched=True)
        b = x.shape[0]
        # Reasons as small integer codes (indices into REASONS) until the end: comparing and
        # counting strings costs more than the model call on large batches.
        code = np.zeros(b, np.int8)
        if b == 0 or self._all_ok(x):
            rows, oob = None, None  # every row is run and none is out of bounds
        else:
            finite_obs = _finite_rows(x)
            if not finite_obs.all():
                with np.errstate(over="ignore", invalid="ignore"):
                    finite64 = np.isfinite(np.asarray(obs, np.float64).reshape(b, -1)).all(1)
                code[~finite_obs] = _CODE["non_finite_observation"]
                code[~finite_obs & finite64] = _CODE["float32_overflow"]
            rows = None if finite_obs.all() else np.flatnonzero(finite_obs)
            oob = None if self._low is None else self.out_of_bounds(x if rows is None else x[rows])
        requested = np.full(b, -1, np.int64)
        energy = np.full(b, np.nan)
        q = np.full((b, self.artifact.n_actions), np.nan, np.float32) if q_values else None
        at = slice(None) if rows is None else rows  # the rows run through the model
        if b and (rows is None or rows.size):
            outputs = [*self._outputs, self.artifact.action_values_output] if q_values else None
            try:
                out = self._run(outputs or self._outputs, {"obs": x if rows is None else x[rows]})
            except Exception as exc:
                if self.strict:
                    raise UAQError(f"inference failed: {exc}") from exc
                code[at] = _CODE["inference_error"]
            else:
                requested[at] = out[0]
                energy[at] = out[1]
                if q is not None:
                    q[at] = out[2]
                e = energy[at]  # float64: what accepts() compares
                run_code = np.where(accepts(e, self.threshold), np.int8(0), _BELOW)
                bad = ~np.isfinite(e)
                if bad.any():
                    if self.strict:
                        raise UAQError("model returned non-finite scores")
                    run_code[bad] = _CODE["non_finite_output"]
                if oob is not None:
                    run_code[~bad & oob] = _CODE["out_of_bounds"]
                code[at] = run_code
        n_ood = np.count_nonzero(code)
        in_dist = code == 0
        fallback_used = np.zeros(b, bool)
        # the common batch has every row in distribution: a copy, not a select
        action = requested.copy() if n_ood == 0 else np.where(in_dist, requested, -1)
        if self.on_ood == "fallback" and n_ood:
            ood_rows = np.flatnonzero(~in_dist)
            if self.fallback_policy is None:  # one assignment for the whole batch
                if self.fallback_action is not None:
                    action[ood_rows] = self.fallback_action
                    fallback_used[ood_rows] = True
            else:
                for i in ood_rows:
                    fb = self._fallback(x[i])
                    if fb is not None:
                        action[i], fallback_used[i] = fb, True
        counts = self._lane().counts
        if n_ood == 0:
            counts["in_distribution"] += b
        else:
            per = np.bincount(code, minlength=len(REASONS)).tolist()
            for r, n in zip(REASONS, per, strict=True):
                counts[r] += n
        return BatchDecision(
            action, requested, energy, self.threshold, in_dist, fallback_used, code, q
        )

    # --- the episode-level shift alarm -------------------------------------------------

    def new_alarm(self) -> ShiftAlarm | None:
        """A fresh :class:`~uaq_monitor.runtime.alarm.ShiftAlarm` for one stream (episode,
        robot, client) with the calibration's settings; None when it calibrated none."""
        alarm = self.calibration.alarm if self.calibration is not None else None
        if not alarm:
            return None
        a = ShiftAlarm.from_dict(alarm["settings"])
        if self.transition is None:
            a.transition = None  # its dynamics model is not loaded: the energy part only
        if self.transition is None or self.transition.observer_gain is None:
            a.observer = None
        return a

    def new_track(self) -> TransitionTrack | None:
        """A fresh :class:`~uaq_monitor.runtime.transition.TransitionTrack` (the transition
        scores of one stream, the observer's estimate included); None without a dynamics
        model."""
        return None if self.transition is None else TransitionTrack(self.transition)

    def transition_score(self, obs, action: int, next_obs) -> float | None:
        """The transition score of ``obs --action--> next_obs`` (higher = nominal); None
        without a dynamics model. Shapes are checked like observations."""
        if self.transition is None:
            return None
        x = self._check(obs, batched=False)
        y = self._check(next_obs, batched=False)
        return self.transition.score(x.reshape(-1), int(action), y.reshape(-1))

    def __call__(self, obs) -> int | None:
        """Guarded policy: obs -> action (None when abstaining)."""
        return self.decide(obs).action

    # --- counters -----------------------------------------------------------------------

    @property
    def counts(self) -> dict[str, int]:
        """Decisions so far by reason, and ``fallback_error``: fallback-policy failures (the
        sum over the threads' lanes)."""
        with self._lock:
            lanes = list(self._lanes)
        return {r: sum(lane.counts[r] for lane in lanes) for r in COUNTED}


def _bounds(cal: Calibration | None, shape: tuple[int, ...]):
    """The calibration's observation bounds as float32 arrays that broadcast against one
    observation, or (None, None)."""
    b = None if cal is None else cal.bounds
    if not b:
        return None, None
    low, high = np.asarray(b["low"], np.float64), np.asarray(b["high"], np.float64)
    if low.size > 1:
        n = int(np.prod(shape))
        if low.size != n or high.size != n:
            raise CalibrationError(
                f"the calibration's bounds have {low.size} components, the model observes {n}"
            )
        low, high = low.reshape(shape), high.reshape(shape)
    # float32 like the observations; rounded outwards so that the bounds never shrink
    return (np.nextafter(low.astype(np.float32), np.float32(-np.inf)),
            np.nextafter(high.astype(np.float32), np.float32(np.inf)))  # fmt: skip


def _load_transition(path: Path, sha256: str) -> TransitionMonitor:
    """The calibration's dynamics model, refused if it is not the file it was calibrated with."""
    from uaq_monitor.errors import ArtifactError

    try:
        monitor = TransitionMonitor.load(path)
    except ArtifactError as exc:
        raise CalibrationError(f"the calibration's dynamics model: {exc}") from exc
    if monitor.sha256 != sha256:
        raise CalibrationError(
            f"{path} is not the dynamics model this calibration was made with (sha256 "
            f"{monitor.sha256[:12]}..., expected {sha256[:12]}...); recalibrate"
        )
    return monitor


class OneBinding:
    """One observation through an onnxruntime IOBinding: the input and the two outputs live
    in arrays allocated once, so a call copies the observation in and runs, with no output
    allocated or converted. One per thread (a binding is not shared)."""

    def __init__(self, session, outputs: list[str], obs_shape: tuple[int, ...]) -> None:
        x = np.zeros((1, *obs_shape), np.float32)
        outs = [np.zeros(1, _NP_TYPES[t]) for t in _output_types(session, outputs)]
        self.binding = session.io_binding()
        self.binding.bind_cpu_input("obs", x)
        for name, arr in zip(outputs, outs, strict=True):
            self.binding.bind_output(name, "cpu", 0, arr.dtype, [1], arr.ctypes.data)
        # the bound memory, kept alive here: the input's one row, the two outputs
        self._row = x[0]
        self._action, self._score = outs
        self._go = _binding_runner(session, self.binding)

    @classmethod
    def for_session(cls, session, outputs, obs_shape) -> OneBinding | bool:
        """A binding, or False where the outputs are not one number each of a bindable type."""
        try:
            return cls(session, outputs, obs_shape)
        except (KeyError, ValueError, RuntimeError, AttributeError):
            return False

    def run(self, x: np.ndarray) -> tuple[int, float]:
        self._row[...] = x
        self._go()
        return self._action.item(0), self._score.item(0)


def _binding_runner(session, binding) -> Callable[[], None]:
    """A call that runs ``binding`` on ``session``.

    onnxruntime's ``InferenceSession.run_with_iobinding`` checks, on every call, that the
    binding is the session's and whether WebGPU graph capture is on: about 0.5 us of an 8 us
    run of CartPole's model, which is what separates the guarded decision from a plain
    ``session.run`` (benchmarks/guard_latency.py). A binding made here, on a CPU session,
    passes both by construction, so where the wrapper's own objects exist (``_sess``,
    ``_iobinding``: onnxruntime's since 1.x, not its public API) they are called directly;
    elsewhere the public method. tests/runtime/test_guard_binding.py checks that both give
    the same outputs."""
    inner_session = getattr(session, "_sess", None)
    inner_binding = getattr(binding, "_iobinding", None)
    if inner_binding is None or not hasattr(inner_session, "run_with_iobinding"):
        return functools.partial(session.run_with_iobinding, binding)
    return functools.partial(inner_session.run_with_iobinding, inner_binding, None)


#: onnxruntime's output element types -> numpy dtypes (what the Guard's outputs use).
_NP_TYPES = {"tensor(int64)": np.int64, "tensor(float)": np.float32,
             "tensor(double)": np.float64}  # fmt: skip


def _output_types(session, outputs: list[str]) -> list[str]:
    meta = {o.name: o for o in session.get_outputs()}
    types = []
    for name in outputs:
        o = meta[name]
        if len(o.shape) != 1 or o.type not in _NP_TYPES:  # one number per observation
            raise ValueError(f"{name}: {o.type} {o.shape}")
        types.append(o.type)
    return types

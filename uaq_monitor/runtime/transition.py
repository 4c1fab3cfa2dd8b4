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
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from uaq_monitor.errors import ArtifactError, ObservationError
from uaq_monitor.versioned import parse_versioned

METADATA_KEY = "uaq_monitor_transition"
#: 2 adds the observer (output ``observer_score``, metadata ``observer_gain``).
SCHEMA_VERSION = 2
SCORE_OUTPUT = "transition_score"
OBSERVER_OUTPUT = "observer_score"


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
                               version=(1, SCHEMA_VERSION), error=ArtifactError,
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

    def step_batch(self, estimates, obs, actions, next_obs):
        """One step of B streams: ``(transition_score [B], observer_score [B], estimates'
        [B, d])`` from the observer's estimates [B, d] of ``obs`` (None, or NaN rows: streams
        that start here, estimated by their observation). One graph call of 2B rows; the
        observer's parts are None for a schema 1 model."""
        x, a, y = self._check(obs, actions, next_obs)
        g = self.observer_gain
        if g is None:
            return self.score_batch(x, a, y), None, None
        est = x if estimates is None else np.asarray(estimates, np.float32)
        est = np.where(np.isfinite(est), est, x)
        rows = np.concatenate([x, est + g * (x - est)])
        mean, one, obs_score = self.outputs(["pred_mean", SCORE_OUTPUT, OBSERVER_OUTPUT], rows,
                                            np.r_[a, a], np.concatenate([y, y]))  # fmt: skip
        b = len(x)
        return one[:b].astype(np.float64), obs_score[b:].astype(np.float64), mean[b:]

    def step_one(self, estimate, obs, action: int, next_obs):
        """One stream's transition ``obs --action--> next_obs``: ``(transition_score,
        observer_score, estimate')`` from the observer's ``estimate`` of ``obs`` (None: the
        stream starts here). A non-finite observation gives NaN scores and no estimate (the
        observer restarts at the next finite one); the observer's parts are None for a
        schema 1 model."""
        x = np.asarray(obs, np.float32).reshape(1, -1)
        y = np.asarray(next_obs, np.float32).reshape(1, -1)
        observer = self.observer_gain is not None
        if not (np.isfinite(x).all() and np.isfinite(y).all()):
            return float("nan"), (float("nan") if observer else None), None
        est = None if estimate is None else np.asarray(estimate, np.float32).reshape(1, -1)
        one, obs_score, new = self.step_batch(est, x, [int(action)], y)
        return (float(one[0]), None if obs_score is None else float(obs_score[0]),
                None if new is None else new[0])  # fmt: skip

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
        one, obs_score, self.estimate = self.monitor.step_one(self.estimate, obs, action,
                                                              next_obs)  # fmt: skip
        return one, obs_score

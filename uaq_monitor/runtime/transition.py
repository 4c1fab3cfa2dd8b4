"""The transition monitor at run time (onnxruntime + numpy): how unlike the nominal
transitions is ``obs --action--> next_obs``? The model is written by
:mod:`uaq_monitor.train.dynamics`; its score is higher for nominal transitions."""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from uaq_monitor.errors import ArtifactError, ObservationError
from uaq_monitor.versioned import parse_versioned

METADATA_KEY = "uaq_monitor_transition"
SCHEMA_VERSION = 1
SCORE_OUTPUT = "transition_score"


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
                               version=SCHEMA_VERSION, error=ArtifactError,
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

    def score_batch(self, obs, actions, next_obs) -> np.ndarray:
        """Transition scores float64 [B] (higher = nominal) of B transitions."""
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
        out = self.session.run([SCORE_OUTPUT], {"obs": x, "action": a, "next_obs": y})[0]
        return out.astype(np.float64)

    def score(self, obs, action: int, next_obs) -> float:
        """The score of one transition (NaN for non-finite observations)."""
        x = np.asarray(obs, np.float32).reshape(1, -1)
        y = np.asarray(next_obs, np.float32).reshape(1, -1)
        if not (np.isfinite(x).all() and np.isfinite(y).all()):
            return float("nan")
        return float(self.score_batch(x, [int(action)], y)[0])

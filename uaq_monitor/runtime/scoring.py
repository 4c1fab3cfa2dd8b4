"""Batch scoring and a greedy policy on a model artifact (onnxruntime + numpy)."""

from __future__ import annotations

import numpy as np

from uaq_monitor.artifact import ModelArtifact
from uaq_monitor.errors import ObservationError


def as_batch(artifact: ModelArtifact, states) -> np.ndarray:
    x = np.asarray(states, dtype=np.float32)
    if x.ndim != len(artifact.obs_shape) + 1 or x.shape[1:] != artifact.obs_shape:
        raise ObservationError(
            f"expected states of shape [n, {', '.join(map(str, artifact.obs_shape))}], "
            f"got {list(x.shape)}"
        )
    return x


def score_states(artifact: ModelArtifact, states, batch_size: int = 4096) -> np.ndarray:
    """The model's OOD score of each state, float64 [n]; higher = in-distribution."""
    x = as_batch(artifact, states)
    out = [
        artifact.session.run([artifact.score_output], {"obs": x[i : i + batch_size]})[0]
        for i in range(0, len(x), batch_size)
    ]
    return np.concatenate(out).astype(np.float64) if out else np.empty(0)


def greedy_policy(artifact: ModelArtifact):
    """obs [B, *obs_shape] -> the model's greedy actions [B]."""

    def act(obs: np.ndarray) -> np.ndarray:
        return artifact.session.run(["action"], {"obs": as_batch(artifact, obs)})[0]

    return act

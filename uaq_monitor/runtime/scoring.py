"""Batch scoring and a greedy policy on a model artifact (onnxruntime + numpy)."""

from __future__ import annotations

import numpy as np

from uaq_monitor.artifact import ModelArtifact
from uaq_monitor.errors import ObservationError


def check_observations(obs, shape: tuple[int, ...], *, batched: bool) -> np.ndarray:
    """``obs`` as float32 of shape ``shape`` (one observation) or ``[B, *shape]``
    (``batched``); the one shape check of the runtime. Raises :class:`ObservationError`
    naming the expected and the received shape."""
    try:
        if isinstance(obs, np.ndarray) and obs.dtype == np.float32:
            x = obs  # the common case: no cast, and no errstate to pay for
        else:
            with np.errstate(over="ignore"):  # beyond float32 -> inf: the Guard says which
                x = np.asarray(obs, dtype=np.float32)
    except (TypeError, ValueError) as exc:
        raise ObservationError(f"observation is not numeric: {exc}") from exc
    if batched:
        if x.ndim != len(shape) + 1 or x.shape[1:] != shape:
            raise ObservationError(
                f"expected a batch of shape [B, {', '.join(map(str, shape))}], got {list(x.shape)}"
            )
    elif x.shape != shape:
        raise ObservationError(f"expected observation shape {list(shape)}, got {list(x.shape)}")
    return x


def as_batch(artifact: ModelArtifact, states) -> np.ndarray:
    """States [n, *obs_shape] as float32 for ``artifact``."""
    return check_observations(states, artifact.obs_shape, batched=True)


#: :func:`score_states`' batches hold at most 4096 states and at most this many numbers: on
#: frames (28,224 numbers a Pong stack) 594 a batch, and onnxruntime's buffers for a batch of
#: 4096 frame stacks held 1.9 GB.
BATCH_NUMBERS = 2**24


def score_states(artifact: ModelArtifact, states, batch_size: int | None = None) -> np.ndarray:
    """The model's OOD score of each state, float64 [n]; higher = in-distribution. The states
    are cast to float32 a batch at a time (26,000 Pong frame stacks are 0.7 GB as uint8 and
    2.9 GB as float32); ``batch_size`` None: :data:`BATCH_NUMBERS`' rule."""
    if batch_size is None:
        batch_size = max(1, min(4096, BATCH_NUMBERS // int(np.prod(artifact.obs_shape))))
    x = np.asarray(states)
    if x.ndim == 0 or len(x) <= batch_size:
        batches = [as_batch(artifact, x)]
    else:
        batches = (as_batch(artifact, x[i : i + batch_size]) for i in range(0, len(x), batch_size))
    out = [artifact.session.run([artifact.score_output], {"obs": b})[0] for b in batches if len(b)]
    return np.concatenate(out).astype(np.float64) if out else np.empty(0)


def greedy_policy(artifact: ModelArtifact):
    """obs [B, *obs_shape] -> the model's greedy actions [B]."""

    def act(obs: np.ndarray) -> np.ndarray:
        return artifact.session.run(["action"], {"obs": as_batch(artifact, obs)})[0]

    return act

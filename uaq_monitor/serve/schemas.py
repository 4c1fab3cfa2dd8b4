"""Request and response bodies. Observations are validated by hand (``to_array``) so that every
malformed one gets a 422 that names what was expected, and null / NaN / Infinity components
reach the Guard (a ``non_finite_observation`` decision) instead of failing validation."""

from __future__ import annotations

import json
import math
from typing import Any, NamedTuple

import numpy as np
from pydantic import BaseModel, Field

from uaq_monitor.errors import ObservationError


def _flatten(value: Any, depth: int, out: list[float]) -> tuple[int, ...]:
    if depth == 0:
        if value is None:
            out.append(math.nan)
            return ()
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ObservationError(f"components must be numbers or null, got {value!r:.40}")
        try:
            out.append(float(value))
        except OverflowError:  # an int beyond float64
            out.append(math.inf if value > 0 else -math.inf)
        return ()
    if not isinstance(value, list):
        raise ObservationError(f"expected a nested list of depth {depth}, got {value!r:.40}")
    shapes = {_flatten(v, depth - 1, out) for v in value}
    if len(shapes) > 1:
        raise ObservationError("ragged observation: sub-lists differ in length")
    return (len(value), *(shapes.pop() if shapes else ()))


_NUMBER = frozenset({float, int})


def _to_array_fast(value: Any, shape: tuple[int, ...], batched: bool) -> np.ndarray | None:
    """The common case in C: a nested list of the right shape holding only numbers.
    None where anything else (null, strings, bools, ragged lists, huge ints) is present."""
    if not isinstance(value, list):
        return None
    try:
        obj = np.array(value, dtype=object)
    except (ValueError, TypeError, RecursionError):
        return None
    if obj.ndim != len(shape) + int(batched) or obj.shape[int(batched) :] != shape:
        return None
    if not _NUMBER.issuperset(map(type, obj.reshape(-1))):
        return None
    try:
        with np.errstate(over="ignore"):  # beyond float32 -> inf, as on the exact path
            return obj.astype(np.float32)
    except OverflowError:  # an int beyond float64
        return None


def to_array(value: Any, shape: tuple[int, ...], batched: bool) -> np.ndarray:
    """JSON value -> float32 array [*shape] or [B, *shape]; null -> NaN; numbers beyond
    float32's range -> +-inf (a ``non_finite_observation`` decision, like NaN)."""
    fast = _to_array_fast(value, shape, batched)
    return fast if fast is not None else _to_array_exact(value, shape, batched)


def _to_array_exact(value: Any, shape: tuple[int, ...], batched: bool) -> np.ndarray:
    """Element by element: any JSON value, and the error that names what is wrong."""
    out: list[float] = []
    depth = len(shape) + int(batched)
    got = _flatten(value, depth, out)
    want = shape if not batched else (got[0] if got else 0, *shape)
    if batched and got and got[0] == 0:
        return np.zeros((0, *shape), np.float32)
    if got != want:
        what = "observations" if batched else "observation"
        raise ObservationError(
            f"{what} must have shape {list(want if not batched else ['B', *shape])}, "
            f"got {list(got)}"
        )
    with np.errstate(over="ignore"):
        return np.asarray(out, dtype=np.float32).reshape(want)


ACT_FIELDS = frozenset({"observation", "observations"})
#: /v1/act only: the transition into the observation, for the transition score.
PREVIOUS = "previous"
PREVIOUS_KEYS = frozenset({"observation", "action", "estimate"})


class Previous(NamedTuple):
    """The previous observation and the action executed on it (``"previous"`` in /v1/act),
    and the observer's estimate the previous answer returned (None: the stream starts)."""

    observation: Any
    action: int
    estimate: Any = None


def parse_act(raw: bytes, allow_previous: bool = False) -> tuple[Any, bool, Previous | None]:
    """The body of /v1/act and /v1/score (``act_request_schema``) -> (observation(s), batched,
    previous transition or None). ``previous`` is accepted by /v1/act, with one observation.

    By hand: pydantic's validation of this small body costs more than the model call.
    """
    try:
        obj = json.loads(raw)
    except (ValueError, RecursionError) as exc:  # JSONDecodeError, UnicodeDecodeError
        raise ObservationError(f"malformed JSON: {exc}") from exc
    if not isinstance(obj, dict):
        raise ObservationError('body must be a JSON object: {"observation": [...]}')
    fields = ACT_FIELDS | {PREVIOUS} if allow_previous else ACT_FIELDS
    if not fields.issuperset(obj):
        extra = sorted(set(obj) - fields)
        raise ObservationError(
            f"unknown field(s) {extra}; give exactly one of 'observation' or 'observations'"
        )
    one, many = obj.get("observation"), obj.get("observations")
    if (one is None) == (many is None):
        raise ObservationError("give exactly one of 'observation' or 'observations'")
    prev = obj.get(PREVIOUS)
    if prev is None:
        return (one, False, None) if many is None else (many, True, None)
    if many is not None:
        raise ObservationError("'previous' goes with one 'observation', not a batch")
    if not isinstance(prev, dict) or not {"observation", "action"} <= set(prev) <= PREVIOUS_KEYS:
        raise ObservationError(
            '\'previous\' must be {"observation": [...], "action": int} and optionally '
            '"estimate": [...]: the observation before this one, the action executed on it '
            "and the estimate the previous answer returned"
        )
    action = prev["action"]
    if not isinstance(action, int) or isinstance(action, bool):
        raise ObservationError(f"'previous.action' must be an integer, got {action!r}")
    return one, False, Previous(prev["observation"], action, prev.get("estimate"))


def act_request_schema(
    obs_shape: tuple[int, ...], max_batch: int, *, n_actions: int | None = None
) -> dict:
    """The JSON schema of a /v1/act or /v1/score body for one model: what ``parse_act`` and
    ``to_array`` accept, so that a body the schema admits is answered. ``n_actions`` (/v1/act
    with a dynamics model in the calibration) adds the optional ``previous`` transition."""
    obs: dict[str, Any] = {"type": ["number", "null"]}
    for d in reversed(obs_shape):
        obs = {"type": "array", "items": obs, "minItems": d, "maxItems": d}
    one: dict[str, Any] = {
        "observation": {
            **obs,
            "description": "one observation; null components = missing (a non-finite decision)",
        }
    }
    if n_actions is not None:
        one["previous"] = {
            "type": "object",
            "additionalProperties": False,
            "required": ["observation", "action"],
            "properties": {
                "observation": obs,
                "action": {"type": "integer", "minimum": 0, "maximum": n_actions - 1},
                "estimate": {**obs, "description": "the 'estimate' of the previous answer "
                             "(absent: the stream starts at 'observation')"},
            },
            "description": "the observation before this one and the action executed on it; "
            "the decision then carries the transition and observer scores (needs a dynamics "
            "model)",
        }  # fmt: skip
    many = {"observations": {"type": "array", "items": obs, "maxItems": max_batch,
                             "description": "a batch of observations"}}  # fmt: skip
    return {
        "oneOf": [
            {"type": "object", "additionalProperties": False, "required": ["observation"],
             "properties": one},
            {"type": "object", "additionalProperties": False, "required": ["observations"],
             "properties": many},
        ]
    }  # fmt: skip


class ModelRef(BaseModel):
    name: str
    version: str | None
    sha256: str


class DecisionOut(BaseModel):
    action: int | None = Field(description="the action to execute (null = abstain)")
    requested_action: int | None = Field(description="the policy's own greedy action")
    energy: float | None = Field(description="OOD score, higher = in-distribution")
    in_distribution: bool
    fallback_used: bool
    reason: str
    transition_score: float | None = Field(
        None, description="with 'previous': the transition score, higher = nominal dynamics"
    )
    observer_score: float | None = Field(
        None, description="with 'previous': the observer score, higher = nominal dynamics"
    )
    estimate: list[float] | None = Field(
        None, description="with 'previous': the observer's estimate of this observation; send "
        "it back as 'previous.estimate' with the next one",
    )  # fmt: skip


class ActResponse(BaseModel):
    decisions: list[DecisionOut]
    threshold: float
    model: ModelRef


class ScoreResponse(BaseModel):
    energies: list[float | None]
    threshold: float
    model: ModelRef


class Problem(BaseModel):
    detail: str


# --- Open Inference Protocol (KServe V2) subset (validated by hand in serve/v2.py) -------


class ErrorBody(BaseModel):
    """The protocol's error response."""

    error: str


class InferTensor(BaseModel):
    name: str
    shape: list[int]
    datatype: str
    parameters: dict[str, Any] | None = Field(
        None, description="binary_data_size: the tensor's bytes follow the JSON header"
    )
    data: list[Any] | None = Field(None, description="flat (row-major) or nested values")


class RequestedOutput(BaseModel):
    name: str
    parameters: dict[str, Any] | None = Field(None, description="binary_data: true or false")


class InferRequest(BaseModel):
    id: str | None = None
    parameters: dict[str, Any] | None = Field(None, description="binary_data_output")
    inputs: list[InferTensor] = Field(min_length=1)
    outputs: list[RequestedOutput] | None = Field(None, description="the outputs to return")


class InferResponse(BaseModel):
    model_name: str
    model_version: str | None = None
    id: str | None = None
    outputs: list[InferTensor]

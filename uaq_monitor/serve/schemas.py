"""Request and response bodies. Observations are validated by hand (``to_array``) so that every
malformed one gets a 422 that names what was expected, and null / NaN / Infinity components
reach the Guard (a ``non_finite_observation`` decision) instead of failing validation."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator


class ObservationInputError(ValueError):
    """An observation is not a nested list of numbers of the model's shape."""


def _flatten(value: Any, depth: int, out: list[float]) -> tuple[int, ...]:
    if depth == 0:
        if value is None:
            out.append(math.nan)
            return ()
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ObservationInputError(f"components must be numbers or null, got {value!r:.40}")
        out.append(float(value))
        return ()
    if not isinstance(value, list):
        raise ObservationInputError(f"expected a nested list of depth {depth}, got {value!r:.40}")
    shapes = {_flatten(v, depth - 1, out) for v in value}
    if len(shapes) > 1:
        raise ObservationInputError("ragged observation: sub-lists differ in length")
    return (len(value), *(shapes.pop() if shapes else ()))


def to_array(value: Any, shape: tuple[int, ...], batched: bool) -> np.ndarray:
    """JSON value -> float32 array [*shape] or [B, *shape]; null -> NaN."""
    out: list[float] = []
    depth = len(shape) + int(batched)
    got = _flatten(value, depth, out)
    want = shape if not batched else (got[0] if got else 0, *shape)
    if batched and got and got[0] == 0:
        return np.zeros((0, *shape), np.float32)
    if got != want:
        what = "observations" if batched else "observation"
        raise ObservationInputError(
            f"{what} must have shape {list(want if not batched else ['B', *shape])}, "
            f"got {list(got)}"
        )
    return np.asarray(out, dtype=np.float32).reshape(want)


class ActRequest(BaseModel):
    """Exactly one of ``observation`` (one state) or ``observations`` (a batch)."""

    model_config = ConfigDict(extra="forbid")
    observation: list[Any] | None = Field(None, description="one observation; null = missing")
    observations: list[Any] | None = Field(None, description="a batch of observations")

    @model_validator(mode="after")
    def _exactly_one(self) -> ActRequest:
        if (self.observation is None) == (self.observations is None):
            raise ValueError("give exactly one of 'observation' or 'observations'")
        return self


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


# --- Open Inference Protocol (KServe V2) subset ---------------------------------------


class InferTensor(BaseModel):
    name: str
    shape: list[int]
    datatype: str
    data: list[Any]


class InferRequest(BaseModel):
    id: str | None = None
    inputs: list[InferTensor] = Field(min_length=1)


class InferResponse(BaseModel):
    model_name: str
    model_version: str | None = None
    id: str | None = None
    outputs: list[InferTensor]

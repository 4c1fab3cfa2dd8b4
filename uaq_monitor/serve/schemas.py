"""Request and response bodies.

/v1/act and /v1/score bodies are validated by one pydantic model per served model
(:class:`ActParser`: strict numbers or null, the model's observation shape, at most
``max_batch`` rows, ``previous`` only where it can be answered), which is also the published
OpenAPI schema. A body the model refuses is explained by the hand-written checks
(:func:`parse_act`, :func:`to_array`), which name what was expected in one line. null / NaN /
Infinity components and numbers beyond float32 reach the Guard (a ``non_finite_observation``
or ``float32_overflow`` decision) instead of failing validation."""

from __future__ import annotations

import functools
import json
import math
from typing import Annotated, Any, NamedTuple

import numpy as np
from pydantic import (
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Field,
    TypeAdapter,
    ValidationError,
    create_model,
)
from starlette.exceptions import HTTPException

from uaq_monitor.errors import ObservationError
from uaq_monitor.runtime.transition import WHITENESS_LAGS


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


def to_array(value: Any, shape: tuple[int, ...], batched: bool) -> np.ndarray:
    """JSON value -> float64 array [*shape] or [B, *shape], element by element, or the
    :class:`ObservationError` that names what is wrong; null -> NaN; integers beyond
    float64's range -> +-inf (a ``non_finite_observation`` decision, like NaN)."""
    out: list[float] = []
    depth = len(shape) + int(batched)
    got = _flatten(value, depth, out)
    want = shape if not batched else (got[0] if got else 0, *shape)
    if batched and got and got[0] == 0:
        return np.zeros((0, *shape), np.float64)
    if got != want:
        what = "observations" if batched else "observation"
        raise ObservationError(
            f"{what} must have shape {list(want if not batched else ['B', *shape])}, "
            f"got {list(got)}"
        )
    return np.asarray(out, dtype=np.float64).reshape(want)


ACT_FIELDS = frozenset({"observation", "observations"})
#: /v1/act only: the transition into the observation, for the transition score.
PREVIOUS = "previous"
PREVIOUS_KEYS = frozenset(
    {"observation", "action", "estimate", "cusum", "alarm", "innovations", "difference"}
)


class Previous(NamedTuple):
    """The stream's state (``"previous"`` in /v1/act): the previous observation and the action
    executed on it, and what the previous answer returned: the observer's ``estimate`` (None:
    the stream starts), the alarm's ``cusum`` sums (None: at 0), ``alarm`` (latched) and the
    ``innovations`` of the latest transitions and the observation's latest one-step
    ``difference`` (None: none yet)."""

    observation: Any
    action: int
    estimate: Any = None
    cusum: Any = None
    alarm: bool = False
    innovations: Any = None
    difference: Any = None


def parse_act(raw: bytes, allow_previous: bool = False) -> tuple[Any, bool, Previous | None]:
    """The hand-written reading of a /v1/act or /v1/score body -> (observation(s) as JSON
    values, batched, previous transition or None), for :meth:`ActParser._explain`: what is
    wrong with a body the pydantic model refused. ``previous`` goes with one observation.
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
    action = _integral(prev["action"])
    if not isinstance(action, int) or isinstance(action, bool):
        raise ObservationError(f"'previous.action' must be an integer, got {action!r}")
    alarm = prev.get("alarm", False)
    if not isinstance(alarm, bool):
        raise ObservationError(f"'previous.alarm' must be true or false, got {alarm!r:.40}")
    return one, False, Previous(prev["observation"], action, prev.get("estimate"),
                                prev.get("cusum"), alarm, prev.get("innovations"),
                                prev.get("difference"))  # fmt: skip


def _integral(v: Any) -> Any:
    """An integral JSON number written as a float (``1.0``) as the integer it is (JSON
    Schema's "integer" admits it); anything else unchanged, for the strict check."""
    return int(v) if type(v) is float and v.is_integer() else v


_FLOAT32_MAX = float(np.finfo(np.float32).max)


def _returned(value: Any, name: str) -> np.ndarray:
    """A vector of ``previous`` that the server itself returned (``estimate``,
    ``innovations``, ``difference``): finite float32 numbers, or an :class:`ObservationError`
    (the server never sends NaN, Infinity or a number beyond float32, so such a value is not
    its own)."""
    arr = _floats(value)
    if not (np.isfinite(arr).all() and (np.abs(arr) <= _FLOAT32_MAX).all()):
        raise ObservationError(f"'previous.{name}' must be the finite numbers the previous "
                               f"answer returned; got a null, NaN, infinity or number beyond "
                               "float32")  # fmt: skip
    return arr


def _observation_type(obs_shape: tuple[int, ...], description: str,
                      returned: bool = False) -> Any:  # fmt: skip
    """A JSON array of the observation's shape: numbers or null (missing); ``returned``: a
    vector the server itself returned (``previous.estimate`` / ``innovations``), finite
    float32 numbers only."""
    leaf: Any = (Annotated[float, Field(strict=True, allow_inf_nan=False, ge=-_FLOAT32_MAX,
                                        le=_FLOAT32_MAX)] if returned
                 else Annotated[float | None, Field(strict=True)])  # fmt: skip
    for d in reversed(obs_shape):
        leaf = Annotated[list[leaf], Field(min_length=d, max_length=d)]
    return Annotated[leaf, Field(description=description)]


_STRICT = ConfigDict(extra="forbid")


@functools.lru_cache(maxsize=32)
def _request_adapter(
    obs_shape: tuple[int, ...], max_batch: int, n_actions: int | None, n_parts: int = 0
) -> TypeAdapter:
    """The body's pydantic type: one observation (with ``previous`` where ``n_actions`` is
    given: /v1/act with a dynamics model) or a batch."""
    obs = _observation_type(obs_shape, "one observation; null components = missing "
                            "(a non-finite decision)")  # fmt: skip
    one: dict[str, Any] = {"observation": (obs, ...)}
    if n_actions is not None:
        prev = create_model(
            "Previous",
            __config__=_STRICT,
            observation=(_observation_type(obs_shape, "the observation before this one"), ...),
            action=(Annotated[int, Field(strict=True, ge=0, le=n_actions - 1,
                                         description="the action executed on it"),
                              BeforeValidator(_integral)], ...),
            estimate=(_observation_type(obs_shape, "the 'estimate' of the previous answer "
                      "(absent: the stream starts at 'observation')", returned=True) | None,
                      None),
            cusum=(Annotated[list[Annotated[float, Field(strict=True, ge=0)]],
                             Field(min_length=n_parts, max_length=n_parts,
                                   description="the 'cusum' of the previous answer: the shift "
                                   "alarm's sums (absent: at 0)")] | None, None),
            alarm=(Annotated[bool, Field(strict=True, description="the 'alarm' of the "
                             "previous answer (latched)")], False),
            innovations=(Annotated[list[_observation_type(obs_shape, "an innovation",
                                                          returned=True)],
                                   Field(min_length=1, max_length=max(WHITENESS_LAGS),
                                         description="the 'innovations' of the previous "
                                         "answer (absent: none yet)")] | None, None),
            difference=(_observation_type(obs_shape, "the 'difference' of the previous answer "
                        "(absent: none yet)", returned=True) | None, None),
        )  # fmt: skip
        one[PREVIOUS] = (
            prev | None,
            Field(
                None,
                description=(
                    "the observation before this one and the action executed on it; the decision "
                    "then carries the transition and observer scores (needs a dynamics model)"
                ),
            ),
        )
    many = Annotated[list[obs], Field(max_length=max_batch, description="a batch of observations")]
    models = (create_model("ActOne", __config__=_STRICT, **one),
              create_model("ActBatch", __config__=_STRICT, observations=(many, ...)))  # fmt: skip
    return TypeAdapter(models[0] | models[1])


def _floats(value: Any) -> np.ndarray:
    """JSON numbers as float64 (null -> NaN): the Guard casts to the model's float32 and
    tells a number beyond float32's range (``float32_overflow``) from a NaN."""
    return np.array(value, dtype=np.float64)


#: The largest float32: an observation whose every number lies within it goes in as float32.
_F32_MAX = float(np.finfo(np.float32).max)


def _observation(value: Any) -> np.ndarray:
    """One observation: float32 where every number fits float32 (the model's type; the Guard
    then casts nothing), else float64 (:func:`_floats`, as before: the Guard tells a NaN
    or an infinity from a number beyond float32)."""
    if type(value) is list and len(value) <= 64 and not any(type(v) is list for v in value):
        # a short vector, checked in Python: a few us less than numpy's reductions
        for v in value:
            if v is None or not -_F32_MAX <= v <= _F32_MAX:  # null, NaN, beyond float32
                return _floats(value)
        return np.array(value, dtype=np.float32)
    x = _floats(value)  # frames, nested: one pass in numpy (NaN fails the test, as it should)
    return x.astype(np.float32) if x.size and np.abs(x).max() <= _F32_MAX else x


class ActParser:
    """The /v1/act (``act=True``) or /v1/score body of one served model: ``parse(raw) ->
    (observation(s) float32, batched, previous or None)``, and its JSON ``schema``.

    ``previous`` is accepted on /v1/act when the served calibration has a dynamics model
    (``n_actions`` given); anywhere else it is refused with a message that says why.
    """

    def __init__(self, obs_shape: tuple[int, ...], max_batch: int, n_actions: int | None,
                 act: bool, n_parts: int = 0) -> None:  # fmt: skip
        self.obs_shape, self.max_batch, self.act = tuple(obs_shape), int(max_batch), act
        self.n_actions = n_actions if act else None
        self.n_parts = int(n_parts) if act else 0
        self.adapter = _request_adapter(self.obs_shape, self.max_batch, self.n_actions,
                                        self.n_parts)  # fmt: skip

    def schema(self) -> dict:
        """The body's JSON schema, self-contained (no ``$defs``: it is placed inside the
        OpenAPI document, where such references would not resolve)."""
        schema = self.adapter.json_schema()
        defs = schema.pop("$defs", {})

        def inline(node: Any) -> Any:
            if isinstance(node, dict):
                ref = node.get("$ref", "")
                if ref.startswith("#/$defs/"):
                    return inline(defs[ref.removeprefix("#/$defs/")])
                return {k: inline(v) for k, v in node.items()}
            return [inline(v) for v in node] if isinstance(node, list) else node

        return inline(schema)

    def parse(self, raw: bytes) -> tuple[np.ndarray, bool, Previous | None]:
        try:
            req = self.adapter.validate_json(raw)
        except ValidationError as exc:
            raise self._explain(raw, exc) from None
        fields = req.__dict__  # (a missing attribute on a pydantic model costs ~2 us)
        if "observations" in fields:
            rows = req.observations
            return _floats(rows).reshape(len(rows), *self.obs_shape), True, None
        prev = fields.get(PREVIOUS)
        if prev is not None:
            est = None if prev.estimate is None else _floats(prev.estimate)
            cusum = None if prev.cusum is None else np.asarray(prev.cusum, np.float64)
            innov = None if prev.innovations is None else _floats(prev.innovations)
            diff = None if prev.difference is None else _floats(prev.difference)
            prev = Previous(_floats(prev.observation), prev.action, est, cusum, prev.alarm,
                            innov, diff)  # fmt: skip
        return _observation(req.observation), False, prev

    def _explain(self, raw: bytes, exc: ValidationError) -> Exception:
        """The one-line reason the body was refused, from the hand-written checks."""
        try:
            value, batched, previous = parse_act(raw, allow_previous=self.act)
            if batched and isinstance(value, list) and len(value) > self.max_batch:
                return HTTPException(
                    413, f"batch of {len(value)} exceeds max_batch {self.max_batch}"
                )
            to_array(value, self.obs_shape, batched)
            if previous is not None:
                if self.n_actions is None:
                    return ObservationError(
                        "'previous' needs a calibration with a shift alarm or a dynamics model "
                        "(uaq calibrate --env ... makes both); this model's calibration has none"
                    )
                vectors = [("observation", previous.observation)]
                for name in ("estimate", "difference"):  # optional
                    if (v := getattr(previous, name)) is not None:
                        vectors.append((name, v))
                innov = previous.innovations
                if innov is not None:
                    if not isinstance(innov, list) or not 1 <= len(innov) <= max(WHITENESS_LAGS):
                        return ObservationError(
                            f"'previous.innovations' must be 1 to {max(WHITENESS_LAGS)} "
                            "vectors: the 'innovations' the previous answer returned"
                        )
                    vectors += [(f"innovations[{i}]", v) for i, v in enumerate(innov)]
                for name, vector in vectors:
                    try:
                        to_array(vector, self.obs_shape, batched=False)
                    except ObservationError as err:
                        return ObservationError(f"'previous.{name}': {err}")
                    if name != "observation":  # the server's own: finite float32 only
                        _returned(vector, name.split("[")[0])
                if not 0 <= previous.action < self.n_actions:
                    return ObservationError(f"'previous.action' must be in 0..{self.n_actions - 1}")
                c = previous.cusum
                if c is not None and not (
                    isinstance(c, list) and len(c) == self.n_parts
                    and all(isinstance(v, (int, float)) and not isinstance(v, bool) and v >= 0
                            for v in c)
                ):  # fmt: skip
                    return ObservationError(
                        f"'previous.cusum' must be the {self.n_parts} non-negative numbers the "
                        "previous answer's 'cusum' returned"
                    )
        except ObservationError as err:
            return err
        first = exc.errors()[0]
        where = ".".join(str(p) for p in first["loc"][1:])
        return ObservationError(f"invalid body at {where or 'top level'}: {first['msg']}")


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
    whiteness: list[float | None] | None = Field(
        None, description="with 'previous': how likely this transition's innovation is "
        "correlated with those 1 and 2 transitions before (an autoregression's "
        "log-likelihood ratio against white noise; the alarm watches both sides of each)",
    )  # fmt: skip
    change: list[float | None] | None = Field(
        None, description="with 'previous': how far the observation moved in 1 and in 2 steps "
        "(the alarm watches the low side: correlated noise, a frozen sensor)",
    )  # fmt: skip
    tail_score: float | None = Field(
        None, description="with 'previous', where the observation has contact flags: -1 where the "
        "transition left a counted cell of its contact mode, else 0",
    )  # fmt: skip
    estimate: list[float] | None = Field(
        None, description="the observer's estimate of this observation (with a dynamics model); "
        "send it back as 'previous.estimate' with the next one",
    )  # fmt: skip
    innovations: list[list[float]] | None = Field(
        None, description="the whitened residuals of the latest transitions, the latest first; "
        "send them back as 'previous.innovations' with the next observation",
    )  # fmt: skip
    difference: list[float] | None = Field(
        None, description="the observation's latest one-step difference; send it back as "
        "'previous.difference' with the next observation",
    )  # fmt: skip
    observer_restarted: bool | None = Field(
        None, description="true where the observer's estimate diverged and restarts"
    )
    alarm: bool | None = Field(
        None, description="the stream's shift alarm, latched (null: the calibration has none)"
    )
    cusum: list[float] | None = Field(
        None, description="the alarm's sums after this observation; send them back as "
        "'previous.cusum' with the next one",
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

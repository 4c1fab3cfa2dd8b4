"""/v1: the service's own API. ``POST /v1/act`` and ``/v1/score`` are the hot lane, answered
ahead of FastAPI's stack by ``asgi.ServiceApp`` (their FastAPI routes exist for the OpenAPI
schema); ``GET /v1/models`` describes the served model."""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from typing import TYPE_CHECKING

import orjson
from fastapi import APIRouter, Request
from fastapi.responses import Response

from uaq_monitor.runtime.stream import GuardStreams, StreamState
from uaq_monitor.serve import schemas as S
from uaq_monitor.serve.asgi import HotHandler

if TYPE_CHECKING:
    from uaq_monitor.serve.app import Served, State


def router(
    *,
    state: State,
    current: Callable[[], Served],
) -> tuple[APIRouter, dict[str, HotHandler]]:
    """The /v1 router and the hot handlers (path -> ``body -> JSON``), over
    the app's ``state`` (its served model, swapped on reload, and its metrics)."""
    v1 = APIRouter(prefix="/v1", tags=["v1"])

    def _parse(path: str, body: bytes):
        served = current()
        return (served, *served.parsers[path].parse(body))

    def _finite(e: float) -> float | None:
        return e if math.isfinite(e) else None

    def hot_act(body: bytes) -> bytes:
        """The guarded step (:mod:`uaq_monitor.runtime.stream`), stateless: one observation
        is a stream whose state comes in ``previous`` (the previous observation, the action
        executed on it, the estimate and the alarm's sums the previous answer returned) and
        goes back in the answer; a batch is independent observations."""
        served, x, batched, previous = _parse("/v1/act", body)
        guard, m, s = served.guard, state.metrics, state.settings
        t1 = time.perf_counter()
        if batched:
            streams = GuardStreams(guard, len(x), on_ood=s.on_ood, on_alarm=s.on_alarm,
                                   metrics=m)  # fmt: skip
            decisions = streams.step(x).to_json()
        else:
            st = StreamState() if previous is None else StreamState(
                previous.observation, previous.action, previous.estimate, previous.cusum,
                previous.alarm, previous.innovations, previous.difference)  # fmt: skip
            stream = served.stream.fork(st)
            decisions = [stream.step(x).to_json(transitions=guard.transition is not None)]
        m.inference_seconds.observe(time.perf_counter() - t1)
        return b'{"decisions": ' + orjson.dumps(decisions) + served.tail

    def hot_score(body: bytes) -> bytes:
        """The energies only (``Guard.score``): no decision counted, no fallback, no stream."""
        served, x, batched, _ = _parse("/v1/score", body)
        guard, m = served.guard, state.metrics
        t1 = time.perf_counter()
        energies = guard.score(x if batched else x[None]).tolist()
        m.inference_seconds.observe(time.perf_counter() - t1)
        m.observe_energies(energies)
        return b'{"energies": ' + orjson.dumps([_finite(e) for e in energies]) + served.tail

    hot = {"/v1/act": hot_act, "/v1/score": hot_score}

    # The same handlers as FastAPI routes: what the OpenAPI schema documents. ServiceApp
    # answers these paths before its router, so requests do not reach these routes.
    # the request body's schema is the served model's: the app's openapi() fills it in
    body_doc = {"requestBody": {"required": True, "content": {"application/json": {}}}}

    problems = {401: {"model": S.Problem}, 413: {"model": S.Problem}, 422: {"model": S.Problem}}
    docs = {
        "/act": (S.ActResponse, "Guarded actions for one observation or a batch."),
        "/score": (S.ScoreResponse, "OOD scores (energies) only; higher = in-distribution."),
    }

    def as_route(handle):
        async def endpoint(request: Request) -> Response:
            raw = handle(await request.body())
            return Response(raw, media_type="application/json")

        return endpoint

    for path, (model, summary) in docs.items():
        v1.add_api_route(
            path, as_route(hot["/v1" + path]), methods=["POST"], response_model=model,
            openapi_extra=body_doc, responses=problems, description=summary,
            name=path.strip("/"),
        )  # fmt: skip

    @v1.get("/models", responses={401: {"model": S.Problem}})
    def models() -> dict:
        """The served model's metadata and calibration summary."""
        served = current()
        guard, cal = served.guard, served.guard.calibration
        return {
            "model": served.ref,
            "metadata": guard.artifact.metadata,
            "threshold": guard.threshold,
            "on_ood": state.settings.on_ood,
            "on_alarm": state.settings.on_alarm,
            "calibration": None
            if cal is None
            else {
                "tpr_target": cal.tpr_target,
                "confidence": cal.confidence,
                "n": cal.n,
                "id_quantiles": cal.id_quantiles,
                "created": cal.created,
            },
        }

    return v1, hot

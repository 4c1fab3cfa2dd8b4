"""/v1: the service's own API. ``POST /v1/act`` and ``/v1/score`` are the hot lane, answered
ahead of FastAPI's stack by ``asgi.ServiceApp`` (their FastAPI routes exist for the OpenAPI
schema); ``GET /v1/models`` describes the served model."""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from typing import TYPE_CHECKING

import numpy as np
import orjson
from fastapi import APIRouter, Depends, Request
from fastapi.responses import Response

from uaq_monitor.runtime.guard import BatchDecision, Guard
from uaq_monitor.serve import schemas as S
from uaq_monitor.serve.asgi import HotHandler

if TYPE_CHECKING:
    from uaq_monitor.serve.app import Served, State

#: _guarded's transition fields where the request had no 'previous'.
_NO_PREVIOUS = object()


def router(
    *,
    state: State,
    authorize_header: Callable[[str | None], None],
    authorize: Callable[[Request], None],
    current: Callable[[], Served],
) -> tuple[APIRouter, dict[str, HotHandler]]:
    """The /v1 router and the hot handlers (path -> ``(body, authorization) -> JSON``), over
    the app's ``state`` (its served model, swapped on reload, and its metrics)."""
    v1 = APIRouter(prefix="/v1", tags=["v1"])

    def _guarded(path: str, body: bytes, authorization: str | None, batched_answer,
                 one_answer, decisions: bool = True):  # fmt: skip
        """The hot requests: token, body (the served model's parser for ``path``), the
        decision(s), the metrics (``decisions=False``, /v1/score: the energies only, no
        decision counted). Returns ``*_answer(decision(s), transition fields or
        _NO_PREVIOUS)``, the serving guard's pre-encoded JSON tail (threshold and model) and
        the start time."""
        t0 = time.perf_counter()
        authorize_header(authorization)
        served = current()
        guard = served.guard
        x, batched, previous = served.parsers[path].parse(body)
        m = state.metrics
        t1 = time.perf_counter()
        d = guard.decide_batch(x) if batched else guard.decide(x)
        transition = _NO_PREVIOUS
        if previous is not None:
            transition = _transition(guard, previous, x)
            m.observe_transition(transition["transition_score"],
                                 observer=transition.get("observer_score"))  # fmt: skip
        m.inference_seconds.observe(time.perf_counter() - t1)
        if decisions:
            (m.observe if batched else m.observe_one)(d.reason, d.energy, d.fallback_used)
        else:
            m.observe_energies(d.energy if batched else [d.energy])
        head = batched_answer(d) if batched else one_answer(d, transition)
        return head, served.tail, t0

    def _transition(guard: Guard, previous: S.Previous, x: np.ndarray) -> dict:
        """The transition fields of previous -> x (validated by the parser, which accepts
        'previous' only with a dynamics model): ``transition_score``, and with an observer
        ``observer_score`` and ``estimate``; non-finite values as null."""
        est = None if previous.estimate is None else previous.estimate.reshape(1, -1)
        one, obs_score, new = guard.transition.step_batch(
            est, previous.observation.reshape(1, -1), [previous.action], x.reshape(1, -1)
        )
        out = {"transition_score": _finite(float(one[0]))}
        if obs_score is not None:
            finite = np.isfinite(new).all()
            out.update(observer_score=_finite(float(obs_score[0])),
                       estimate=new[0].tolist() if finite else None)  # fmt: skip
        return out

    def _finite(e: float) -> float | None:
        return e if math.isfinite(e) else None

    def _one_act(d, transition) -> list[dict]:
        out = d.to_json()
        if transition is not _NO_PREVIOUS:  # the keys only where the client sent 'previous'
            out.update(transition)
        return [out]

    def hot_act(body: bytes, authorization: str | None) -> bytes:
        decisions, tail, t0 = _guarded("/v1/act", body, authorization, BatchDecision.to_json,
                                       _one_act)  # fmt: skip
        out = b'{"decisions": ' + orjson.dumps(decisions) + tail
        state.metrics.request_timer("/v1/act").observe(time.perf_counter() - t0)
        return out

    def hot_score(body: bytes, authorization: str | None) -> bytes:
        energies, tail, t0 = _guarded(
            "/v1/score", body, authorization, lambda b: [_finite(e) for e in b.energy.tolist()],
            lambda d, _: [_finite(d.energy)], decisions=False,
        )  # fmt: skip
        out = b'{"energies": ' + orjson.dumps(energies) + tail
        state.metrics.request_timer("/v1/score").observe(time.perf_counter() - t0)
        return out

    hot = {"/v1/act": hot_act, "/v1/score": hot_score}

    # The same handlers as FastAPI routes: what the OpenAPI schema documents. ServiceApp
    # answers these paths before its router, so requests do not reach these routes.
    def body_doc(path: str) -> dict:
        schema = state.served.parsers[path].schema()
        return {"requestBody": {"required": True,
                                "content": {"application/json": {"schema": schema}}}}  # fmt: skip

    problems = {401: {"model": S.Problem}, 413: {"model": S.Problem}, 422: {"model": S.Problem}}
    docs = {
        "/act": (S.ActResponse, "Guarded actions for one observation or a batch."),
        "/score": (S.ScoreResponse, "OOD scores (energies) only; higher = in-distribution."),
    }

    def as_route(handle):
        async def endpoint(request: Request) -> Response:
            raw = handle(await request.body(), request.headers.get("authorization"))
            return Response(raw, media_type="application/json")

        return endpoint

    for path, (model, summary) in docs.items():
        v1.add_api_route(
            path, as_route(hot["/v1" + path]), methods=["POST"], response_model=model,
            openapi_extra=body_doc("/v1" + path), responses=problems, description=summary,
            name=path.strip("/"),
        )  # fmt: skip

    @v1.get("/models", dependencies=[Depends(authorize)])
    def models() -> dict:
        """The served model's metadata and calibration summary."""
        served = current()
        guard, cal = served.guard, served.guard.calibration
        return {
            "model": served.ref,
            "metadata": guard.artifact.metadata,
            "threshold": guard.threshold,
            "on_ood": guard.on_ood,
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

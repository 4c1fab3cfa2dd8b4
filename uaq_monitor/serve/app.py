"""``create_app(settings)``: the FastAPI application. Nothing is built at import time.

Routers: /v1 (act, score, models), /v2 (the Open Inference Protocol subset), health
(/healthz, /readyz), /metrics, and /admin/reload (off unless enabled). ``POST /v1/act`` and
``/v1/score`` are answered ahead of FastAPI's stack (``asgi.ServiceApp``). One table maps the
package's exceptions to HTTP responses; client input never produces a 5xx.
"""

from __future__ import annotations

import asyncio
import contextlib
import hmac
import json
import logging
import math
import signal
import threading
import time
from contextlib import asynccontextmanager
from dataclasses import dataclass, field

import numpy as np
import orjson
from fastapi import APIRouter, Depends, FastAPI, HTTPException, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, PlainTextResponse, Response
from prometheus_client import CONTENT_TYPE_LATEST, CollectorRegistry
from starlette.exceptions import HTTPException as StarletteHTTPException

from uaq_monitor import __version__
from uaq_monitor.errors import ConfigError
from uaq_monitor.runtime.guard import BatchDecision, Guard
from uaq_monitor.serve import schemas as S
from uaq_monitor.serve.asgi import ERROR_STATUS, BodyLimit, ServiceApp, problem_body
from uaq_monitor.serve.metrics import Metrics, energy_buckets, render
from uaq_monitor.serve.settings import Settings
from uaq_monitor.serve.v2 import router as v2_router

log = logging.getLogger("uaq_monitor.serve")


#: _guarded's transition score where the request had no 'previous'.
_NO_PREVIOUS = object()


def load_guard(settings: Settings) -> Guard:
    return Guard.load(
        settings.model,
        settings.calibration,
        name=settings.model_name,
        threshold=settings.threshold,
        on_ood=settings.on_ood,
        fallback_action=settings.fallback_action,
        intra_op_threads=settings.intra_op_threads,
    )


@dataclass(frozen=True)
class Served:
    """The served model: the guard with the parts of every response that follow from it (the
    "model" object, the pre-encoded JSON end of /v1 responses). A reload swaps the whole
    object in one assignment, so a request that took it answers from one pair throughout."""

    guard: Guard
    ref: dict
    tail: bytes


@dataclass
class State:
    """What the app serves (``served``, replaced in one step on reload) and its metrics."""

    settings: Settings
    served: Served | None = None
    metrics: Metrics | None = None
    draining: bool = False
    reload_lock: threading.Lock = field(default_factory=threading.Lock)

    @property
    def guard(self) -> Guard | None:
        return None if self.served is None else self.served.guard


def _model_ref(guard: Guard) -> S.ModelRef:
    return S.ModelRef(
        name=guard.artifact.name,
        version=guard.artifact.metadata.get("package_version"),
        sha256=guard.artifact.sha256,
    )


def create_app(settings: Settings | None = None) -> ServiceApp:
    settings = settings or Settings()
    state = State(settings=settings)
    registry = CollectorRegistry()
    api_key = settings.resolved_api_key()

    def install(guard: Guard) -> None:
        cal = guard.calibration
        buckets = energy_buckets(cal.id_quantiles if cal else None, guard.threshold)
        if state.metrics is None:
            state.metrics = Metrics(registry, buckets)
        else:
            state.metrics.rebucket(buckets)
        state.metrics.set_model(
            guard.artifact.summary(), guard.threshold, cal.tpr_target if cal else None
        )
        ref = _model_ref(guard).model_dump()
        tail = f', "threshold": {json.dumps(guard.threshold)}, "model": {json.dumps(ref)}}}'
        state.served = Served(guard, ref, tail.encode())

    # Load before serving: a bad model or calibration fails the start, not every request.
    install(load_guard(settings))

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        loop = asyncio.get_running_loop()

        async def on_sighup() -> None:
            try:
                await reload()
            except Exception as exc:  # a bad pair is rejected; the old one keeps serving
                log.error("reload rejected, still serving the previous model: %s", exc)

        # SIGHUP: reload model + calibration off the request path (main thread only).
        with contextlib.suppress(NotImplementedError, RuntimeError, ValueError):
            loop.add_signal_handler(signal.SIGHUP, lambda: loop.create_task(on_sighup()))
        yield

    async def reload(new: Settings | None = None) -> dict:
        cfg = new or Settings(**settings.model_dump())
        if not state.reload_lock.acquire(blocking=False):
            raise HTTPException(409, "a reload is already in progress")
        try:
            guard = await asyncio.to_thread(load_guard, cfg)
        finally:
            state.reload_lock.release()
        old, new_ = state.guard.artifact, guard.artifact
        if not cfg.reload_new_shape and (old.obs_shape, old.n_actions) != (
            new_.obs_shape,
            new_.n_actions,
        ):
            raise ConfigError(
                f"the new model takes observations {list(new_.obs_shape)} with "
                f"{new_.n_actions} actions, the served one {list(old.obs_shape)} with "
                f"{old.n_actions}: its clients would fail; still serving the previous model "
                "(set UAQ_RELOAD_NEW_SHAPE=true to allow)"
            )  # fmt: skip
        install(guard)
        return {"model": _model_ref(guard).model_dump(), "threshold": guard.threshold}

    app = ServiceApp(title="uaq-monitor", version=__version__, lifespan=lifespan)
    body_limit = settings.body_limit(math.prod(state.guard.artifact.obs_shape))
    app.max_body_bytes = body_limit
    app.max_in_flight = settings.max_in_flight
    app.body_timeout = settings.body_timeout_seconds
    app.on_shed = lambda path: state.metrics.shed(path)
    app.state.uaq = state

    # --- errors ------------------------------------------------------------------------

    for exc_type, status in ERROR_STATUS.items():

        def handler(request: Request, exc: Exception, status: int = status) -> JSONResponse:
            return JSONResponse(problem_body(request.url.path, str(exc)), status_code=status)

        app.add_exception_handler(exc_type, handler)

    @app.exception_handler(StarletteHTTPException)
    async def http_error(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        return JSONResponse(problem_body(request.url.path, str(exc.detail)),
                            status_code=exc.status_code, headers=exc.headers)  # fmt: skip

    @app.exception_handler(RequestValidationError)
    async def invalid(request: Request, exc: RequestValidationError) -> JSONResponse:
        msgs = []
        for e in exc.errors():
            loc = ".".join(str(p) for p in e.get("loc", ()) if p != "body")
            msgs.append(f"{loc or 'body'}: {e.get('msg')}")
        return JSONResponse(problem_body(request.url.path, "; ".join(msgs)), status_code=422)

    # --- body limit: a pure ASGI middleware (BaseHTTPMiddleware costs a task per request) --

    app.add_middleware(BodyLimit, max_bytes=body_limit,
                       timeout=settings.body_timeout_seconds)  # fmt: skip

    # --- auth ---------------------------------------------------------------------------

    def authorize_header(header: str | None, key: str | None = api_key,
                         what: str = "") -> None:  # fmt: skip
        """401 unless ``header`` is ``Bearer <key>`` (no key: nothing to check)."""
        if key is None:
            return
        scheme, _, token = (header or "").partition(" ")
        if scheme.lower() != "bearer" or not hmac.compare_digest(token.encode(), key.encode()):
            raise HTTPException(401, f"missing or wrong bearer token{what}",
                                headers={"WWW-Authenticate": "Bearer"})  # fmt: skip

    def authorize(request: Request) -> None:
        authorize_header(request.headers.get("authorization"))

    def current() -> Served:
        served = state.served
        if served is None:
            raise HTTPException(503, "model not loaded")
        return served

    def current_guard() -> Guard:
        return current().guard

    # --- /v1 ----------------------------------------------------------------------------

    v1 = APIRouter(prefix="/v1", tags=["v1"])

    def _guarded(body: bytes, authorization: str | None, batched_answer, one_answer,
                 allow_previous: bool = False, decisions: bool = True):  # fmt: skip
        """The hot requests: token, body, the serving guard, the decision(s), the metrics
        (``decisions=False``, /v1/score: the energies only, no decision counted).
        Returns ``*_answer(decision(s), transition score or None)``, the serving guard's
        pre-encoded JSON tail (threshold and model) and the start time."""
        t0 = time.perf_counter()
        authorize_header(authorization)
        value, batched, previous = S.parse_act(body, allow_previous)
        served = current()
        guard = served.guard
        if batched and isinstance(value, list) and len(value) > settings.max_batch:
            raise HTTPException(
                413, f"batch of {len(value)} exceeds max_batch {settings.max_batch}"
            )
        x = S.to_array(value, guard.artifact.obs_shape, batched=batched)
        m = state.metrics
        t1 = time.perf_counter()
        d = guard.decide_batch(x) if batched else guard.decide(x)
        transition = _NO_PREVIOUS
        if previous is not None:
            transition = _transition(guard, previous, x)
            m.observe_transition(transition)
        m.inference_seconds.observe(time.perf_counter() - t1)
        if decisions:
            (m.observe if batched else m.observe_one)(d.reason, d.energy, d.fallback_used)
        else:
            m.observe_energies(d.energy if batched else [d.energy])
        head = batched_answer(d) if batched else one_answer(d, transition)
        return head, served.tail, t0

    def _transition(guard: Guard, previous: S.Previous, x: np.ndarray) -> float | None:
        """The transition score of previous -> x; a 422 when the served calibration has no
        dynamics model (a null would read as "nothing changed")."""
        if guard.transition is None:
            raise HTTPException(
                422, "'previous' needs a calibration with a dynamics model (uaq calibrate "
                "--env ... fits one); this model's calibration has none",
            )  # fmt: skip
        prev = S.to_array(previous.observation, guard.artifact.obs_shape, batched=False)
        if not 0 <= previous.action < guard.artifact.n_actions:
            raise HTTPException(
                422, f"'previous.action' must be in 0..{guard.artifact.n_actions - 1}"
            )
        t = guard.transition_score(prev, previous.action, x)
        return t if t is not None and math.isfinite(t) else None

    def _finite(e: float) -> float | None:
        return e if math.isfinite(e) else None

    def _one_act(d, transition) -> list[dict]:
        out = d.to_json()
        if transition is not _NO_PREVIOUS:  # the key only where the client sent 'previous'
            out["transition_score"] = transition
        return [out]

    def hot_act(body: bytes, authorization: str | None) -> bytes:
        decisions, tail, t0 = _guarded(body, authorization, BatchDecision.to_json, _one_act,
                                       True)  # fmt: skip
        out = b'{"decisions": ' + orjson.dumps(decisions) + tail
        state.metrics.request_timer("/v1/act").observe(time.perf_counter() - t0)
        return out

    def hot_score(body: bytes, authorization: str | None) -> bytes:
        energies, tail, t0 = _guarded(
            body, authorization, lambda b: [_finite(e) for e in b.energy.tolist()],
            lambda d, _: [_finite(d.energy)], decisions=False,
        )  # fmt: skip
        out = b'{"energies": ' + orjson.dumps(energies) + tail
        state.metrics.request_timer("/v1/score").observe(time.perf_counter() - t0)
        return out

    hot = app.hot_routes = {"/v1/act": hot_act, "/v1/score": hot_score}

    # The same handlers as FastAPI routes: what the OpenAPI schema documents. ServiceApp
    # answers these paths before its router, so requests do not reach these routes.
    def body_doc(act: bool) -> dict:
        a = state.guard.artifact
        n_actions = a.n_actions if act and state.guard.transition is not None else None
        schema = S.act_request_schema(a.obs_shape, settings.max_batch, n_actions=n_actions)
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
            openapi_extra=body_doc(path == "/act"), responses=problems, description=summary,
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

    # --- /v2: Open Inference Protocol subset (serve/v2.py) ----------------------------

    v2 = v2_router(
        current_guard=current_guard,
        authorize=authorize,
        draining=lambda: state.guard is None or state.draining,
        max_batch=settings.max_batch,
        metrics=lambda: state.metrics,
    )

    # --- health, metrics, admin --------------------------------------------------------

    @app.get("/healthz", tags=["health"])
    def healthz() -> dict:
        return {"status": "ok"}

    @app.get("/readyz", tags=["health"])
    def readyz() -> Response:
        if state.guard is None:
            return JSONResponse({"ready": False, "detail": "loading"}, status_code=503)
        if state.draining:
            return JSONResponse({"ready": False, "detail": "draining"}, status_code=503)
        return JSONResponse({"ready": True})

    def authorize_metrics(request: Request) -> None:
        authorize_header(request.headers.get("authorization"), settings.metrics_api_key,
                         " for /metrics")  # fmt: skip

    @app.get(
        "/metrics",
        tags=["health"],
        response_class=PlainTextResponse,
        dependencies=[Depends(authorize_metrics)],
        responses={200: {"content": {"text/plain": {}}}, 401: {"model": S.Problem}},
    )
    def metrics() -> Response:
        return Response(render(registry), media_type=CONTENT_TYPE_LATEST)

    if settings.admin_reload:
        if api_key is None:
            raise ConfigError("admin_reload needs an api_key: the endpoint must be authenticated")

        @app.post("/admin/reload", dependencies=[Depends(authorize)], tags=["admin"])
        async def admin_reload() -> dict:
            """Reload model + calibration from the configured paths; a bad pair is rejected and
            the old one keeps serving."""
            return await reload()

    app.include_router(v1)
    app.include_router(v2)
    app.state.reload = reload
    app.state.registry = registry
    return app

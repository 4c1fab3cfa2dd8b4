"""``create_app(settings)``: the FastAPI application. Nothing is built at import time.

Routers: /v1 (``serve/v1.py``: act, score, models), /v2 (``serve/v2.py``: the Open Inference
Protocol subset) and operations (``serve/ops.py``: /healthz, /readyz, /metrics,
/admin/reload), all over one :class:`Served` object that a reload swaps in one step; here the
loading, the reload, the error table and the auth they share. ``POST /v1/act``
and ``/v1/score`` are answered ahead of FastAPI's stack (``asgi.ServiceApp``). One table maps
the package's exceptions to HTTP responses; client input never produces a 5xx.
"""

from __future__ import annotations

import asyncio
import contextlib
import gc
import json
import logging
import math
import signal
import threading
from contextlib import asynccontextmanager
from dataclasses import dataclass, field

from fastapi import FastAPI, HTTPException, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from prometheus_client import CollectorRegistry
from starlette.exceptions import HTTPException as StarletteHTTPException

from uaq_monitor import __version__
from uaq_monitor.errors import ConfigError
from uaq_monitor.runtime.guard import Guard
from uaq_monitor.runtime.stream import GuardStream, check_modes
from uaq_monitor.serve import schemas as S
from uaq_monitor.serve.asgi import ERROR_STATUS, BodyLimit, ServiceApp, problem_body
from uaq_monitor.serve.metrics import Metrics, energy_buckets
from uaq_monitor.serve.ops import router as ops_router
from uaq_monitor.serve.settings import Settings
from uaq_monitor.serve.v1 import router as v1_router
from uaq_monitor.serve.v2 import router as v2_router

log = logging.getLogger("uaq_monitor.serve")


def load_guard(settings: Settings) -> Guard:
    """The served Guard; its stream modes (``settings.on_ood`` / ``on_alarm``) are checked
    here, so that a setting that cannot be served fails the start."""
    report = settings.on_ood == "report"
    guard = Guard.load(
        settings.model,
        settings.calibration,
        name=settings.model_name,
        threshold=settings.threshold,
        on_ood="fallback" if report and settings.fallback_action is not None else
        ("abstain" if report else settings.on_ood),
        fallback_action=settings.fallback_action,
        intra_op_threads=settings.intra_op_threads,
    )  # fmt: skip
    check_modes(guard, settings.on_ood, settings.on_alarm, None)
    return guard


@dataclass(frozen=True)
class Served:
    """The served model: the guard with the parts of every response that follow from it (the
    "model" object, the pre-encoded JSON end of /v1 responses). A reload swaps the whole
    object in one assignment, so a request that took it answers from one pair throughout."""

    guard: Guard
    ref: dict
    tail: bytes
    #: the /v1 body parsers (and their schemas) for this model: path -> ActParser
    parsers: dict[str, S.ActParser]
    #: a stream of the guard with the service's modes and metrics, checked once: each
    #: single-observation /v1/act forks it (``GuardStream.fork``)
    stream: GuardStream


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
        a, batch = guard.artifact, settings.max_batch
        alarm = guard.new_alarm()
        parts = 0 if alarm is None else len(alarm.part_names)
        n_actions = a.n_actions if guard.transition is not None or parts else None
        parsers = {"/v1/act": S.ActParser(a.obs_shape, batch, n_actions, act=True,
                                          n_parts=parts),
                   "/v1/score": S.ActParser(a.obs_shape, batch, None, act=False)}  # fmt: skip
        stream = GuardStream(guard, on_ood=settings.on_ood, on_alarm=settings.on_alarm,
                             metrics=state.metrics)  # fmt: skip
        state.served = Served(guard, ref, tail.encode(), parsers, stream)
        # what follows the served model (a reload may change its shape): the body limit and
        # the OpenAPI document's request bodies
        app.max_body_bytes = settings.body_limit(math.prod(a.obs_shape))
        app.openapi_schema = None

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
        lag = loop.create_task(app.watch_lag())
        # What start-up made (modules, the model, the app) lives as long as the process:
        # out of the collector's reach, so that its full collections, which the requests'
        # short-lived objects trigger, do not walk it again and again (CPython's gc.freeze;
        # undone at shutdown and by a reload, whose old model must be collectable again)
        gc.freeze()
        try:
            yield
        finally:
            lag.cancel()
            gc.unfreeze()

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
        gc.unfreeze()  # the previous model, made at start-up, may now be garbage
        return {"model": _model_ref(guard).model_dump(), "threshold": guard.threshold}

    app = ServiceApp(title="uaq-monitor", version=__version__, lifespan=lifespan)
    # Load before serving: a bad model or calibration fails the start, not every request.
    install(load_guard(settings))
    app.max_in_flight = settings.max_in_flight
    app.max_lag = settings.max_queue_ms / 1000
    app.max_turn = settings.max_turn_ms / 1000
    app.body_timeout = settings.body_timeout_seconds
    app.min_body_rate = settings.min_body_rate
    app.api_key = api_key
    app.open_paths = frozenset(settings.open_paths)
    app.draining = lambda: state.draining
    app.on_shed = lambda path: state.metrics.shed(path)
    app.on_request = lambda path, status, seconds: state.metrics.request(path, status, seconds)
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

    app.add_middleware(BodyLimit, max_bytes=lambda: app.max_body_bytes,
                       timeout=settings.body_timeout_seconds)  # fmt: skip

    # --- auth: one check on every request head, ahead of everything (ServiceApp) --------

    def current() -> Served:
        served = state.served
        if served is None:
            raise HTTPException(503, "model not loaded")
        return served

    def current_guard() -> Guard:
        return current().guard

    # --- /v1 (serve/v1.py) --------------------------------------------------------------

    v1, app.hot_routes = v1_router(state=state, current=current)

    # --- /v2: Open Inference Protocol subset (serve/v2.py) ----------------------------

    v2 = v2_router(
        current_guard=current_guard,
        draining=lambda: state.guard is None or state.draining,
        max_batch=settings.max_batch,
        metrics=lambda: state.metrics,
    )

    # --- health, metrics, admin (serve/ops.py) ----------------------------------------

    ops = ops_router(state=state, registry=registry, reload=reload)

    app.include_router(v1)
    app.include_router(v2)
    app.include_router(ops)

    def openapi() -> dict:
        """FastAPI's document, with the hot routes' request bodies of the model served now."""
        if app.openapi_schema is None:
            doc = FastAPI.openapi(app)
            for path, parser in state.served.parsers.items():
                body = doc["paths"][path]["post"]["requestBody"]["content"]["application/json"]
                body["schema"] = parser.schema()
        return app.openapi_schema

    app.openapi = openapi
    app.state.reload = reload
    app.state.registry = registry
    return app

"""``create_app(settings)``: the FastAPI application. Nothing is built at import time.

Routers: /v1 (act, score, models), /v2 (the Open Inference Protocol subset), health
(/healthz, /readyz), /metrics, and /admin/reload (off unless enabled). One table maps the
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
from fastapi import APIRouter, Depends, FastAPI, HTTPException, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, Response
from fastapi.routing import APIRoute
from prometheus_client import CONTENT_TYPE_LATEST, CollectorRegistry
from pydantic import ValidationError

from uaq_monitor import __version__
from uaq_monitor.errors import ArtifactError, CalibrationError, ConfigError, ObservationError
from uaq_monitor.runtime.guard import Guard
from uaq_monitor.serve import schemas as S
from uaq_monitor.serve.metrics import Metrics, energy_buckets, render
from uaq_monitor.serve.settings import Settings

log = logging.getLogger("uaq_monitor.serve")

#: Exceptions -> HTTP status. Anything else is a server fault (500), never client input.
ERROR_STATUS: dict[type[Exception], int] = {
    S.ObservationInputError: 422,
    ObservationError: 422,
    ArtifactError: 409,
    CalibrationError: 409,
    ConfigError: 409,
}


class RequestOnlyRoute(APIRoute):
    """A route whose endpoint takes the Request and returns a Response, called directly.

    FastAPI's parameter and dependency resolution costs more than a model call; the hot
    endpoints parse and authorise by hand. The route keeps its OpenAPI description
    (``openapi_extra``, ``response_model``), and its exceptions reach the app's handlers.
    """

    def get_route_handler(self):
        endpoint = self.endpoint

        async def handler(request: Request) -> Response:
            return await endpoint(request)

        return handler


class BodyLimit:
    """Reject bodies over ``max_bytes`` with 413, by Content-Length or while streaming."""

    def __init__(self, app, max_bytes: int) -> None:
        self.app = app
        self.max_bytes = max_bytes

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        for name, value in scope.get("headers", ()):
            if name == b"content-length":
                if not value.isdigit():
                    return await _problem(send, 400, "invalid Content-Length")
                if int(value) > self.max_bytes:
                    return await _problem(
                        send, 413, f"body of {int(value)} bytes exceeds {self.max_bytes}"
                    )
        seen = 0

        async def limited():
            nonlocal seen
            msg = await receive()
            if msg["type"] == "http.request":
                seen += len(msg.get("body", b""))
                if seen > self.max_bytes:
                    raise _TooLarge
            return msg

        try:
            return await self.app(scope, limited, send)
        except _TooLarge:
            return await _problem(send, 413, f"body exceeds {self.max_bytes} bytes")


class _TooLarge(Exception):
    pass


async def _problem(send, status: int, detail: str) -> None:
    body = json.dumps({"detail": detail}).encode()
    headers = [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode())]
    await send({"type": "http.response.start", "status": status, "headers": headers})
    await send({"type": "http.response.body", "body": body})


def load_guard(settings: Settings) -> Guard:
    return Guard.load(
        settings.model,
        settings.calibration,
        threshold=settings.threshold,
        on_ood=settings.on_ood,
        fallback_action=settings.fallback_action,
        intra_op_threads=settings.intra_op_threads,
    )


@dataclass
class State:
    """What the app serves; ``guard`` is replaced atomically on reload."""

    settings: Settings
    guard: Guard | None = None
    metrics: Metrics | None = None
    refs: dict = field(default_factory=dict)  # model sha256 -> the "model" object of responses
    draining: bool = False
    reload_lock: threading.Lock = field(default_factory=threading.Lock)


def _model_ref(guard: Guard) -> S.ModelRef:
    return S.ModelRef(
        name=guard.artifact.name,
        version=guard.artifact.metadata.get("package_version"),
        sha256=guard.artifact.sha256,
    )


def create_app(settings: Settings | None = None) -> FastAPI:
    settings = settings or Settings()
    state = State(settings=settings)
    registry = CollectorRegistry()
    api_key = settings.resolved_api_key()

    def install(guard: Guard) -> None:
        cal = guard.calibration
        if state.metrics is None:
            buckets = energy_buckets(cal.id_quantiles if cal else None, guard.threshold)
            state.metrics = Metrics(registry, buckets)
        state.metrics.set_model(
            guard.artifact.summary(), guard.threshold, cal.tpr_target if cal else None
        )
        # One assignment swaps the pair: a request that took the old guard answers with the
        # old guard's threshold and model reference throughout.
        state.refs[guard.artifact.sha256] = _model_ref(guard).model_dump()
        state.guard = guard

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
        install(guard)
        return {"model": _model_ref(guard).model_dump(), "threshold": guard.threshold}

    app = FastAPI(title="uaq-monitor", version=__version__, lifespan=lifespan)
    app.state.uaq = state

    # --- errors ------------------------------------------------------------------------

    for exc_type, status in ERROR_STATUS.items():

        def handler(request: Request, exc: Exception, status: int = status) -> JSONResponse:
            return JSONResponse({"detail": str(exc)}, status_code=status)

        app.add_exception_handler(exc_type, handler)

    @app.exception_handler(RequestValidationError)
    async def invalid(request: Request, exc: RequestValidationError) -> JSONResponse:
        msgs = []
        for e in exc.errors():
            loc = ".".join(str(p) for p in e.get("loc", ()) if p != "body")
            msgs.append(f"{loc or 'body'}: {e.get('msg')}")
        return JSONResponse({"detail": "; ".join(msgs)}, status_code=422)

    # --- body limit: a pure ASGI middleware (BaseHTTPMiddleware costs a task per request) --

    app.add_middleware(BodyLimit, max_bytes=settings.max_body_bytes)

    # --- auth ---------------------------------------------------------------------------

    def authorize(request: Request) -> None:
        if api_key is None:
            return
        header = request.headers.get("authorization", "")
        scheme, _, token = header.partition(" ")
        if scheme.lower() != "bearer" or not hmac.compare_digest(token.encode(), api_key.encode()):
            raise HTTPException(401, "missing or wrong bearer token",
                                headers={"WWW-Authenticate": "Bearer"})  # fmt: skip

    def current_guard() -> Guard:
        if state.guard is None:
            raise HTTPException(503, "model not loaded")
        return state.guard

    # --- /v1 ----------------------------------------------------------------------------

    v1 = APIRouter(prefix="/v1", tags=["v1"])

    def _decide_batch(guard: Guard, body: S.ActRequest):
        if len(body.observations) > settings.max_batch:
            raise HTTPException(
                413, f"batch of {len(body.observations)} exceeds max_batch {settings.max_batch}"
            )
        x = S.to_array(body.observations, guard.artifact.obs_shape, batched=True)
        t0 = time.perf_counter()
        b = guard.decide_batch(x)
        state.metrics.inference_seconds.observe(time.perf_counter() - t0)
        state.metrics.observe(b.reason, b.energy, b.fallback_used)
        return b

    def _timed(endpoint: str, t0: float) -> None:
        state.metrics.request_timer(endpoint).observe(time.perf_counter() - t0)

    async def _parse(request: Request) -> S.ActRequest:
        # Parsed by hand: FastAPI's typed-body machinery costs more than the model call.
        # The request schema is still published (``openapi_extra`` below).
        raw = await request.body()
        try:
            obj = json.loads(raw)
        except (UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise RequestValidationError(
                [{"loc": ("body",), "msg": f"malformed JSON: {exc}", "type": "json_invalid"}]
            ) from exc
        try:
            return S.ActRequest.model_validate(obj)
        except ValidationError as exc:
            raise RequestValidationError(exc.errors()) from exc

    async def _begin(request: Request) -> tuple[float, S.ActRequest, Guard]:
        """Start of every hot request: the clock, the token, the body, the serving guard."""
        t0 = time.perf_counter()
        authorize(request)
        return t0, await _parse(request), current_guard()

    def _decision_dict(d) -> dict:
        return {
            "action": d.action,
            "requested_action": d.requested_action,
            "energy": d.energy if math.isfinite(d.energy) else None,
            "in_distribution": d.in_distribution,
            "fallback_used": d.fallback_used,
            "reason": d.reason,
        }

    def _batch_dicts(b) -> list[dict]:
        cols = zip(
            b.action.tolist(),
            b.requested_action.tolist(),
            b.energy.tolist(),
            b.in_distribution.tolist(),
            b.fallback_used.tolist(),
            b.reason.tolist(),
            strict=True,
        )
        return [
            {
                "action": None if a < 0 else a,
                "requested_action": None if r < 0 else r,
                "energy": e if math.isfinite(e) else None,
                "in_distribution": i,
                "fallback_used": f,
                "reason": why,
            }
            for a, r, e, i, f, why in cols
        ]

    def _decide_one(guard: Guard, body: S.ActRequest):
        x = S.to_array(body.observation, guard.artifact.obs_shape, batched=False)
        t0 = time.perf_counter()
        d = guard.decide(x)
        state.metrics.inference_seconds.observe(time.perf_counter() - t0)
        state.metrics.observe_one(d.reason, d.energy, d.fallback_used)
        return d

    body_doc = {
        "requestBody": {
            "required": True,
            "content": {"application/json": {"schema": S.ActRequest.model_json_schema()}},
        }
    }
    problems = {401: {"model": S.Problem}, 413: {"model": S.Problem}, 422: {"model": S.Problem}}

    # Handlers are async (a model call takes microseconds: no thread hop) and write their JSON
    # directly; the response models document the bodies in the OpenAPI schema.
    async def act(request: Request) -> Response:
        """Guarded actions for one observation or a batch."""
        t0, body, guard = await _begin(request)
        if body.observation is not None:
            decisions = [_decision_dict(_decide_one(guard, body))]
        else:
            decisions = _batch_dicts(_decide_batch(guard, body))
        out = {
            "decisions": decisions,
            "threshold": guard.threshold,
            "model": state.refs[guard.artifact.sha256],
        }
        _timed("/v1/act", t0)
        return Response(json.dumps(out), media_type="application/json")

    async def score(request: Request) -> Response:
        """OOD scores (energies) only; higher = in-distribution."""
        t0, body, guard = await _begin(request)
        if body.observation is not None:
            energies = [_decide_one(guard, body).energy]
        else:
            energies = _decide_batch(guard, body).energy.tolist()
        out = {
            "energies": [e if math.isfinite(e) else None for e in energies],
            "threshold": guard.threshold,
            "model": state.refs[guard.artifact.sha256],
        }
        _timed("/v1/score", t0)
        return Response(json.dumps(out), media_type="application/json")

    for path, endpoint, model in (("/act", act, S.ActResponse), ("/score", score, S.ScoreResponse)):
        v1.add_api_route(
            path, endpoint, methods=["POST"], response_model=model, openapi_extra=body_doc,
            responses=problems, route_class_override=RequestOnlyRoute,
        )  # fmt: skip

    @v1.get("/models", dependencies=[Depends(authorize)])
    def models() -> dict:
        """The served model's metadata and calibration summary."""
        guard = current_guard()
        cal = guard.calibration
        return {
            "model": state.refs[guard.artifact.sha256],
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

    # --- /v2: Open Inference Protocol subset --------------------------------------------

    v2 = APIRouter(prefix="/v2", tags=["v2"])

    @v2.get("/health/live")
    def live() -> dict:
        return {"live": True}

    @v2.get("/health/ready")
    def ready_v2() -> Response:
        ok = state.guard is not None and not state.draining
        return JSONResponse({"ready": ok}, status_code=200 if ok else 503)

    def _named(name: str) -> Guard:
        guard = current_guard()
        if name != guard.artifact.name:
            raise HTTPException(404, f"model {name!r} not found; serving {guard.artifact.name!r}")
        return guard

    @v2.get("/models/{name}", dependencies=[Depends(authorize)])
    def model_metadata(name: str) -> dict:
        guard = _named(name)
        shape = [-1, *guard.artifact.obs_shape]
        return {
            "name": name,
            "versions": [guard.artifact.sha256[:12]],
            "platform": "onnxruntime",
            "inputs": [{"name": "obs", "datatype": "FP32", "shape": shape}],
            "outputs": [
                {"name": "q_values", "datatype": "FP32", "shape": [-1, guard.artifact.n_actions]},
                {"name": "energy", "datatype": "FP32", "shape": [-1]},
                {"name": "action", "datatype": "INT64", "shape": [-1]},
                {"name": "in_distribution", "datatype": "BOOL", "shape": [-1]},
            ],
        }

    @v2.get("/models/{name}/ready", dependencies=[Depends(authorize)])
    def model_ready(name: str) -> Response:
        _named(name)
        ok = not state.draining
        return JSONResponse({"name": name, "ready": ok}, status_code=200 if ok else 503)

    @v2.post("/models/{name}/infer", response_model=S.InferResponse,
             dependencies=[Depends(authorize)])  # fmt: skip
    def infer(name: str, body: S.InferRequest) -> S.InferResponse:
        guard = _named(name)
        named = [t for t in body.inputs if t.name == "obs"]
        if len(named) != 1:
            raise HTTPException(422, f"exactly one input 'obs' is required, got {len(named)}")
        tensor = named[0]
        if tensor.datatype != "FP32":
            raise HTTPException(422, f"input 'obs' must be FP32, got {tensor.datatype}")
        shape = guard.artifact.obs_shape
        if len(tensor.shape) != len(shape) + 1 or tuple(tensor.shape[1:]) != shape:
            raise HTTPException(
                422, f"input 'obs' must have shape [B, {', '.join(map(str, shape))}]"
            )
        b_rows = tensor.shape[0]
        if b_rows > settings.max_batch:
            raise HTTPException(413, f"batch of {b_rows} exceeds max_batch {settings.max_batch}")
        flat = S.to_array(tensor.data, (int(np.prod(tensor.shape)),), batched=False)
        x = flat.reshape(tensor.shape)
        t0 = time.perf_counter()
        b = guard.decide_batch(x)
        q = np.full((b_rows, guard.artifact.n_actions), np.nan, np.float32)
        finite = b.reason != "non_finite_observation"
        if finite.any():
            (q[finite],) = guard.artifact.session.run(["q_values"], {"obs": x[finite]})
        state.metrics.inference_seconds.observe(time.perf_counter() - t0)
        state.metrics.observe(b.reason, b.energy, b.fallback_used)

        def t(name: str, dtype: str, arr: np.ndarray) -> S.InferTensor:
            data = [None if isinstance(v, float) and not np.isfinite(v) else v
                    for v in arr.reshape(-1).tolist()]  # fmt: skip
            return S.InferTensor(name=name, shape=list(arr.shape), datatype=dtype, data=data)

        return S.InferResponse(
            model_name=name,
            model_version=guard.artifact.sha256[:12],
            id=body.id,
            outputs=[
                t("q_values", "FP32", q),
                t("energy", "FP32", b.energy.astype(np.float32)),
                t("action", "INT64", b.action),
                t("in_distribution", "BOOL", b.in_distribution),
            ],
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

    @app.get("/metrics", tags=["health"])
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

"""``create_app(settings)``: the FastAPI application. Nothing is built at import time.

Routers: /v1 (act, score, models), /v2 (the Open Inference Protocol subset), health
(/healthz, /readyz), /metrics, and /admin/reload (off unless enabled). One table maps the
package's exceptions to HTTP responses; client input never produces a 5xx.
"""

from __future__ import annotations

import asyncio
import contextlib
import hmac
import logging
import signal
import threading
import time
from contextlib import asynccontextmanager
from dataclasses import dataclass

import numpy as np
from fastapi import APIRouter, Depends, FastAPI, HTTPException, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, Response
from prometheus_client import CONTENT_TYPE_LATEST, CollectorRegistry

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
    draining: bool = False
    inflight: int = 0
    reload_lock: threading.Lock = threading.Lock()


def _model_ref(guard: Guard) -> S.ModelRef:
    return S.ModelRef(
        name=guard.artifact.name,
        version=guard.artifact.metadata.get("package_version"),
        sha256=guard.artifact.sha256,
    )


def _finite_or_none(x: float) -> float | None:
    return float(x) if np.isfinite(x) else None


def create_app(settings: Settings | None = None) -> FastAPI:
    settings = settings or Settings()
    state = State(settings=settings)
    registry = CollectorRegistry()
    api_key = settings.resolved_api_key()

    def install(guard: Guard) -> None:
        cal = guard.calibration
        if not hasattr(state, "metrics"):
            buckets = energy_buckets(cal.id_quantiles if cal else None, guard.threshold)
            state.metrics = Metrics(registry, buckets)
        state.metrics.set_model(
            guard.artifact.summary(), guard.threshold, cal.tpr_target if cal else None
        )
        state.guard = guard  # one reference assignment: requests see the old or the new pair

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

    # --- middleware: body limit, drain accounting, latency ------------------------------

    @app.middleware("http")
    async def guard_requests(request: Request, call_next):
        length = request.headers.get("content-length")
        if length is not None:
            if not length.isdigit():
                return JSONResponse({"detail": "invalid Content-Length"}, status_code=400)
            if int(length) > settings.max_body_bytes:
                return JSONResponse(
                    {"detail": f"body of {length} bytes exceeds {settings.max_body_bytes}"},
                    status_code=413,
                )
        elif request.method in ("POST", "PUT", "PATCH"):
            body = await request.body()  # chunked: bounded read
            if len(body) > settings.max_body_bytes:
                return JSONResponse(
                    {"detail": f"body exceeds {settings.max_body_bytes} bytes"}, status_code=413
                )
        state.inflight += 1
        t0 = time.perf_counter()
        try:
            return await call_next(request)
        finally:
            state.inflight -= 1
            route = request.scope.get("route")
            if hasattr(state, "metrics") and route is not None:
                state.metrics.request_seconds.labels(route.path).observe(time.perf_counter() - t0)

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

    v1 = APIRouter(prefix="/v1", dependencies=[Depends(authorize)], tags=["v1"])

    def _decide(guard: Guard, body: S.ActRequest):
        shape = guard.artifact.obs_shape
        if body.observations is not None:
            if len(body.observations) > settings.max_batch:
                raise HTTPException(
                    413, f"batch of {len(body.observations)} exceeds max_batch {settings.max_batch}"
                )
            x = S.to_array(body.observations, shape, batched=True)
        else:
            x = S.to_array(body.observation, shape, batched=False)[None]
        t0 = time.perf_counter()
        b = guard.decide_batch(x)
        state.metrics.inference_seconds.observe(time.perf_counter() - t0)
        state.metrics.observe(b.reason, b.energy, b.fallback_used)
        return b

    @v1.post("/act", response_model=S.ActResponse, responses={422: {"model": S.Problem}})
    def act(body: S.ActRequest) -> S.ActResponse:
        """Guarded actions for one observation or a batch."""
        guard = current_guard()
        b = _decide(guard, body)
        decisions = [
            S.DecisionOut(
                action=None if b.action[i] < 0 else int(b.action[i]),
                requested_action=None if b.requested_action[i] < 0 else int(b.requested_action[i]),
                energy=_finite_or_none(b.energy[i]),
                in_distribution=bool(b.in_distribution[i]),
                fallback_used=bool(b.fallback_used[i]),
                reason=str(b.reason[i]),
            )
            for i in range(len(b))
        ]
        return S.ActResponse(decisions=decisions, threshold=b.threshold, model=_model_ref(guard))

    @v1.post("/score", response_model=S.ScoreResponse, responses={422: {"model": S.Problem}})
    def score(body: S.ActRequest) -> S.ScoreResponse:
        """OOD scores (energies) only; higher = in-distribution."""
        guard = current_guard()
        b = _decide(guard, body)
        return S.ScoreResponse(
            energies=[_finite_or_none(e) for e in b.energy],
            threshold=b.threshold,
            model=_model_ref(guard),
        )

    @v1.get("/models")
    def models() -> dict:
        """The served model's metadata and calibration summary."""
        guard = current_guard()
        cal = guard.calibration
        return {
            "model": _model_ref(guard).model_dump(),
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
        (tensor,) = [t for t in body.inputs if t.name == "obs"] or [None]
        if tensor is None:
            raise HTTPException(422, "input 'obs' is required")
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

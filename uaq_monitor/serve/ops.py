"""The operations routes: health (``/healthz``, ``/readyz``), ``/metrics`` (open for the
Prometheus scrape, or behind its own token) and ``/admin/reload`` (off unless enabled, and
only with an API key)."""

from __future__ import annotations

from collections.abc import Awaitable, Callable
from typing import TYPE_CHECKING

from fastapi import APIRouter, Depends, HTTPException, Request
from fastapi.responses import JSONResponse, PlainTextResponse, Response
from prometheus_client import CONTENT_TYPE_LATEST, CollectorRegistry

from uaq_monitor.errors import ConfigError
from uaq_monitor.serve import schemas as S
from uaq_monitor.serve.asgi import bearer_ok
from uaq_monitor.serve.metrics import render

if TYPE_CHECKING:
    from uaq_monitor.serve.app import State


def router(
    *,
    state: State,
    registry: CollectorRegistry,
    reload: Callable[[], Awaitable[dict]],
) -> APIRouter:
    """The health, metrics and admin routes over the app's ``state``."""
    settings = state.settings
    ops = APIRouter()

    @ops.get("/healthz", tags=["health"])
    def healthz() -> dict:
        return {"status": "ok"}

    @ops.get("/readyz", tags=["health"])
    def readyz() -> Response:
        if state.guard is None:
            return JSONResponse({"ready": False, "detail": "loading"}, status_code=503)
        if state.draining:
            return JSONResponse({"ready": False, "detail": "draining"}, status_code=503)
        return JSONResponse({"ready": True})

    def authorize_metrics(request: Request) -> None:
        key = settings.metrics_api_key
        if key is not None and not bearer_ok(request.headers.get("authorization"), key):
            raise HTTPException(401, "missing or wrong bearer token for /metrics",
                                headers={"WWW-Authenticate": "Bearer"})  # fmt: skip

    @ops.get(
        "/metrics",
        tags=["health"],
        response_class=PlainTextResponse,
        dependencies=[Depends(authorize_metrics)],
        responses={200: {"content": {"text/plain": {}}}, 401: {"model": S.Problem}},
    )
    def metrics() -> Response:
        return Response(render(registry), media_type=CONTENT_TYPE_LATEST)

    if settings.admin_reload:
        if settings.resolved_api_key() is None:
            raise ConfigError("admin_reload needs an api_key: the endpoint must be authenticated")

        @ops.post("/admin/reload", tags=["admin"], responses={401: {"model": S.Problem}})
        async def admin_reload() -> dict:
            """Reload model + calibration from the configured paths; a bad pair is rejected and
            the old one keeps serving."""
            return await reload()

    return ops

"""The service's pure-ASGI parts: the hot POST routes, the body limit, problem responses.

``/v1/act`` and ``/v1/score`` are answered by ``ServiceApp`` before FastAPI's middleware stack
and router: on a single-observation request that stack costs more than the model call. Their
handlers take the raw body and the Authorization header and return the JSON body; every
exception becomes a JSON problem response through the same table as the rest of the app.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Callable

from fastapi import FastAPI
from starlette.exceptions import HTTPException

from uaq_monitor.errors import ArtifactError, CalibrationError, ConfigError, ObservationError
from uaq_monitor.serve.schemas import ObservationInputError

log = logging.getLogger("uaq_monitor.serve")

#: Exceptions -> HTTP status. Anything else is a server fault (500), never client input.
ERROR_STATUS: dict[type[Exception], int] = {
    ObservationInputError: 422,
    ObservationError: 422,
    ArtifactError: 409,
    CalibrationError: 409,
    ConfigError: 409,
}

#: (raw body, Authorization header or None) -> JSON response body; raises on a problem.
HotHandler = Callable[[bytes, "str | None"], bytes]


def problem_of(exc: Exception) -> tuple[int, str, dict[str, str]]:
    """(status, detail, headers) of the response to ``exc``; unknown exceptions are logged."""
    if isinstance(exc, HTTPException):
        return exc.status_code, str(exc.detail), dict(exc.headers or {})
    for exc_type, status in ERROR_STATUS.items():
        if isinstance(exc, exc_type):
            return status, str(exc), {}
    log.exception("unhandled error", exc_info=exc)
    return 500, "internal server error", {}


async def send_json(send, status: int, body: bytes, headers: dict[str, str] | None = None):
    raw = [(b"content-type", b"application/json"), (b"content-length", b"%d" % len(body))]
    raw += [(k.lower().encode("latin-1"), v.encode("latin-1")) for k, v in (headers or {}).items()]
    await send({"type": "http.response.start", "status": status, "headers": raw})
    await send({"type": "http.response.body", "body": body})


def problem_body(path: str, detail: str) -> dict[str, str]:
    """The error body: ``{"error": ...}`` on /v2 (the Open Inference Protocol's), else
    ``{"detail": ...}`` (FastAPI's)."""
    return {"error": detail} if path == "/v2" or path.startswith("/v2/") else {"detail": detail}


async def send_problem(send, status: int, detail: str, headers=None, path: str = "") -> None:
    body = json.dumps(problem_body(path, detail)).encode()
    await send_json(send, status, body, headers)


def _declared_length(value: bytes, max_bytes: int) -> None:
    if not value.isdigit():
        raise HTTPException(400, "invalid Content-Length")
    if int(value) > max_bytes:
        raise HTTPException(413, f"body of {int(value)} bytes exceeds {max_bytes}")


class _Disconnected(Exception):
    pass


async def _read_body(receive, max_bytes: int) -> bytes:
    chunks, seen, more = [], 0, True
    while more:
        msg = await receive()
        if msg["type"] == "http.disconnect":
            raise _Disconnected
        chunk = msg.get("body", b"")
        seen += len(chunk)
        if seen > max_bytes:
            raise HTTPException(413, f"body exceeds {max_bytes} bytes")
        chunks.append(chunk)
        more = msg.get("more_body", False)
    return b"".join(chunks)


def route_path(scope) -> str:
    path, root = scope["path"], scope.get("root_path", "")
    return path[len(root) :] if root and path.startswith(root) else path


class ServiceApp(FastAPI):
    """FastAPI, plus POST routes (``hot_routes``) answered before its middleware and router.

    The hot routes are also registered as ordinary FastAPI routes, which is where the OpenAPI
    schema describes them.
    """

    hot_routes: dict[str, HotHandler]
    max_body_bytes: int

    async def __call__(self, scope, receive, send) -> None:
        if scope["type"] == "http" and scope["method"] == "POST":
            handler = self.hot_routes.get(route_path(scope))
            if handler is not None:
                return await self._hot(handler, scope, receive, send)
        return await super().__call__(scope, receive, send)

    async def _hot(self, handler: HotHandler, scope, receive, send) -> None:
        status, headers = 200, None
        try:
            authorization = None
            for name, value in scope["headers"]:
                if name == b"content-length":
                    _declared_length(value, self.max_body_bytes)
                elif name == b"authorization" and authorization is None:
                    authorization = value.decode("latin-1")
            out = handler(await _read_body(receive, self.max_body_bytes), authorization)
        except _Disconnected:
            return
        except Exception as exc:
            status, detail, headers = problem_of(exc)
            out = json.dumps({"detail": detail}).encode()
        await send_json(send, status, out, headers)


class BodyLimit:
    """Reject bodies over ``max_bytes`` with 413, by Content-Length or while streaming (the
    routes behind FastAPI's stack; the hot routes check their bodies themselves)."""

    def __init__(self, app, max_bytes: int) -> None:
        self.app = app
        self.max_bytes = max_bytes

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        try:
            for name, value in scope.get("headers", ()):
                if name == b"content-length":
                    _declared_length(value, self.max_bytes)
        except HTTPException as exc:
            return await send_problem(send, exc.status_code, exc.detail, path=route_path(scope))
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
            return await send_problem(send, 413, f"body exceeds {self.max_bytes} bytes",
                                      path=route_path(scope))  # fmt: skip


class _TooLarge(Exception):
    pass

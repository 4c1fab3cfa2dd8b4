"""The service's pure-ASGI parts: the bearer-token check, the hot POST routes, load
shedding, the body limit and read deadline, problem responses.

Every POST goes through ``ServiceApp.__call__`` in this order: the token (on the request
head: 401 at once), the whole body (within ``body_timeout`` seconds, else 408; at most
``max_body_bytes``, else 413), then a slot among ``max_in_flight``, then the handler. A
request holds a slot only while it is worked on, never while its body trickles in, so slow
clients cannot shut out the others.

``/v1/act`` and ``/v1/score`` are answered by ``ServiceApp`` before FastAPI's middleware stack
and router: on a single-observation request that stack costs more than the model call. With
the service's protocol a small one whose body came with its head is answered before any of
this, in the protocol (``answer_now`` / ``respond_now``; :mod:`uaq_monitor.serve.protocol`). Their
handlers take the raw body and return the JSON body; every exception becomes a JSON problem
response through the same table as the rest of the app. The other POST routes get the body
already read (``_replay``).

Load shedding: at most ``max_in_flight`` POST requests are worked on at once, and none is
taken that waited inside the server more than ``max_lag`` seconds after its last byte came
(its sojourn: the server's protocol stamps it, ``protocol.RECEIVED``; under overload small
requests queue there, parsed and not yet run, where ``in_flight`` never sees them). Without
that stamp (uvicorn's pure-Python protocol) the stand-in is the event loop's lag while other
requests are inside the app (one slow call alone is not a queue). Others are answered at
once with 503 and ``Retry-After: 1``. uvicorn's own
``limit_concurrency`` counts open connections, idle keep-alive ones included, and answers
without Retry-After, so it is not used.
"""

from __future__ import annotations

import asyncio
import hmac
import json
import logging
import time
from collections.abc import Callable

import orjson
from fastapi import FastAPI
from starlette.exceptions import HTTPException

from uaq_monitor.errors import ArtifactError, CalibrationError, ConfigError, ObservationError
from uaq_monitor.serve.protocol import RECEIVED, json_response
from uaq_monitor.serve.settings import Settings

log = logging.getLogger("uaq_monitor.serve")

#: Exceptions -> HTTP status. Anything else is a server fault (500), never client input.
ERROR_STATUS: dict[type[Exception], int] = {
    ObservationError: 422,
    ArtifactError: 409,
    CalibrationError: 409,
    ConfigError: 409,
}

#: Seconds a shed request's client is told to wait (``Retry-After``), and that header as
#: the protocol writes it.
RETRY_AFTER_SECONDS = "1"
RETRY_AFTER = ((b"retry-after", RETRY_AFTER_SECONDS.encode()),)

#: Bodies larger than this are parsed and answered in a worker thread, off the event loop.
THREAD_BYTES = 64 * 1024
#: Bodies up to this size may be answered in the server's protocol (``answer_now``): a single
#: observation or a few, whose answer costs less than the task and the ASGI messages of the
#: app's path; larger batches keep that path, its queue and its wait rules.
FAST_BYTES = 4096

#: (raw body, Authorization header or None) -> JSON response body; raises on a problem.
HotHandler = Callable[[bytes], bytes]


def overloaded(why: str) -> str:
    """The detail of a shed request's 503."""
    return f"overloaded: {why}; retry shortly"


def problem_of(exc: Exception) -> tuple[int, str, dict[str, str]]:
    """(status, detail, headers) of the response to ``exc``; unknown exceptions are logged."""
    if isinstance(exc, HTTPException):
        return exc.status_code, str(exc.detail), dict(exc.headers or {})
    for exc_type, status in ERROR_STATUS.items():
        if isinstance(exc, exc_type):
            return status, str(exc), {}
    log.exception("unhandled error", exc_info=exc)
    return 500, "internal server error", {}


_JSON = (b"content-type", b"application/json")


async def send_json(send, status: int, body: bytes, headers: dict[str, str] | None = None) -> int:
    """Send a JSON response; returns its status (what the request's count is kept under)."""
    raw = [_JSON, (b"content-length", b"%d" % len(body))]
    if headers:
        raw += [(k.lower().encode("latin-1"), v.encode("latin-1")) for k, v in headers.items()]
    await send({"type": "http.response.start", "status": status, "headers": raw})
    await send({"type": "http.response.body", "body": body})
    return status


def problem_body(path: str, detail: str) -> dict[str, str]:
    """The error body: ``{"error": ...}`` on /v2 (the Open Inference Protocol's), else
    ``{"detail": ...}`` (FastAPI's)."""
    return {"error": detail} if path == "/v2" or path.startswith("/v2/") else {"detail": detail}


def bearer_ok(header: str | None, key: str) -> bool:
    """``header`` is ``Bearer <key>`` (compared in constant time)."""
    scheme, _, token = (header or "").partition(" ")
    return scheme.lower() == "bearer" and hmac.compare_digest(token.encode(), key.encode())


async def send_unauthorized(send, path: str, what: str = "") -> int:
    return await send_problem(send, 401, f"missing or wrong bearer token{what}",
                              {"WWW-Authenticate": "Bearer"}, path=path)  # fmt: skip


async def send_problem(send, status: int, detail: str, headers=None, path: str = "") -> int:
    body = json.dumps(problem_body(path, detail)).encode()
    return await send_json(send, status, body, headers)


def _declared_length(value: bytes, max_bytes: int) -> int:
    if not value.isdigit():
        raise HTTPException(400, "invalid Content-Length")
    if int(value) > max_bytes:
        raise HTTPException(413, f"body of {int(value)} bytes exceeds {max_bytes}")
    return int(value)


def body_deadline(timeout: float, declared: int, min_rate: float) -> float:
    """Seconds a body of ``declared`` bytes may take: ``timeout``, plus the time a client
    sending at ``min_rate`` bytes per second needs for it (a 16 MiB frame-stack batch gets
    16 s more at 1 MiB/s; a small body gets the timeout alone)."""
    return timeout + declared / min_rate


class _Disconnected(Exception):
    pass


async def _read_body(receive, max_bytes: int, timeout: float | None) -> bytes:
    """The whole body, under one deadline for all of it (``asyncio.timeout``: no task per
    message, as ``asyncio.wait_for`` would make; None: none, the server already holds the
    whole body); 408 once it has passed, 413 past ``max_bytes``."""
    try:
        if timeout is None:
            return await _receive_all(receive, max_bytes)
        async with asyncio.timeout(timeout):
            return await _receive_all(receive, max_bytes)
    except TimeoutError as exc:
        raise HTTPException(408, "the request body did not arrive in time") from exc


async def _receive_all(receive, max_bytes: int) -> bytes:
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


def _head(scope) -> tuple[bytes | None, bytes | None]:
    """The request head's first ``Authorization`` and last ``Content-Length`` values (None:
    absent), in the one pass over its headers that a request costs."""
    authorization = length = None
    for name, value in scope["headers"]:
        if name == b"authorization" and authorization is None:
            authorization = value
        elif name == b"content-length":
            length = value
    return authorization, length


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
    body_timeout: float = 10.0
    #: bytes per second a client must sustain beyond ``body_timeout`` (see body_deadline)
    min_body_rate: float = 1_048_576.0
    max_in_flight: int = Settings.model_fields["max_in_flight"].default
    #: POST requests being worked on (each holds a slot of ``max_in_flight``)
    in_flight: int = 0
    #: POST requests inside the app that hold their whole body: shed or worked on (one still
    #: waiting for its client's body costs the loop nothing and is not counted)
    holding: int = 0
    #: shed what waits longer than this (seconds) inside the server: the queue in front of
    #: the app
    max_lag: float = Settings.model_fields["max_queue_ms"].default / 1000
    #: ... once the wait has stayed over ``max_lag`` this long (seconds; CoDel's interval,
    #: Nichols & Jacobson 2012): a queue that persists, not one stall of the machine
    shed_after: float = 0.1
    #: shed a POST read this far (seconds) into one turn of the event loop: it waited at
    #: least that long unread while the turn answered the connections before it
    max_turn: float = Settings.model_fields["max_turn_ms"].default / 1000
    loop_lag: float = 0.0
    #: since when (monotonic) the event loop runs more than ``max_lag`` late (None: on time)
    lag_since: float | None = None
    #: since when the requests taken waited more than ``max_lag`` (None: the last one did not)
    _late_since: float | None = None
    #: the shed 503s, by (why: "queue", "late" or "turn"; a /v2 path): made at the first of
    #: each (this app's own dict, made at its first shed)
    _shed_responses: dict[tuple[str, bool], bytes] | None = None
    #: called with the path of each shed request (the metrics count them)
    on_shed: Callable[[str], None] = staticmethod(lambda path: None)
    #: called once per POST request with its path, its status (0: the client went away
    #: before an answer) and its seconds in the app, whatever answered it (the metrics)
    on_request: Callable[[str, int, float], None] = staticmethod(lambda path, s, t: None)
    #: the bearer token every path but ``open_paths`` and /metrics needs (None: no auth)
    api_key: str | None = None
    #: the paths that answer without the token (the probes, by default: settings.open_paths)
    open_paths: frozenset[str] = frozenset()

    def authorized(self, path: str, authorization: bytes | None) -> bool:
        """The one bearer-token check, on the request head before anything else (a wrong
        token is answered at once, not after a slow or never-ending body, and costs no
        in-flight slot), with the head's ``authorization`` value (:func:`_head`) for the
        route ``path`` (:func:`route_path`). /metrics has its own key (``metrics_api_key``,
        checked there)."""
        if self.api_key is None:
            return True
        if path in self.open_paths or path == "/metrics":
            return True
        return authorization is not None and bearer_ok(authorization.decode("latin-1"),
                                                       self.api_key)  # fmt: skip

    #: True while the server drains before stopping (serve/run.py): every answer then
    #: closes its connection, so that clients leave before the server closes them
    draining: Callable[[], bool] = staticmethod(lambda: False)

    async def __call__(self, scope, receive, send) -> None:
        if scope["type"] != "http":
            return await super().__call__(scope, receive, send)
        if self.draining():
            send = _closing(send)
        authorization, length = _head(scope)
        if scope["method"] != "POST":
            if not self.authorized(route_path(scope), authorization):
                return await send_unauthorized(send, route_path(scope))
            return await super().__call__(scope, receive, send)
        path = route_path(scope)
        t0 = time.perf_counter()
        status = 0  # what the request is counted under (0: the client went away first)
        try:
            if not self.authorized(path, authorization):
                status = await send_unauthorized(send, path)
                return
            try:  # the whole body first: a slow one waits here, holding no slot
                body = await self._body(length, receive, whole=RECEIVED in scope)
            except HTTPException as exc:
                status = await send_problem(send, exc.status_code, exc.detail, path=path)
                return
            except _Disconnected:
                return
            shed = self.saturated(others=self.holding, received=scope.get(RECEIVED))
            self.holding += 1
            try:
                if shed:
                    status = await self._shed(path, send, shed)
                    return
                self.in_flight += 1
                try:
                    handler = self.hot_routes.get(path)
                    if handler is not None:
                        status = await self._hot(handler, body, send)
                        return
                    answered = [0]  # the status FastAPI sends, even if it raises after
                    try:
                        await super().__call__(scope, _replay(body, receive),
                                               _noting_status(send, answered))  # fmt: skip
                    finally:
                        status = answered[0]
                finally:
                    self.in_flight -= 1
            finally:
                self.holding -= 1
        finally:
            self.on_request(path, status, time.perf_counter() - t0)

    async def _body(self, length: bytes | None, receive, whole: bool = False) -> bytes:
        """The body (``whole``: the server's protocol read it to its last byte before the
        app ran, so no deadline is armed for it: its ``asyncio.timeout`` cost about 10% of a
        single-observation ``/v1/act``)."""
        declared = 0 if length is None else _declared_length(length, self.max_body_bytes)
        timeout = None if whole else body_deadline(self.body_timeout, declared,
                                                   self.min_body_rate)  # fmt: skip
        return await _read_body(receive, self.max_body_bytes, timeout)

    async def watch_lag(self, interval: float = 0.005) -> None:
        """Measure how late the event loop wakes a sleeper (``loop_lag``): under overload the
        requests wait in the loop's queue before the app sees them, where ``in_flight`` cannot
        count them. Runs for the app's lifetime (started by the lifespan)."""
        loop = asyncio.get_running_loop()
        while True:
            t = loop.time()
            await asyncio.sleep(interval)
            self.loop_lag = max(0.0, loop.time() - t - interval)
            if self.loop_lag <= self.max_lag:
                self.lag_since = None
            elif self.lag_since is None:
                self.lag_since = time.monotonic()

    def saturated(self, others: int, received: float | None = None) -> str | None:
        """Why no request is taken now (None: one is): ``max_in_flight`` are worked on, or
        this one waited more than ``max_lag`` since its last byte came (``received``,
        monotonic; a client still sending its body is no load on the server, so slow clients
        never make the others shed) and the requests taken have waited that long for
        ``shed_after`` seconds, or, where the server gives no ``received``, the event loop
        runs late while ``others`` requests that hold their whole body are inside the app (a
        queue, not one slow call). Nothing is shed for its wait while the server drains (its
        clients are leaving; every request that came is answered)."""
        if self.in_flight >= self.max_in_flight:
            return f"{self.max_in_flight} requests in flight"
        if received is not None:
            now = time.monotonic()
            waited = now - received
            if waited <= self.max_lag or self.draining():
                self._late_since = None
                return None
            if self._late_since is None:
                self._late_since = now
            late = self._persists(self._late_since, now)
        else:
            waited = self.loop_lag
            late = waited > self.max_lag and others > 0
        return f"queued {waited * 1000:.0f} ms" if late else None

    def shed_now(self, path: str, whole: int, cost: float, unread: float = 0.0) -> bytes | None:
        """The whole 503 response (HTTP/1.1 bytes, keep-alive) for a POST to ``path`` whose
        head the server just parsed, or None to take it. ``whole``: the worker's requests
        read to their last byte and not yet answered (queued in the server or in the app),
        ``cost``: the worker's seconds per such request while they queue, ``unread``: how
        far into the event loop's turn the request was read, the least it waited unread
        (all three measured by :mod:`uaq_monitor.serve.protocol`). Shed when the queue is
        more work than ``max_lag`` (``whole`` times ``cost``: this one would wait longer
        than that), when the request waited more than ``max_turn`` unread (under an open
        loop the turn answers every connection that has a request, and the ones at its end
        waited the whole turn: without this bound a turn grows with the load), or while the
        event loop has run more than ``max_lag`` late for ``shed_after`` seconds with others
        waiting (a queue, not one stall); never while
        draining. Called by the protocol before it makes a task: a request shed here costs
        its parse and one write. Counted like every shed request."""
        if whole * cost > self.max_lag:
            why = "queue"
        elif unread > self.max_turn:
            why = "turn"
        elif whole >= 2 and self._persists(self.lag_since, time.monotonic()):
            why = "late"
        else:
            return None
        if self.draining():
            return None
        self.on_shed(path)
        self.on_request(path, 503, 0.0)
        key = (why, path == "/v2" or path.startswith("/v2/"))
        if self._shed_responses is None:
            self._shed_responses = {}
        response = self._shed_responses.get(key)
        if response is None:  # the same bytes every time: made once (6 at most)
            limit = f"{self.max_lag * 1000:g} ms"
            reason = {
                "queue": f"more than {limit} of requests queued",
                "late": f"the server runs more than {limit} late",
                "turn": f"the request waited more than {self.max_turn * 1000:g} ms before it "
                "was read",
            }[why]
            body = orjson.dumps(problem_body(path, overloaded(reason)))
            response = self._shed_responses[key] = json_response(503, body, RETRY_AFTER,
                                                                 close=False)  # fmt: skip
        return response

    def answer_now(self, path: str, authorization: bytes | None,
                   declared: int) -> HotHandler | None:  # fmt: skip
        """The hot handler that answers this POST in the server's protocol, once its body of
        ``declared`` bytes is whole, with no task and no ASGI messages (:meth:`respond_now`),
        or None: the request takes the app's path. Called by the protocol at the request's
        head, after :meth:`shed_now` took it. Only the plain case: a hot route, the right
        token, a body of at most :data:`FAST_BYTES` within the limit, no queue (no other
        POST inside the app, the event loop not late for ``shed_after``; else the app's
        path, whose slots and wait rules judge it), not draining. A request answered here
        is worked on at once: nothing waits between its parse and its answer."""
        handler = self.hot_routes.get(path)
        if (handler is None or declared > FAST_BYTES or declared > self.max_body_bytes
                or self.holding or self._persists(self.lag_since, time.monotonic())
                or self.draining()
                or not self.authorized(path, authorization)):  # fmt: skip
            return None
        return handler

    def respond_now(self, path: str, handler: HotHandler,
                    body: bytes) -> tuple[int, bytes, dict[str, str] | None]:  # fmt: skip
        """(status, JSON body, headers) of ``handler`` on ``body`` (:meth:`answer_now`):
        what ``_hot`` answers on the app's path, counted the same way."""
        t0 = time.perf_counter()
        status, out, headers = answer(handler, body)
        self.on_request(path, status, time.perf_counter() - t0)
        return status, out, headers

    def _persists(self, since: float | None, now: float) -> bool:
        """A wait over ``max_lag`` since ``since`` (None: not over it) has lasted
        ``shed_after``: the queue persists (both wait rules)."""
        return since is not None and now - since >= self.shed_after

    async def _shed(self, path: str, send, why: str) -> int:
        self.on_shed(path)
        detail = overloaded(why)
        return await send_problem(send, 503, detail, {"Retry-After": RETRY_AFTER_SECONDS},
                                  path=path)  # fmt: skip

    async def _hot(self, handler: HotHandler, body: bytes, send) -> int:
        if len(body) > THREAD_BYTES:  # parsing it would stall every other request
            status, out, headers = await asyncio.to_thread(answer, handler, body)
        else:
            status, out, headers = answer(handler, body)
        return await send_json(send, status, out, headers)


def answer(handler: HotHandler, body: bytes) -> tuple[int, bytes, dict[str, str] | None]:
    """(status, JSON body, headers) of a hot handler on ``body``: its answer, or the problem
    response of what it raised (the app's path and the protocol's alike)."""
    try:
        return 200, handler(body), None
    except Exception as exc:
        status, detail, headers = problem_of(exc)
        return status, json.dumps({"detail": detail}).encode(), headers


def _noting_status(send, answered: list[int]):
    """``send`` that notes the response's status in ``answered[0]``."""

    async def noting(message) -> None:
        if message["type"] == "http.response.start":
            answered[0] = message["status"]
        await send(message)

    return noting


def _closing(send):
    """``send`` with ``Connection: close`` on the response (uvicorn then closes the
    connection once the response is out)."""

    async def closing(message) -> None:
        if message["type"] == "http.response.start":
            headers = [*message.get("headers", ()), (b"connection", b"close")]
            message = {**message, "headers": headers}
        await send(message)

    return closing


def _replay(body: bytes, receive):
    """A ``receive`` that gives the body already read, then the connection's own messages
    (a disconnect), for the routes behind FastAPI."""
    sent = False

    async def replay():
        nonlocal sent
        if not sent:
            sent = True
            return {"type": "http.request", "body": body, "more_body": False}
        return await receive()

    return replay


class BodyLimit:
    """Reject bodies over ``max_bytes()`` (the served model's limit, which a reload may
    change) with 413, by Content-Length or while streaming: requests other than POST (whose
    bodies ``ServiceApp`` reads itself) that carry one."""

    def __init__(self, app, max_bytes: Callable[[], int], timeout: float = 10.0) -> None:
        self.app = app
        self._max_bytes = max_bytes
        self.timeout = timeout

    @property
    def max_bytes(self) -> int:
        return self._max_bytes()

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
        deadline = time.monotonic() + self.timeout

        async def limited():
            nonlocal seen
            try:
                msg = await asyncio.wait_for(receive(), max(0.0, deadline - time.monotonic()))
            except TimeoutError as exc:
                raise _TooSlow from exc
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
        except _TooSlow:
            return await send_problem(send, 408, "the request body did not arrive in time",
                                      path=route_path(scope))  # fmt: skip


class _TooLarge(Exception):
    pass


class _TooSlow(Exception):
    pass

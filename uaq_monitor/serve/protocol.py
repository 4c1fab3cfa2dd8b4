"""uvicorn's HTTP/1.1 protocol (httptools) with what the service needs of it and uvicorn
does not do: a deadline on the request head, problem bodies in JSON, and one write per
response (:class:`OneWrite`).

* **A deadline on the request head.** uvicorn bounds a keep-alive connection's idle time but
  not the time a client takes to send a request's head: a client writing one byte a second
  holds its connection (and a file descriptor) for ever. Here the head must be complete within
  ``head_timeout`` seconds of the connection's start or of a request's first byte; else the
  server answers 408 and closes the connection. The body has its own deadline in the app
  (``body_timeout_seconds``).
* **Deadlines on the worker's sweep, not a timer per request.** uvicorn arms a keep-alive
  timer after each response and cancels it at the next request's first byte; with the head
  deadline that was two timers made and dropped per request, 12% of a worker that sheds
  (py-spy under twice its capacity). Here each connection keeps its deadlines as times and
  one sweep per worker, every :data:`SWEEP_SECONDS` while it has connections, closes the
  idle ones and answers the slow heads: a deadline acts up to that late.
* **When a request was whole.** Each request's scope gets ``RECEIVED``, the monotonic time
  its last byte was parsed. Under overload requests wait inside the server (parsed, their
  task not yet run; pipelined behind another) where the app cannot count them; the app sheds
  one that waited longer than ``max_queue_ms`` (``ServiceApp.saturated``).
* **Shedding at the parse.** The worker counts its *whole* requests: read to their last
  byte and not yet answered (the queue in front of the app and the requests in it; a client
  still sending its body is not in it), and prices them: ``uaq_cost`` is the moving average
  of the time between two answers while others were queued (:data:`COST_EWMA`), so it holds
  everything a request costs the worker, its parse, task, decision and write, and the shed
  requests' work in between, not only the handler's time (120 of about 160 us a request
  under overload, measured with a counting shim). When a POST's head is parsed, the app
  says from the count and the price (``ServiceApp.shed_now``: the app owns the rule, the
  body and the counts) whether to answer it 503 at once, before any task is made, its
  body dropped. A POST whose request line opens a read is asked about from that line,
  before the parser sees it (``_shed_early``): shed, it is answered at once where the read
  holds exactly the whole request (its head, a Content-Length, no Transfer-Encoding, its
  body), else the parser frames it with the answer decided; anything else is judged at its
  head. A shed request costs its read and one write, less than a decision but not nothing.
  Only where no response is in progress on the connection (a pipelined request waits its
  turn and is judged by the app).
* **The wait unread.** Under an open loop every connection holds a request and each turn of
  the event loop reads and answers all that came: the requests read late in a turn waited
  the whole turn unread, where no count of queued requests sees them, and the turn grows
  with the load (at twice the capacity from 1,024 connections the accepted p99 was 70 to
  120 ms without a bound, about 40 ms with it: docs/results/service-overload-single.md).
  The gate also gets how far into the turn each POST
  was read (``uaq_turn``: the time of the turn's first POST, cleared by a callback the turn
  makes, which runs in the next), the least it waited; the app sheds past ``max_turn``.
* **The hot routes answered here.** A single-observation ``POST /v1/act`` or ``/v1/score``
  whose body comes whole with its head, to a worker with nothing queued, is answered by the
  protocol: the app says at the head whether it takes it (``ServiceApp.answer_now``: the
  token, the size, no queue, not draining) and makes the answer from the body
  (``respond_now``), counted as on the app's path; no task, no ASGI messages, no
  middleware (py-spy on ``uaq serve`` under wrk: uvicorn's request cycle and the ASGI
  wrapper took about 40% of the worker, the decision itself 19%). A body still on its way
  at the end of the read goes the app's path after all (``_demote``), with its deadline.
* **JSON 400s.** Malformed framing is answered by uvicorn itself, before the app, with
  ``text/plain`` "Invalid HTTP request received."; here the same status with the body every
  other error of the service has: ``{"detail": ...}``.

Without httptools (it is in the ``serve`` extra) uvicorn's default protocol runs, without
these; ``protocol_for`` says which.
"""

from __future__ import annotations

import functools
import http
import json
import logging
import math
import time

try:
    from uvicorn.protocols.http.httptools_impl import HttpToolsProtocol
except ImportError:  # httptools not installed: uvicorn's own choice (h11)
    HttpToolsProtocol = None  # type: ignore[assignment,misc]

#: The scope key of the monotonic time a request's last byte was parsed (see the module).
RECEIVED = "uaq.received"

#: How often a worker looks for connections past a deadline (idle keep-alive, slow head).
SWEEP_SECONDS = 0.25

#: The weight of each interval in the moving average of a queued request's cost (``uaq_cost``).
COST_EWMA = 0.05


def _status_line(status: int) -> bytes:
    try:
        phrase = http.HTTPStatus(status).phrase
    except ValueError:
        phrase = ""
    return f"{status} {phrase}".rstrip().encode("latin-1")


#: Status lines of the responses the protocol writes itself (made once each).
STATUS = {code: _status_line(code) for code in (200, 400, 401, 408, 409, 413, 422, 500, 503)}


def json_response(status: int, body: bytes, headers=(), close: bool = True) -> bytes:
    """A whole HTTP/1.1 response with a JSON ``body`` (``headers``: (name, value) bytes
    pairs), closing the connection unless ``close`` is False: what the protocol writes
    itself, before or without the app."""
    line = STATUS.get(status) or _status_line(status)
    head = [b"HTTP/1.1 " + line + b"\r\n"]
    head += [name + b": " + value + b"\r\n" for name, value in headers]
    head += [b"content-type: application/json\r\n", b"content-length: %d\r\n" % len(body)]
    if close:
        head.append(b"connection: close\r\n")
    return b"".join(head) + b"\r\n" + body


def problem_response(status: int, detail: str, default_headers=()) -> bytes:
    """A whole HTTP/1.1 response with a JSON problem body that closes the connection."""
    return json_response(status, json.dumps({"detail": detail}).encode(), default_headers)


class OneWrite:
    """A connection's transport whose writes within one turn of the event loop leave as one.

    uvicorn writes a response's head and its body with two calls, which on a small JSON
    answer are two system calls (py-spy on ``uaq serve`` under wrk: the head's write alone
    took 12% of the worker). Here the pieces are joined and written once at the end of the
    turn, or at once before a close. Everything else is the transport's own."""

    __slots__ = ("_transport", "_loop", "_pending")

    def __init__(self, transport, loop) -> None:
        self._transport = transport
        self._loop = loop
        self._pending: list[bytes] | None = None

    def write(self, data: bytes) -> None:
        if self._pending is None:
            self._pending = [data]
            self._loop.call_soon(self._flush)
        else:
            self._pending.append(data)

    def write_whole(self, data: bytes) -> None:
        """A whole response: written at once, unless writes of this turn wait (then after
        them, in order)."""
        if self._pending is None:
            if not self._transport.is_closing():
                self._transport.write(data)
        else:
            self._pending.append(data)

    def _flush(self) -> None:
        pending, self._pending = self._pending, None
        if pending and not self._transport.is_closing():
            self._transport.write(b"".join(pending))

    def close(self) -> None:
        self._flush()
        self._transport.close()

    def __getattr__(self, name: str):
        return getattr(self._transport, name)


if HttpToolsProtocol is not None:

    class GuardedHttpProtocol(HttpToolsProtocol):
        """uvicorn's httptools protocol with a request-head deadline, JSON 400s and a
        response's writes sent as one (:class:`OneWrite`)."""

        def __init__(self, *args, head_timeout: float = 10.0, **kwargs) -> None:
            super().__init__(*args, **kwargs)
            self.head_timeout = head_timeout
            self._head_due = math.inf  # loop time the request head must be whole by
            self._idle_due = math.inf  # loop time an idle keep-alive connection closes at
            self._shed: bytes | None = None  # the 503 of the request being shed
            self._in_message = False  # the parser holds part of a request
            self._gate = _gate_of(self.app)
            self._lane = _lane_of(self.app)  # the app's answer_now / respond_now, or None
            self._fast = None  # the hot handler answering the request being read here
            self._fast_path = ""  # ... its route
            self._fast_body: list[bytes] = []
            self._whole = 0  # this connection's whole requests not yet answered
            state = self.server_state
            if not hasattr(state, "uaq_whole"):  # the worker's (shared by its connections):
                state.uaq_whole = 0  # whole requests not yet answered
                state.uaq_cost = 0.0  # seconds of the worker's time per whole request
                state.uaq_busy_since = None  # the last answer that left others queued
                state.uaq_sweep = None  # the next sweep (a timer), None while none is due
                state.uaq_turn = None  # when this turn of the loop read its first POST

        def connection_made(self, transport) -> None:
            super().connection_made(transport)
            self.transport = OneWrite(transport, self.loop)
            self._head_due = self.loop.time() + self.head_timeout
            if self.server_state.uaq_sweep is None:
                _sweep(self.server_state, self.loop)

        def connection_lost(self, exc) -> None:
            self._head_due = self._idle_due = math.inf
            self.server_state.uaq_whole -= self._whole
            self._whole = 0
            super().connection_lost(exc)

        def data_received(self, data: bytes) -> None:
            self._idle_due = math.inf
            if (self._gate is not None and data[:5] == b"POST " and not self._in_message
                    and (self.cycle is None or self.cycle.response_complete)
                    and self._shed_early(data)):  # fmt: skip
                return
            super().data_received(data)
            if self._fast is not None:  # its body did not come whole with its head
                self._demote()

        def _demote(self) -> None:
            """A request :meth:`_take_fast` took whose body is still on its way goes the app's
            path after all, with what came of its body: there it holds no slot while the rest
            trickles in and gets its 408 at the body deadline."""
            chunks, self._fast, self._fast_body = self._fast_body, None, []
            HttpToolsProtocol.on_headers_complete(self)  # the cycle and its task, as uvicorn
            for chunk in chunks:
                HttpToolsProtocol.on_body(self, chunk)

        def _shed_early(self, data: bytes) -> bool:
            """Ask the gate about a POST from its request line, before the parser sees it.
            Where it sheds and ``data`` is exactly one whole HTTP/1.1 request (its head, one
            Content-Length, no Transfer-Encoding, that many bytes of body, nothing after),
            the 503 is written here and True returned; where it sheds a request framed
            otherwise, the parser gets it with the answer already decided (written at its
            end, :meth:`on_message_complete`). False: the parser gets ``data`` as it came."""
            line_end = data.find(b"\r\n")
            # "POST / HTTP/1.1" is the shortest request line (15 bytes)
            if line_end < 15 or not data.startswith(b" HTTP/1.1", line_end - 9):
                return False
            response = self._ask_gate(data[5 : line_end - 9])
            if response is None:
                return False
            end = data.find(b"\r\n\r\n")
            head = data[line_end : end + 2].lower()  # the header lines, each after a CRLF
            at = head.find(b"\r\ncontent-length:")
            value = head[at + 17 : head.find(b"\r\n", at + 2)].strip()
            if (end < 0 or at < 0 or b"\r\ntransfer-encoding:" in head
                    or head.find(b"\r\ncontent-length:", at + 1) >= 0
                    or not value.isdigit() or len(data) != end + 4 + int(value)):  # fmt: skip
                self._shed = response  # the parser frames it; the 503 goes at its end
                return False
            self._head_due = math.inf
            self.transport.write(response)
            at = head.find(b"\r\nconnection:")
            if at >= 0 and b"close" in head[at : head.find(b"\r\n", at + 2)]:
                self.transport.close()
            else:
                self.on_response_complete()  # keep-alive deadline, reading resumed
            return True

        def _ask_gate(self, target: bytes) -> bytes | None:
            """The gate's answer (the whole 503, or None) for a POST to ``target`` (the
            request line's, query and all), its path taken from under the root path."""
            path = target.partition(b"?")[0].decode("latin-1")
            if self.root_path and path.startswith(self.root_path):
                path = path[len(self.root_path) :]
            state = self.server_state
            now = time.perf_counter()
            if state.uaq_turn is None:  # the turn's first: the next turn starts afresh
                state.uaq_turn = now
                self.loop.call_soon(_end_turn, state)
            return self._gate(path, state.uaq_whole, state.uaq_cost, now - state.uaq_turn)

        def on_message_begin(self) -> None:
            self._in_message = True
            super().on_message_begin()
            if self._head_due == math.inf:  # a keep-alive connection's next request
                self._head_due = self.loop.time() + self.head_timeout

        def on_headers_complete(self) -> None:
            self._head_due = math.inf
            if self._shed is not None:  # decided from its request line (_shed_early)
                return
            if (self._gate is not None and self.parser.get_method() == b"POST"
                    and (self.cycle is None or self.cycle.response_complete)):  # fmt: skip
                self._shed = self._ask_gate(self.url)
                if self._shed is not None:
                    return  # no cycle: the body is parsed and dropped, the 503 goes at its end
                if self._lane is not None and self._take_fast():
                    return  # no cycle: the body is kept, the answer made at its end
            super().on_headers_complete()

        def _take_fast(self) -> bool:
            """Whether the app answers this POST here (``answer_now``), the plain case only:
            HTTP/1.1, one Content-Length, no Transfer-Encoding or Expect, a path without
            escapes, no access log (uvicorn writes its lines from the ASGI response: one
            is written where its logger has a handler and takes INFO)."""
            if self.parser.get_http_version() != "1.1" or (
                    self.access_log and self.access_logger.isEnabledFor(logging.INFO)):  # fmt: skip
                return False
            authorization = length = None
            for name, value in self.headers:
                if name == b"authorization":
                    if authorization is None:
                        authorization = value
                elif name == b"content-length":
                    if length is not None:
                        return False
                    length = value
                elif name in (b"transfer-encoding", b"expect"):
                    return False
            if length is None or not length.isdigit():
                return False
            path = self.url.partition(b"?")[0].decode("latin-1")
            if "%" in path:
                return False
            if self.root_path and path.startswith(self.root_path):
                path = path[len(self.root_path) :]
            self._fast = self._lane[0](path, authorization, int(length))
            if self._fast is None:
                return False
            self._fast_path, self._fast_body = path, []
            return True

        def on_body(self, body: bytes) -> None:
            if self._fast is not None:
                self._fast_body.append(body)
            elif self._shed is None:
                super().on_body(body)

        def on_message_complete(self) -> None:
            self._in_message = False
            if self._fast is not None:
                self._answer_fast()
                return
            if self._shed is not None:
                response, self._shed = self._shed, None
                self.transport.write(response)
                if self.parser.should_keep_alive():
                    self.on_response_complete()  # keep-alive deadline, reading resumed
                else:
                    self.transport.close()
                return
            self.scope[RECEIVED] = time.monotonic()  # this request's scope until the next
            if self.cycle is not None and not self.cycle.response_complete:
                # whole and waiting for its answer (one answered before its body ended, a 401
                # or a 413, is not: its response will not come again to count it off)
                self._whole += 1
                self.server_state.uaq_whole += 1
            super().on_message_complete()

        def _answer_fast(self) -> None:
            """The answer of the request :meth:`_take_fast` took, written here: uvicorn's
            default headers (server, date) as on the app's path, the connection kept or
            closed as the client and the server's connection age say."""
            handler, self._fast = self._fast, None
            body, self._fast_body = b"".join(self._fast_body), []
            status, out, headers = self._lane[1](self._fast_path, handler, body)
            # uvicorn's connection age limit (``deadline``: recent versions only)
            keep = self.parser.should_keep_alive() and (
                time.monotonic() < getattr(self, "deadline", math.inf)
            )
            extra = [] if not headers else [(k.lower().encode("latin-1"), v.encode("latin-1"))
                                            for k, v in headers.items()]  # fmt: skip
            if not self.transport.is_closing():
                head = [*self.server_state.default_headers, *extra]
                self.transport.write_whole(json_response(status, out, head, close=not keep))
            if keep:
                self.on_response_complete()  # keep-alive deadline, reading resumed
            else:
                self.transport.close()

        def on_response_complete(self) -> None:
            if self._whole:
                self._whole -= 1
                self._price(self.server_state)
            if self.pipeline or self.transport.is_closing():
                super().on_response_complete()  # a pipelined request starts, or none will
                return
            # uvicorn's, with the keep-alive deadline for the sweep instead of a timer
            self.server_state.total_requests += 1
            self._unset_keepalive_if_required()
            self.flow.resume_reading()
            self._idle_due = self.loop.time() + self.timeout_keep_alive

        def expire(self, now: float) -> None:
            """The sweep's check of this connection at loop time ``now``: an idle keep-alive
            connection past its deadline closes, a head past its deadline gets a 408."""
            if now >= self._idle_due:
                self._idle_due = math.inf
                self.timeout_keep_alive_handler()
            elif now >= self._head_due:
                self._head_too_slow()

        @staticmethod
        def _price(state) -> None:
            """One whole request answered: the time since the previous answer, if others
            were queued then (the worker was busy all along, not waiting for requests), is
            one sample of ``uaq_cost`` (the first sets it)."""
            state.uaq_whole -= 1
            now = time.perf_counter()
            if state.uaq_busy_since is not None:
                interval = now - state.uaq_busy_since
                cost = state.uaq_cost
                state.uaq_cost = interval if cost == 0.0 else cost + COST_EWMA * (interval - cost)
            state.uaq_busy_since = now if state.uaq_whole > 0 else None

        def send_400_response(self, msg: str) -> None:
            self._head_due = math.inf
            self._fast, self._fast_body = None, []
            self.transport.write(problem_response(400, msg, self.server_state.default_headers))
            self.transport.close()

        def _head_too_slow(self) -> None:
            self._head_due = math.inf
            if self.transport.is_closing():
                return
            if self.cycle is not None and not self.cycle.response_complete:
                # a pipelined head behind a response in progress: its time starts again
                self._head_due = self.loop.time() + self.head_timeout
                return
            detail = f"the request head did not arrive within {self.head_timeout:g} s"
            self.transport.write(problem_response(408, detail, self.server_state.default_headers))
            self.transport.close()


def _end_turn(state) -> None:
    """The loop's turn is over (a callback made in it runs in the next turn, before that
    turn's reads): the next POST read starts a new turn's clock."""
    state.uaq_turn = None


def _sweep(state, loop) -> None:
    """One sweep of a worker's connections (:meth:`GuardedHttpProtocol.expire`), the next one
    :data:`SWEEP_SECONDS` later while any remain (a connection made starts them again)."""
    now = loop.time()
    for conn in tuple(state.connections):
        expire = getattr(conn, "expire", None)
        if expire is not None:
            expire(now)
    more = bool(state.connections)
    state.uaq_sweep = loop.call_later(SWEEP_SECONDS, _sweep, state, loop) if more else None


def _gate_of(app):
    """The served app's ``shed_now`` (through the ASGI middleware uvicorn wraps around it,
    each holding the next as ``.app``), or None (another app: nothing is shed here)."""
    for _ in range(8):
        gate = getattr(app, "shed_now", None)
        if gate is not None:
            return gate
        app = getattr(app, "app", None)
    return None


def _lane_of(app):
    """The served app's ``(answer_now, respond_now)`` (found as :func:`_gate_of` finds its
    gate), or None: no request is answered in the protocol."""
    for _ in range(8):
        answer = getattr(app, "answer_now", None)
        if answer is not None:
            return answer, app.respond_now
        app = getattr(app, "app", None)
    return None


def server_parts() -> str:
    """What serves HTTP here, as ``uaq serve`` says at start-up: the parser and the event loop
    uvicorn runs (its fast parts where installed, else its pure-Python ones)."""
    import importlib.util

    parser = "httptools" if HttpToolsProtocol is not None else "h11 (httptools missing)"
    loop = "uvloop" if importlib.util.find_spec("uvloop") else "asyncio (uvloop missing)"
    return f"{parser} + {loop}"


def protocol_for(head_timeout: float):
    """What ``uvicorn.Config(http=...)`` gets: the guarded protocol bound to its deadline
    (picklable, for uvicorn's worker processes), or ``"auto"`` without httptools."""
    if HttpToolsProtocol is None:
        return "auto"
    return functools.partial(GuardedHttpProtocol, head_timeout=head_timeout)

"""uvicorn's HTTP/1.1 protocol (httptools) with what the service needs of it and uvicorn does
not do: a deadline on the request head, problem bodies in JSON, and load shedding before the
app.

* **A deadline on the request head.** uvicorn bounds a keep-alive connection's idle time but
  not the time a client takes to send a request's head: a client writing one byte a second
  holds its connection (and a file descriptor) for ever. Here the head must be complete within
  ``head_timeout`` seconds of the connection's start or of a request's first byte; else the
  server answers 408 and closes the connection. The body has its own deadline in the app
  (``body_timeout_seconds``).
* **JSON 400s.** Malformed framing is answered by uvicorn itself, before the app, with
  ``text/plain`` "Invalid HTTP request received."; here the same status with the body every
  other error of the service has: ``{"detail": ...}``.
* **Shedding before the app.** Under overload every request costs the event loop its ASGI
  task, its scope and its sends, a 503 nearly as much as a decision. Where the app says it
  is full (``ServiceApp.shed_early``, handed over in the lifespan state under
  :data:`EARLY_SHED`), a POST is answered here once its head is in, its body read and
  dropped, the connection kept: no task, no app. Only when no other request of the
  connection is in progress (pipelining keeps its order) and none waits for
  ``100-continue``.

Without httptools (it is in the ``serve`` extra) uvicorn's default protocol runs, without
these two; ``protocol_for`` says which.
"""

from __future__ import annotations

import functools
import json

try:
    from uvicorn.protocols.http.httptools_impl import HttpToolsProtocol
except ImportError:  # httptools not installed: uvicorn's own choice (h11)
    HttpToolsProtocol = None  # type: ignore[assignment,misc]

STATUS = {400: b"400 Bad Request", 408: b"408 Request Timeout"}
#: The lifespan state key of the app's ``shed_early(path) -> bytes | None``.
EARLY_SHED = "uaq.shed_early"


def problem_response(status: int, detail: str, default_headers=()) -> bytes:
    """A whole HTTP/1.1 response with a JSON problem body that closes the connection."""
    body = json.dumps({"detail": detail}).encode()
    head = [b"HTTP/1.1 " + STATUS[status] + b"\r\n"]
    head += [name + b": " + value + b"\r\n" for name, value in default_headers]
    head += [b"content-type: application/json\r\n",
             b"content-length: " + str(len(body)).encode() + b"\r\n",
             b"connection: close\r\n\r\n"]  # fmt: skip
    return b"".join(head) + body


if HttpToolsProtocol is not None:

    class GuardedHttpProtocol(HttpToolsProtocol):
        """uvicorn's httptools protocol with a request-head deadline and JSON 400s."""

        def __init__(self, *args, head_timeout: float = 10.0, **kwargs) -> None:
            super().__init__(*args, **kwargs)
            self.head_timeout = head_timeout
            self._head_timer = None
            self._shed: bytes | None = None  # the 503 of the request being dropped

        def connection_made(self, transport) -> None:
            super().connection_made(transport)
            self._arm_head_deadline()

        def connection_lost(self, exc) -> None:
            self._disarm_head_deadline()
            super().connection_lost(exc)

        def on_message_begin(self) -> None:
            super().on_message_begin()
            if self._head_timer is None:  # a keep-alive connection's next request
                self._arm_head_deadline()

        def on_headers_complete(self) -> None:
            self._disarm_head_deadline()
            shed_early = self.app_state.get(EARLY_SHED)
            if (shed_early is not None and not self.expect_100_continue
                    and (self.cycle is None or self.cycle.response_complete)
                    and self.parser.get_method() == b"POST"):  # fmt: skip
                self._shed = shed_early(self.url.split(b"?", 1)[0].decode("latin-1"))
                if self._shed is not None:
                    return
            super().on_headers_complete()

        def on_body(self, body: bytes) -> None:
            if self._shed is None:
                super().on_body(body)

        def on_message_complete(self) -> None:
            if self._shed is None:
                return super().on_message_complete()
            response, self._shed = self._shed, None
            self.transport.write(response)
            self.on_response_complete()  # keep-alive timer, flow control, as after any answer

        def send_400_response(self, msg: str) -> None:
            self._disarm_head_deadline()
            self.transport.write(problem_response(400, msg, self.server_state.default_headers))
            self.transport.close()

        def _arm_head_deadline(self) -> None:
            self._head_timer = self.loop.call_later(self.head_timeout, self._head_too_slow)

        def _disarm_head_deadline(self) -> None:
            if self._head_timer is not None:
                self._head_timer.cancel()
                self._head_timer = None

        def _head_too_slow(self) -> None:
            self._head_timer = None
            if self.transport.is_closing():
                return
            if self.cycle is not None and not self.cycle.response_complete:
                self._arm_head_deadline()  # a pipelined head behind a response in progress
                return
            detail = f"the request head did not arrive within {self.head_timeout:g} s"
            self.transport.write(problem_response(408, detail, self.server_state.default_headers))
            self.transport.close()


def protocol_for(head_timeout: float):
    """What ``uvicorn.Config(http=...)`` gets: the guarded protocol bound to its deadline
    (picklable, for uvicorn's worker processes), or ``"auto"`` without httptools."""
    if HttpToolsProtocol is None:
        return "auto"
    return functools.partial(GuardedHttpProtocol, head_timeout=head_timeout)

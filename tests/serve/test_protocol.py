"""The server's protocol answers a shed request itself, before the app: a real uvicorn server
on a loopback port with the guarded protocol and a small app that says when to shed."""

import json
import socket
import time

import pytest
from live_server import in_thread, read_response

pytest.importorskip("httptools")


class App:
    """An ASGI app with the protocol's hook: ``shedding`` says whether to shed."""

    def __init__(self) -> None:
        self.shedding = False
        self.called = []
        self.unread = []  # (path, unread) of each ask

    def shed_now(self, path: str, busy: int, cost: float, unread: float):
        self.unread.append((path, unread))
        if path == "/slow":  # a turn's costly answer: 30 ms of the worker's time here
            time.sleep(0.03)
        if path == "/hold" and unread == 0.0:  # the loop held while other requests come
            time.sleep(0.3)
        if not self.shedding:
            return None
        body = json.dumps({"detail": f"shed {path}"}).encode()
        return (b"HTTP/1.1 503 Service Unavailable\r\ncontent-length: %d\r\nretry-after: 1"
                b"\r\n\r\n%s" % (len(body), body))  # fmt: skip

    def answer_now(self, path: str, authorization, declared: int):
        """/slow is answered by the protocol (no task), as the service's hot routes are."""
        return (lambda body: b"ok") if path == "/slow" else None

    def respond_now(self, path: str, handler, body: bytes):
        return 200, handler(body), None

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return
        if scope["path"] == "/early":  # answered before its body is read (a 401, a 413)
            await send({"type": "http.response.start", "status": 401,
                        "headers": [(b"content-length", b"0")]})  # fmt: skip
            await send({"type": "http.response.body", "body": b""})
            return
        body = b""
        while True:
            m = await receive()
            body += m.get("body", b"")
            if not m.get("more_body"):
                break
        self.called.append((scope["path"], body))
        if scope["path"] == "/work":  # 20 ms of the worker's time, the loop held
            time.sleep(0.02)
        await send({"type": "http.response.start", "status": 200,
                    "headers": [(b"content-length", b"2")]})  # fmt: skip
        await send({"type": "http.response.body", "body": b"ok"})


@pytest.fixture
def served():
    app = App()
    with in_thread(app, lifespan="off") as (server, port):
        app.server = server
        yield app, port


def _post(path: str, body: bytes, close: bool = False) -> bytes:
    extra = b"Connection: close\r\n" if close else b""
    return (b"POST %s HTTP/1.1\r\nHost: x\r\n%sContent-Length: %d\r\n\r\n%s"
            % (path.encode(), extra, len(body), body))  # fmt: skip


def test_a_shed_request_is_answered_by_the_protocol_and_the_connection_goes_on(served):
    """With the app shedding, a POST gets the app's 503 bytes without reaching the app, its
    body dropped; on the same keep-alive connection the next request (shedding off) and a GET
    during shedding reach the app with their own bodies."""
    app, port = served
    with socket.create_connection(("127.0.0.1", port), timeout=5) as s:
        f = s.makefile("rb")
        app.shedding = True
        s.sendall(_post("/v1/act", b'{"observation": [1, 2]}'))
        status, headers, body = read_response(f)
        assert status == 503 and headers["retry-after"] == "1"
        assert json.loads(body) == {"detail": "shed /v1/act"}
        s.sendall(b"GET /healthz HTTP/1.1\r\nHost: x\r\n\r\n")  # not a POST: never shed here
        assert read_response(f)[0] == 200
        app.shedding = False
        s.sendall(_post("/v1/act", b"next"))
        assert read_response(f)[:1] == (200,)
    assert app.called == [("/healthz", b""), ("/v1/act", b"next")]
    assert app.server.server_state.uaq_whole == 0  # every whole request was answered


def test_a_shed_request_gets_its_503_whatever_its_framing(served):
    """A whole request in one read is shed from its bytes, anything else by the parser: a
    head and body in two reads, a chunked body, two requests pipelined in one read, a
    lower-case header, a query string. Each gets the 503 (two for the pipelined pair), none
    reaches the app, and the connection then serves the next request with its body."""
    app, port = served
    chunked = (b"POST /v1/act HTTP/1.1\r\nHost: x\r\nTransfer-Encoding: chunked\r\n\r\n"
               b"2\r\n{}\r\n0\r\n\r\n")  # fmt: skip
    lower = b"POST /v1/act?x=1 HTTP/1.1\r\nhost: x\r\ncontent-length: 2\r\n\r\n{}"
    whole = _post("/v1/act", b"{}")
    with socket.create_connection(("127.0.0.1", port), timeout=5) as s:
        f = s.makefile("rb")
        app.shedding = True
        for pieces, answers in (([whole], 1), ([whole[:-2], whole[-2:]], 1),
                                ([chunked], 1), ([whole + whole], 2), ([lower], 1)):  # fmt: skip
            for piece in pieces:
                s.sendall(piece)
                time.sleep(0.02)
            for _ in range(answers):
                status, _, body = read_response(f)
                assert (status, json.loads(body)) == (503, {"detail": "shed /v1/act"})
        app.shedding = False
        s.sendall(_post("/v1/act", b"next"))
        assert read_response(f)[:1] == (200,)
    assert app.called == [("/v1/act", b"next")]
    assert app.server.server_state.uaq_whole == 0


def test_the_worker_s_count_of_waiting_requests_comes_back_to_zero(served):
    """A request answered before its body ended (its body then arrives), pipelined requests
    and a connection closed with a request unanswered: the count of whole requests not yet
    answered, which the shedding reads, ends at 0 (a request counted and never counted off
    would make the worker shed for ever)."""
    app, port = served
    with socket.create_connection(("127.0.0.1", port), timeout=5) as s:
        f = s.makefile("rb")
        s.sendall(b"POST /early HTTP/1.1\r\nHost: x\r\nContent-Length: 10\r\n\r\n12345")
        assert read_response(f)[0] == 401
        time.sleep(0.05)
        try:
            s.sendall(b"67890")  # the rest of the body, after its answer
            s.sendall(_post("/v1/act", b"a") + _post("/v1/act", b"b"))  # pipelined
            got = [read_response(f)[0] for _ in range(2)]
        except (OSError, ValueError, IndexError):
            got = None  # the server closed the connection after the early answer: fine too
        assert got in (None, [200, 200])
    with socket.create_connection(("127.0.0.1", port), timeout=5) as s:
        s.sendall(b"POST /v1/act HTTP/1.1\r\nHost: x\r\nContent-Length: 5\r\n\r\n12")
    deadline = time.monotonic() + 1  # well inside the 5 s keep-alive: no idle close helps
    while app.server.server_state.uaq_whole != 0 and time.monotonic() < deadline:
        time.sleep(0.05)
    assert app.server.server_state.uaq_whole == 0


def test_a_shed_request_that_asked_to_close_gets_its_503_then_the_close(served):
    app, port = served
    app.shedding = True
    with socket.create_connection(("127.0.0.1", port), timeout=5) as s:
        s.sendall(_post("/v1/act", b"{}", close=True))
        f = s.makefile("rb")
        assert read_response(f)[0] == 503
        assert f.read() == b""  # closed by the server
    assert app.called == []


def test_the_gate_hears_how_long_a_request_waited_unread_in_its_turn(served):
    """Two requests that come while the loop is held are read in one turn and answered by
    the protocol: the one read second is told it waited at least the first one's 60 ms of
    the worker (two asks of 30 ms); a request alone in a later turn starts that turn's
    clock (0)."""
    app, port = served
    with (socket.create_connection(("127.0.0.1", port), timeout=5) as hold,
          socket.create_connection(("127.0.0.1", port), timeout=5) as a,
          socket.create_connection(("127.0.0.1", port), timeout=5) as b):  # fmt: skip
        time.sleep(0.1)  # all three accepted (libuv accepts one connection a turn)
        hold.sendall(_post("/hold", b"h"))
        time.sleep(0.1)  # the loop is inside /hold's ask for 0.3 s
        a.sendall(_post("/slow", b"a"))
        b.sendall(_post("/slow", b"b"))
        for s in (hold, a, b):
            assert read_response(s.makefile("rb"))[0] == 200
        pair = [u for path, u in app.unread if path == "/slow"]
        app.unread.clear()
        a.sendall(_post("/v1/act", b"alone"))
        assert read_response(a.makefile("rb"))[0] == 200
    assert len(pair) == 4 and max(pair) >= 0.06, pair  # two asks each (request line, head)
    alone = [u for path, u in app.unread if path == "/v1/act"]
    assert alone and alone[0] == 0.0 and max(alone) < 0.03, alone


def test_the_service_sheds_at_the_parse_a_full_queue_or_a_persisting_late_loop():
    """ServiceApp.shed_now, from the worker's whole requests not yet answered: None while
    they are at most max_queue_ms of work (their count times the cost of one) and the
    loop is on time, late for less than shed_after (a stall), or
    late with one request waiting (one slow call is no queue), and while draining; else
    the whole 503 with Retry-After and the reason, the V2 body on /v2, each counted; and a
    request read more than max_turn_ms into the loop's turn, whatever the queue."""
    from prometheus_client import generate_latest

    from uaq_monitor.serve import Settings, create_app

    app = create_app(Settings(max_queue_ms=20, max_turn_ms=30))  # no lifespan: no loop lag
    ms = 0.001  # 1 ms a request: 20 of them are the 20 ms of max_queue_ms
    full = 21
    assert app.shed_now("/v1/act", 20, ms) is None  # on time, not more than 20 ms of work
    assert app.shed_now("/v1/act", 0, ms, 0.029) is None  # read 29 ms into a turn
    turn = app.shed_now("/v1/act", 0, ms, 0.031).partition(b"\r\n\r\n")[2]
    assert json.loads(turn)["detail"] == (
        "overloaded: the request waited more than 30 ms before it was read; retry shortly"
    )
    head, _, body = app.shed_now("/v1/act", full, ms).partition(b"\r\n\r\n")
    assert head.startswith(b"HTTP/1.1 503") and b"retry-after: 1" in head
    assert b"content-length: %d" % len(body) in head
    assert json.loads(body)["detail"] == (
        "overloaded: more than 20 ms of requests queued; retry shortly"
    )
    app.lag_since = time.monotonic()  # late since now: not yet for shed_after
    assert app.shed_now("/v1/act", 10, ms) is None
    app.lag_since = time.monotonic() - 1.0
    assert app.shed_now("/v1/act", 1, ms) is None
    raw = app.shed_now("/v1/act", 10, ms)
    assert "runs more than 20 ms late" in json.loads(raw.partition(b"\r\n\r\n")[2])["detail"]
    v2 = app.shed_now("/v2/models/cartpole-energy-dqn/infer", 10, ms).partition(b"\r\n\r\n")[2]
    assert "overloaded" in json.loads(v2)["error"]
    app.state.uaq.draining = True
    assert app.shed_now("/v1/act", full, ms) is None
    assert app.shed_now("/v1/act", 0, ms, 1.0) is None
    text = generate_latest(app.state.uaq.metrics.registry).decode()
    shed = [line for line in text.splitlines() if line.startswith("uaq_requests_shed_total{")]
    assert any('endpoint="/v1/act"' in line and line.endswith(" 3.0") for line in shed), shed


def test_a_queued_request_is_priced_at_the_worker_s_time_between_answers():
    """uaq_cost, the price shedding puts on each whole request: the time between two answers
    while others were queued (the first sample sets it, then a moving average); an answer
    that leaves none queued starts no sample, so idle time is never priced."""
    from types import SimpleNamespace

    from uaq_monitor.serve.protocol import GuardedHttpProtocol

    state = SimpleNamespace(uaq_whole=2, uaq_cost=0.0, uaq_busy_since=None)
    GuardedHttpProtocol._price(state)  # one of two answered: the other waits
    assert state.uaq_whole == 1 and state.uaq_cost == 0.0 and state.uaq_busy_since is not None
    time.sleep(0.01)
    GuardedHttpProtocol._price(state)  # the second, 10 ms of work later: none left
    assert 0.009 < state.uaq_cost < 0.05 and state.uaq_busy_since is None
    first = state.uaq_cost
    state.uaq_whole = 1
    time.sleep(0.05)  # idle: nothing was queued
    GuardedHttpProtocol._price(state)
    assert state.uaq_cost == first


def test_requests_queued_behind_each_other_price_their_work_a_slow_body_nothing(served):
    """On a real server: a body that takes 0.3 s to arrive, alone, prices nothing (its
    client's slowness is no work of the worker's); four requests of 20 ms of work each sent
    at once on four open connections price the queue at about 20 ms."""
    app, port = served
    state = app.server.server_state
    with socket.create_connection(("127.0.0.1", port), timeout=5) as s:
        s.sendall(b"POST /v1/act HTTP/1.1\r\nHost: x\r\nContent-Length: 4\r\n\r\nab")
        time.sleep(0.3)
        s.sendall(b"cd")
        assert read_response(s.makefile("rb"))[0] == 200
    assert state.uaq_cost == 0.0
    conns = [socket.create_connection(("127.0.0.1", port), timeout=5) for _ in range(4)]
    time.sleep(0.2)  # all four accepted before any request is sent
    try:
        for c in conns:
            c.sendall(_post("/work", b"x"))
        assert [read_response(c.makefile("rb"))[0] for c in conns] == [200] * 4
    finally:
        for c in conns:
            c.close()
    assert 0.015 < state.uaq_cost < 0.1, state.uaq_cost

"""Single-observation requests to the hot routes are answered in the server's protocol
(``ServiceApp.answer_now``), with no task and no ASGI messages: the same answers as the
app's path, the same counts, the same token check, the connection kept or closed alike.
A real uvicorn server on a loopback port with the guarded protocol and the service's app."""

import json
import socket
import time

import pytest
from live_server import in_thread, read_response

pytest.importorskip("httptools")

OBS = b'{"observation": [0.0, 0.1, 0.0, 0.0]}'
BAD = b'{"observation": [0.0, 0.1, 0.0]}'


@pytest.fixture
def served():
    from uaq_monitor.serve.app import create_app
    from uaq_monitor.serve.settings import Settings

    app = create_app(Settings(api_key="k"))
    lane = []  # the routes the protocol answered
    respond = app.respond_now

    def spy(path, handler, body):
        lane.append(path)
        return respond(path, handler, body)

    app.respond_now = spy
    with in_thread(app, access_log=False) as (_, port):  # uaq serve's default: no access log
        yield app, port, lane


def _post(path: str, body: bytes, token: bytes = b"k", close: bool = False) -> bytes:
    extra = b"Connection: close\r\n" if close else b""
    head = b"POST %s HTTP/1.1\r\nHost: x\r\nAuthorization: Bearer %s\r\n" % (path.encode(), token)
    return head + extra + b"Content-Length: %d\r\n\r\n%s" % (len(body), body)


def _in_app(body: bytes, path: str = "/v1/act") -> tuple[int, bytes]:
    """The same request through the app's own path (no protocol: an ASGI client)."""
    from fastapi.testclient import TestClient

    from uaq_monitor.serve.app import create_app
    from uaq_monitor.serve.settings import Settings

    with TestClient(create_app(Settings(api_key="k"))) as c:
        r = c.post(path, content=body, headers={"Authorization": "Bearer k"})
        return r.status_code, r.content


def test_the_protocol_answers_as_the_app_does_and_counts_alike(served):
    app, port, lane = served
    previous = json.loads(_in_app(OBS)[1])["decisions"][0]
    step = json.dumps({"observation": [0.01, 0.2, -0.01, -0.3], "previous": {
        "observation": [0.0, 0.1, 0.0, 0.0], "action": previous["action"],
        "cusum": previous["cusum"]}}).encode()  # fmt: skip
    bodies = [("/v1/act", OBS), ("/v1/act", BAD), ("/v1/act", step), ("/v1/score", OBS)]
    expected = [_in_app(body, path) for path, body in bodies]
    with socket.create_connection(("127.0.0.1", port), timeout=10) as s:
        f = s.makefile("rb")
        for (path, body), want in zip(bodies, expected, strict=True):
            s.sendall(_post(path, body))
            status, headers, got = read_response(f)
            assert (status, got) == want, (path, body)
            assert headers["content-type"] == "application/json" and "date" in headers
    assert lane == [p for p, _ in bodies]  # every one answered by the protocol
    counts = app.state.uaq.metrics.requests
    assert counts.labels("/v1/act", "200")._value.get() == 2
    assert counts.labels("/v1/act", "422")._value.get() == 1
    assert counts.labels("/v1/score", "200")._value.get() == 1


def test_pipelined_requests_are_answered_in_order_and_a_close_is_honoured(served):
    _, port, lane = served
    with socket.create_connection(("127.0.0.1", port), timeout=10) as s:
        f = s.makefile("rb")
        s.sendall(_post("/v1/act", OBS) + _post("/v1/act", BAD) + _post("/v1/act", OBS, close=True))
        answers = [read_response(f) for _ in range(3)]
        assert [a[0] for a in answers] == [200, 422, 200]
        assert answers[2][1]["connection"] == "close" and "connection" not in answers[0][1]
        assert f.read() == b""  # the server closed the connection after the third
    assert lane == ["/v1/act"] * 3


def test_a_body_that_does_not_come_with_its_head_takes_the_apps_path(served):
    # the protocol answers only what came whole in one read; the rest goes where the body
    # deadline and the slots are (a slow body: tests/serve/test_overload.py)
    _, port, lane = served
    want = _in_app(OBS)
    with socket.create_connection(("127.0.0.1", port), timeout=10) as s:
        f = s.makefile("rb")
        request = _post("/v1/act", OBS)
        s.sendall(request[:-20])
        time.sleep(0.2)
        s.sendall(request[-20:])
        status, _, body = read_response(f)
        assert (status, body) == want
        s.sendall(request)  # whole: the protocol's again
        assert read_response(f)[0] == 200
    assert lane == ["/v1/act"]


def test_a_wrong_token_or_another_route_takes_the_apps_path(served):
    _, port, lane = served
    with socket.create_connection(("127.0.0.1", port), timeout=10) as s:
        f = s.makefile("rb")
        s.sendall(_post("/v1/act", OBS, token=b"nope"))
        status, headers, body = read_response(f)
        assert status == 401 and headers["www-authenticate"] == "Bearer"
        s.sendall(_post("/admin/reload", b"{}"))  # not a hot route: FastAPI's (404: off)
        assert read_response(f)[0] == 404
    assert lane == []


def test_the_protocol_answers_only_where_nothing_queues():
    from uaq_monitor.serve.app import create_app
    from uaq_monitor.serve.asgi import FAST_BYTES
    from uaq_monitor.serve.settings import Settings

    app = create_app(Settings())
    assert app.answer_now("/v1/act", None, 40) is app.hot_routes["/v1/act"]
    assert app.answer_now("/v1/models", None, 40) is None  # not a hot route
    assert app.answer_now("/v1/act", None, FAST_BYTES + 1) is None  # a batch: the app's path
    app.holding = 1  # another POST inside the app: its slots and wait rules judge this one
    assert app.answer_now("/v1/act", None, 40) is None
    app.holding, app.lag_since = 0, time.monotonic()  # the event loop runs late ...
    assert app.answer_now("/v1/act", None, 40) is not None  # ... once: a stall, not a queue
    app.lag_since -= app.shed_after  # ... for shed_after: a queue
    assert app.answer_now("/v1/act", None, 40) is None
    app.lag_since, app.draining = None, lambda: True  # draining: answers close connections
    assert app.answer_now("/v1/act", None, 40) is None

"""Overload and slow clients against a real `uaq serve`: requests beyond max_in_flight get a
fast 503 with Retry-After, and a body that never arrives gets 408 instead of a held request."""

import json
import socket
import time

import pytest
from live_server import request, start, stop

OBS = json.dumps({"observation": [0.0, 0.1, 0.0, 0.0]}).encode()


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    env = {"UAQ_MAX_IN_FLIGHT": "1", "UAQ_BODY_TIMEOUT_SECONDS": "1"}
    proc, base = start(tmp_path_factory.mktemp("overload"), env=env)
    yield base
    stop(proc)


def _half_sent(base: str, path: str) -> socket.socket:
    """A POST that declares 100 body bytes and sends 10: it holds its slot until the deadline."""
    host, port = base.removeprefix("http://").split(":")
    s = socket.create_connection((host, int(port)), timeout=5)
    s.sendall(f"POST {path} HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
              "Content-Length: 100\r\n\r\n{\"observat".encode())  # fmt: skip
    return s


def _response(s: socket.socket) -> tuple[int, dict[str, str], bytes]:
    data = b""
    while b"\r\n\r\n" not in data:
        data += s.recv(65536)
    head, _, body = data.partition(b"\r\n\r\n")
    lines = head.decode().split("\r\n")
    headers = {k.lower(): v for k, v in (line.split(": ", 1) for line in lines[1:])}
    while len(body) < int(headers["content-length"]):
        body += s.recv(65536)
    return int(lines[0].split()[1]), headers, body


def _until_shed(send):
    """``send()`` until it is shed: the half-sent request takes a moment to enter the app
    (it holds the slot for 1 s)."""
    for _ in range(20):
        t0 = time.perf_counter()
        status, *rest = send()
        if status == 503:
            return time.perf_counter() - t0, rest
        assert status == 200
        time.sleep(0.02)
    raise AssertionError("never shed")


def test_a_full_server_sheds_fast_and_a_stalled_body_times_out(server):
    slow = _half_sent(server, "/v1/act")
    took, (body,) = _until_shed(lambda: request(server + "/v1/act", json.loads(OBS)))
    assert "overloaded" in json.loads(body)["detail"]
    assert took < 0.5  # answered at once, not queued
    status, headers, body = _response(slow)  # the body deadline (1 s) ends the slow one
    assert status == 408 and headers["content-type"] == "application/json"
    slow.close()
    assert request(server + "/v1/act", json.loads(OBS))[0] == 200  # the slot is free again
    text = request(server + "/metrics")[1]
    assert 'uaq_requests_shed_total{endpoint="/v1/act"} 1.0' in text


def test_retry_after_and_the_v2_error_body_when_shedding(server):
    slow = _half_sent(server, "/v2/models/cartpole-energy-dqn/infer")
    host, port = server.removeprefix("http://").split(":")
    body = json.dumps({"inputs": [{"name": "obs", "shape": [1, 4], "datatype": "FP32",
                                   "data": [0, 0, 0, 0]}]}).encode()  # fmt: skip

    def send():
        with socket.create_connection((host, int(port)), timeout=5) as s:
            s.sendall(b"POST /v2/models/cartpole-energy-dqn/infer HTTP/1.1\r\nHost: x\r\n"
                      b"Content-Length: %d\r\n\r\n%s" % (len(body), body))  # fmt: skip
            return _response(s)

    _, (headers, raw) = _until_shed(send)
    assert headers["retry-after"] == "1" and "overloaded" in json.loads(raw)["error"]
    status, _, raw = _response(slow)
    assert status == 408 and "did not arrive in time" in json.loads(raw)["error"]
    slow.close()

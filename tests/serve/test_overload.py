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


#: 1,024 observations in long decimals: over 64 KiB, so parsed in a worker thread while the
#: event loop takes the next requests (a smaller body is answered before the next is read)
BATCH = json.dumps(
    {
        "observations": [
            [0.012345678901234, 0.112345678901234, 0.012345678901234, 0.012345678901234]
        ]
        * 1024
    }
).encode()


def _flood(send, clients: int = 16, each: int = 10, rounds: int = 5) -> list:
    """``send()`` from ``clients`` threads at once, ``each`` times, (status, seconds, rest)
    each; again (at most ``rounds`` times) until something was shed."""
    from concurrent.futures import ThreadPoolExecutor

    def one(_):
        t0 = time.perf_counter()
        status, *rest = send()
        return status, time.perf_counter() - t0, rest

    results = []
    with ThreadPoolExecutor(clients) as pool:
        for _ in range(rounds):
            results += pool.map(one, range(clients * each))
            if any(status == 503 for status, _, _ in results):
                break
    return results


def test_a_slow_body_holds_no_slot_and_times_out(server):
    """A POST that declares 100 bytes and sends 10 waits for its body outside the in-flight
    slots: with max_in_flight 1 the other clients are served meanwhile, and the slow one
    gets 408 at the body deadline (1 s)."""
    slow = _half_sent(server, "/v1/act")
    statuses = [request(server + "/v1/act", json.loads(OBS))[0] for _ in range(20)]
    assert statuses == [200] * 20
    status, headers, body = _response(slow)
    assert status == 408 and headers["content-type"] == "application/json"
    assert "did not arrive in time" in json.loads(body)["detail"]
    slow.close()


def test_a_full_server_sheds_fast(server):
    """Concurrent 1,024-observation requests against max_in_flight 1: the ones that find the
    slot taken get 503 at once, with Retry-After and a reason, and are counted."""
    host, port = server.removeprefix("http://").split(":")

    def send():
        with socket.create_connection((host, int(port)), timeout=10) as s:
            s.sendall(b"POST /v1/act HTTP/1.1\r\nHost: x\r\nContent-Length: %d\r\n\r\n%s"
                      % (len(BATCH), BATCH))  # fmt: skip
            return _response(s)

    results = _flood(send)
    shed = [(took, rest) for status, took, rest in results if status == 503]
    assert {status for status, _, _ in results} <= {200, 503}
    assert shed, "nothing was shed"
    headers, raw = shed[0][1]
    assert headers["retry-after"] == "1" and "overloaded" in json.loads(raw)["detail"]
    text = request(server + "/metrics")[1]
    counted = [line for line in text.splitlines()
               if line.startswith('uaq_requests_shed_total{endpoint="/v1/act"}')]  # fmt: skip
    assert float(counted[0].split()[-1]) >= len(shed)


def test_the_v2_error_body_when_shedding(server):
    host, port = server.removeprefix("http://").split(":")
    body = json.dumps({"inputs": [{"name": "obs", "shape": [1024, 4], "datatype": "FP32",
                                   "data": [0.0, 0.1, 0.0, 0.0] * 1024}]}).encode()  # fmt: skip

    def send():
        with socket.create_connection((host, int(port)), timeout=10) as s:
            s.sendall(b"POST /v2/models/cartpole-energy-dqn/infer HTTP/1.1\r\nHost: x\r\n"
                      b"Content-Length: %d\r\n\r\n%s" % (len(body), body))  # fmt: skip
            return _response(s)

    shed = [rest for status, _, rest in _flood(send) if status == 503]
    assert shed, "nothing was shed"
    headers, raw = shed[0]
    assert headers["retry-after"] == "1" and "overloaded" in json.loads(raw)["error"]


def test_five_hundred_slow_bodies_leave_a_light_client_served(tmp_path):
    """500 connections each declaring 1,000 body bytes and sending 9 (what shut everyone out
    when a request took its slot before its body): with 4 slots, a light client's 200
    requests beside them are all answered 200, none shed."""
    proc, base = start(tmp_path, env={"UAQ_MAX_IN_FLIGHT": "4", "UAQ_BODY_TIMEOUT_SECONDS": "30"})
    host, port = base.removeprefix("http://").split(":")
    slow = []
    try:
        for _ in range(500):
            s = socket.create_connection((host, int(port)), timeout=10)
            s.sendall(b"POST /v1/act HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
                      b"Content-Length: 1000\r\n\r\n{\"observ")  # fmt: skip
            slow.append(s)
        statuses = [request(base + "/v1/act", json.loads(OBS))[0] for _ in range(200)]
        assert statuses.count(503) == 0 and statuses == [200] * 200
        text = request(base + "/metrics")[1]
        shed = [line for line in text.splitlines()
                if line.startswith('uaq_requests_shed_total{endpoint="/v1/act"}')]  # fmt: skip
        assert not shed or float(shed[0].split()[-1]) == 0
    finally:
        for s in slow:
            s.close()
        stop(proc)


def _responses(f, n: int) -> list[tuple[int, dict[str, str], bytes]]:
    """``n`` responses read in order from a connection's file ``f`` (pipelined answers)."""
    out = []
    for _ in range(n):
        status = int(f.readline().split()[1])
        headers = {}
        while (line := f.readline()) not in (b"\r\n", b""):
            k, v = line.decode().rstrip("\r\n").split(": ", 1)
            headers[k.lower()] = v
        out.append((status, headers, f.read(int(headers["content-length"]))))
    return out


#: Pipelined requests: at about 25 us each, 300 ms of the worker's time, more than
#: shed_after's 100 ms on a machine several times faster than the one that measured it.
N_PIPELINED = 12_000


@pytest.mark.parametrize(
    ("env", "reason"),
    [
        ({}, "the request waited more than 20 ms before it was read"),
        ({"UAQ_MAX_TURN_MS": "1e9"}, "queued"),
    ],
    ids=["turn", "queue"],
)
def test_a_queue_of_small_requests_is_shed_by_its_wait(tmp_path, env, reason):
    """12,000 single-observation requests pipelined on one connection queue inside the server
    (parsed together, each run after the one before it; together far more than the default
    max_queue_ms of work): the first is served, and the others that waited too long are
    answered 503 with Retry-After and the reason, in order, none lost: with the defaults
    those parsed more than max_turn_ms (20) into the loop's turn that read them; without
    that bound, once the requests taken have waited longer than max_queue_ms for 100 ms (a
    queue that persists), the others that waited that long. (Before the wait was
    measured, the only queue signal was the loop's lag beside another request inside the
    app, which a queue of requests decided without yielding never shows: all were served,
    the last after the whole queue; 3,000 of them took less than the 100 ms on a faster
    machine.)"""
    proc, base = start(tmp_path, env=env)
    try:
        host, port = base.removeprefix("http://").split(":")
        one = (b"POST /v1/act HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
               b"Content-Length: %d\r\n\r\n%s" % (len(OBS), OBS))  # fmt: skip
        with socket.create_connection((host, int(port)), timeout=10) as s:
            s.sendall(one * N_PIPELINED)
            answers = _responses(s.makefile("rb"), N_PIPELINED)
        statuses = [status for status, _, _ in answers]
        assert set(statuses) <= {200, 503} and statuses[0] == 200
        shed = [(h, body) for status, h, body in answers if status == 503]
        assert len(shed) >= 100, statuses
        assert all(h["retry-after"] == "1" for h, _ in shed)
        assert reason in json.loads(shed[0][1])["detail"]
    finally:
        stop(proc)

"""The hot routes (/v1/act, /v1/score) answered ahead of FastAPI's stack: body parsing, the
fast observation conversion, bulk histogram updates, and problem responses."""

import json
import logging

import numpy as np
import pytest
from fastapi.testclient import TestClient
from hypothesis import given, settings
from hypothesis import strategies as st
from prometheus_client import CollectorRegistry, Histogram

from uaq_monitor.errors import ObservationError
from uaq_monitor.serve import Settings, create_app
from uaq_monitor.serve.metrics import observe_many
from uaq_monitor.serve.schemas import ActParser, parse_act, to_array

ID = [0.0, 0.1, 0.0, 0.0]
JSON_ATOMS = st.one_of(
    st.none(), st.booleans(), st.integers(-(10**400), 10**400), st.text(max_size=2),
    st.floats(allow_nan=True, allow_infinity=True, width=64),
)  # fmt: skip
JSON_VALUES = st.recursive(JSON_ATOMS, lambda kids: st.lists(kids, max_size=5), max_leaves=30)


def _outcome(f, *args):
    try:
        return f(*args)
    except ObservationError as exc:
        return exc


@given(value=JSON_VALUES, batched=st.booleans(), width=st.integers(0, 4))
@settings(max_examples=400, deadline=None)
def test_the_pydantic_parser_agrees_with_the_hand_written_reading(value, batched, width):
    """For any JSON value as the observation(s): the same float64 array (NaN where null, inf
    beyond float64; the Guard tells float32 overflow apart) or an ObservationError with the
    hand-written message; one observation whose numbers all fit float32 comes as float32
    (the model's type), the same numbers rounded as the Guard would."""
    shape = (width,)
    raw = json.dumps({"observations" if batched else "observation": value}).encode()
    parsed = _outcome(ActParser(shape, 10**6, None, act=False).parse, raw)

    def hand(raw):
        value, is_batch, _ = parse_act(raw)
        return to_array(value, shape, is_batch)

    exact = _outcome(hand, raw)
    if isinstance(exact, Exception):
        assert isinstance(parsed, ObservationError) and str(parsed) == str(exact)
    else:
        got, got_batched, prev = parsed
        assert got_batched == batched and prev is None
        assert got.shape == exact.shape
        fits = not batched and bool((np.abs(exact) <= np.finfo(np.float32).max).all())
        want = exact.astype(np.float32) if fits else exact  # NaN fails `fits`: float64
        assert got.dtype == want.dtype
        np.testing.assert_array_equal(got, want)  # NaN == NaN here


def test_numbers_beyond_float32_have_their_own_reason():
    with TestClient(create_app(Settings(fallback_action=0, on_ood="fallback"))) as c:
        raw = b'{"observations": [[1e39, 0, 0, 0], [%d, 0, 0, 0]]}' % 10**400
        r = c.post("/v1/act", content=raw, headers={"content-type": "application/json"})
        assert r.status_code == 200
        # finite in JSON, beyond float32: its own reason; beyond float64 too: not finite
        reasons = [d["reason"] for d in r.json()["decisions"]]
        assert reasons == ["float32_overflow", "non_finite_observation"]


@pytest.mark.parametrize(
    ("raw", "message"),
    [
        (b"[1, 2]", "JSON object"),
        (b"[" * 100_000, "malformed JSON"),
        (b"\xff\xfe\x00", "malformed JSON"),
        (b'{"observation": 5}', "nested list"),
        (b'{"observations": {"a": 1}}', "nested list"),
    ],
)
def test_bodies_that_are_not_act_requests_are_422(raw, message):
    with TestClient(create_app(Settings())) as c:
        for path in ("/v1/act", "/v1/score"):
            r = c.post(path, content=raw, headers={"content-type": "application/json"})
            assert r.status_code == 422 and message in r.json()["detail"], r.text


def test_an_unexpected_error_is_a_logged_json_500_and_the_app_keeps_serving(caplog):
    app = create_app(Settings())

    def broken(body):
        raise RuntimeError("boom")

    act = app.hot_routes["/v1/act"]
    app.hot_routes["/v1/act"] = broken
    with TestClient(app, raise_server_exceptions=False) as c, caplog.at_level(logging.ERROR):
        r = c.post("/v1/act", json={"observation": ID})
        assert r.status_code == 500 and r.json() == {"detail": "internal server error"}
        assert "boom" in caplog.text
        app.hot_routes["/v1/act"] = act
        assert c.post("/v1/act", json={"observation": ID}).status_code == 200


def test_other_methods_and_paths_still_reach_fastapi():
    with TestClient(create_app(Settings())) as c:
        assert c.get("/v1/act").status_code == 405
        r = c.post("/v1/act/", json={"observation": ID}, follow_redirects=False)
        assert r.status_code == 307  # FastAPI's slash redirect
        assert c.post("/v1/score", json={"observation": ID}).status_code == 200


def test_hot_routes_under_a_root_path():
    with TestClient(create_app(Settings()), root_path="/monitor") as c:
        r = c.post("/monitor/v1/act", json={"observation": ID})
        assert r.status_code == 200 and r.json()["decisions"][0]["in_distribution"]


def test_bulk_histogram_update_equals_one_observe_per_value():
    edges = (-3.0, -1.0, 0.0, 0.5, 2.0)
    values = np.array([-5.0, -3.0, -2.9, -1.0, 0.0, 0.25, 0.5, 0.5001, 2.0, 7.0, 1e9])
    reg_a, reg_b = CollectorRegistry(), CollectorRegistry()
    a = Histogram("e", "e", buckets=edges, registry=reg_a)
    b = Histogram("e", "e", buckets=edges, registry=reg_b)
    for v in values:
        a.observe(float(v))
    observe_many(b, values)
    observe_many(b, values[:0])

    def samples(reg):
        return [(s.name, s.labels, s.value) for m in reg.collect() for s in m.samples
                if not s.name.endswith("_created")]  # fmt: skip

    assert samples(reg_a) == samples(reg_b)


def test_batch_decisions_match_single_ones():
    rng = np.random.default_rng(0)
    obs = rng.normal(size=(64, 4)) * rng.choice([0.01, 5.0], (64, 1))
    with TestClient(create_app(Settings(fallback_action=0, on_ood="fallback"))) as c:
        batch = c.post("/v1/act", json={"observations": obs.tolist()}).json()["decisions"]
        singles = [c.post("/v1/act", json={"observation": o}).json()["decisions"][0]
                   for o in obs.tolist()]  # fmt: skip
        assert {d["in_distribution"] for d in batch} == {True, False}  # both kinds present
        for d, s in zip(batch, singles, strict=True):
            # a single observation is a stream: its fields come on top of the decision's
            assert set(s) - set(d) <= {"transition_score", "observer_score", "whiteness",
                                       "change", "estimate", "innovations", "difference",
                                       "alarm", "cusum"}  # fmt: skip
            assert d.keys() <= s.keys() and d["reason"] == s["reason"]
            assert d["action"] == s["action"] and d["energy"] == pytest.approx(s["energy"], 1e-5)
        scores = c.post("/v1/score", json={"observations": obs.tolist()}).json()["energies"]
        assert scores == pytest.approx([d["energy"] for d in batch], rel=1e-6)
        assert json.loads(json.dumps(batch)) == batch


def test_a_chunked_body_over_the_limit_is_413_while_streaming():
    with TestClient(create_app(Settings(max_body_bytes=4096))) as c:

        def chunks():  # no Content-Length: the limit applies while reading
            yield b'{"observations": ['
            for _ in range(400):
                yield b"[0.0, 0.1, 0.0, 0.0],"
            yield b"[0, 0, 0, 0]]}"

        r = c.post("/v1/act", content=chunks(), headers={"content-type": "application/json"})
        assert r.status_code == 413 and r.json()["detail"] == "body exceeds 4096 bytes"
        assert c.post("/v1/act", json={"observation": ID}).status_code == 200


def test_a_large_body_gets_time_in_proportion_to_its_size():
    """The body deadline is body_timeout + declared bytes / min_body_rate: 500 bytes sent
    100 at a time, 0.1 s apart, pass with a 0.2 s timeout at 1,000 B/s (0.7 s allowed) and
    get 408 where the rate allows nothing extra."""
    import asyncio

    from uaq_monitor.serve.asgi import body_deadline

    assert body_deadline(10.0, 16 * 2**20, 2**20) == 26.0
    assert body_deadline(10.0, 0, 2**20) == 10.0
    body = json.dumps({"observation": ID}).encode().ljust(500)  # JSON: trailing blanks

    def status_with(min_rate: float) -> int:
        app = create_app(Settings(body_timeout_seconds=0.2, min_body_rate=min_rate))
        chunks = [body[i : i + 100] for i in range(0, 500, 100)]
        sent = []

        async def receive():
            await asyncio.sleep(0.1)
            chunk = chunks.pop(0)
            return {"type": "http.request", "body": chunk, "more_body": bool(chunks)}

        async def send(message):
            sent.append(message)

        scope = {"type": "http", "method": "POST", "path": "/v1/act", "root_path": "",
                 "headers": [(b"content-length", b"500")], "query_string": b""}  # fmt: skip
        asyncio.run(app(scope, receive, send))
        return next(m["status"] for m in sent if m["type"] == "http.response.start")

    assert status_with(1000.0) == 200
    assert status_with(1e12) == 408


def test_a_late_loop_sheds_a_queue_but_not_because_of_a_slow_client():
    """The lag rule (loop late, others inside the app) counts requests that hold their body:
    a client still sending its body is no load, so with the loop late a fast request next to
    it is served; next to a request being parsed in a worker thread it is shed (503)."""
    import asyncio

    from uaq_monitor.serve.asgi import THREAD_BYTES

    app = create_app(Settings())
    app.loop_lag = 1.0  # far above max_lag: what watch_lag records when the loop runs late
    small = json.dumps({"observation": ID}).encode()
    large = json.dumps({"observations": [ID] * (THREAD_BYTES // 10)}).encode()

    async def call(body: bytes | None) -> int:
        sent = []

        async def receive():
            if body is None:  # the slow client: its body never comes
                await asyncio.Event().wait()
            return {"type": "http.request", "body": body, "more_body": False}

        async def send(message):
            sent.append(message)

        length = str(100 if body is None else len(body)).encode()
        scope = {"type": "http", "method": "POST", "path": "/v1/act", "root_path": "",
                 "headers": [(b"content-length", length)], "query_string": b""}  # fmt: skip
        await app(scope, receive, send)
        return next(m["status"] for m in sent if m["type"] == "http.response.start")

    async def beside(first: bytes | None) -> int:
        held = asyncio.create_task(call(first))
        await asyncio.sleep(0)  # the first request is inside the app, awaiting
        status = await call(small)
        if first is None:
            held.cancel()
        else:
            await held
        return status

    assert asyncio.run(beside(None)) == 200
    assert asyncio.run(beside(large)) == 503


def test_one_write_sends_a_response_s_pieces_together_and_flushes_before_a_close():
    import asyncio

    from uaq_monitor.serve.protocol import OneWrite

    class Recorder:  # the transport's side: what reached the socket, and when it closed
        def __init__(self):
            self.writes, self.closed = [], False

        def write(self, data):
            assert not self.closed, "a write after close"
            self.writes.append(data)

        def close(self):
            self.closed = True

        def is_closing(self):
            return self.closed

        def get_extra_info(self, name):
            return ("127.0.0.1", 1234) if name == "peername" else None

    async def main():
        loop = asyncio.get_running_loop()
        raw = Recorder()
        t = OneWrite(raw, loop)
        t.write(b"HTTP/1.1 200 OK\r\n\r\n")
        t.write(b'{"a": 1}')
        assert raw.writes == []  # not yet: the turn has not ended
        await asyncio.sleep(0)
        assert raw.writes == [b'HTTP/1.1 200 OK\r\n\r\n{"a": 1}']  # one system call
        t.write(b"HTTP/1.1 400 Bad Request\r\n\r\n")
        t.close()  # the pending piece goes out first
        assert raw.writes[-1] == b"HTTP/1.1 400 Bad Request\r\n\r\n" and raw.closed
        await asyncio.sleep(0)  # the scheduled flush finds nothing left to write
        assert len(raw.writes) == 2
        assert t.get_extra_info("peername") == ("127.0.0.1", 1234)  # the rest: the transport's

    asyncio.run(main())

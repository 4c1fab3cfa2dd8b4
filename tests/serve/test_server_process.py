"""A real `uaq serve` process on a free loopback port (bounded requests, bounded time)."""

import json
import signal
import time

import pytest
from calibration_copy import copy_calibration
from live_server import request, start, stop

ID = [0.0, 0.1, 0.0, 0.0]


def test_uaq_serve_alone_serves_the_bundled_model(tmp_path):
    proc, base = start(tmp_path)
    try:
        status, body = request(base + "/v1/act", {"observation": ID})
        assert status == 200 and json.loads(body)["model"]["name"] == "cartpole-energy-dqn"
        status, body = request(base + "/v1/act", {"observation": [1, 2]})
        assert status == 422
        assert "uaq_decisions_total" in request(base + "/metrics")[1]
    finally:
        stop(proc)
    out = proc.stdout.read().decode()
    assert f"serving cartpole-energy-dqn on {base} (1 worker)" in out  # the address, once
    # what is served: its /v2 name, the threshold, the per-state decision, the alarm's parts
    line = next(x for x in out.splitlines() if "uaq-monitor serving" in x)
    assert "/v2/models/cartpole-energy-dqn, threshold " in line and "on_ood abstain" in line
    assert "shift alarm energy + transition + observer" in line
    assert line.endswith("HTTP httptools + uvloop")  # the serve extra's fast parts
    assert "POST /v1/act" not in out  # no access log unless asked


def test_the_access_log_has_a_line_per_request(tmp_path):
    proc, base = start(tmp_path, "--access-log")
    try:
        assert request(base + "/v1/act", {"observation": ID})[0] == 200
        assert request(base + "/v1/act", {"observation": [1, 2]})[0] == 422
    finally:
        stop(proc)
    out = proc.stdout.read().decode()
    assert '"POST /v1/act HTTP/1.1" 200' in out and '"POST /v1/act HTTP/1.1" 422' in out
    assert "access log on stderr" in out


@pytest.mark.parametrize("args,message", [
    (["--model", "/nowhere/model.onnx"], "error: no model at '/nowhere/model.onnx'"),
    (["--port", "99999"], "error: invalid setting: port"),
    (["--workers", "2", "--model", "/nowhere/model.onnx"], "error: no model at"),
])  # fmt: skip
def test_uaq_serve_start_up_failures_are_one_line(args, message):
    import subprocess
    import sys

    r = subprocess.run([sys.executable, "-m", "uaq_monitor.cli", "serve", *args],
                       capture_output=True, text=True, timeout=60)  # fmt: skip
    assert r.returncode == 2
    assert r.stderr.strip().startswith(message) and len(r.stderr.strip().splitlines()) == 1


@pytest.mark.parametrize("workers", [1, pytest.param(2, marks=pytest.mark.slow)])
def test_sigterm_drains_before_stopping(tmp_path, workers):
    """SIGTERM: every worker answers /readyz 503 for the drain while it keeps serving, each
    answer closing its connection (clients leave before the server closes them), then the
    server stops."""
    import urllib.request

    proc, base = start(tmp_path, "--workers", str(workers), env={"UAQ_DRAIN_SECONDS": "3"})
    try:
        proc.send_signal(signal.SIGTERM)
        time.sleep(1.0)
        for _ in range(4 * workers):  # new connections: each worker answers some
            assert request(base + "/readyz")[0] == 503  # not ready, still answering
        body = json.dumps({"observation": ID}).encode()
        req = urllib.request.Request(base + "/v1/act", data=body)
        with urllib.request.urlopen(req, timeout=5) as r:
            assert r.status == 200 and r.headers["connection"] == "close"
        # uvicorn re-raises the captured SIGTERM once it has shut down cleanly
        assert proc.wait(timeout=30) in (0, -signal.SIGTERM)
    finally:
        if proc.poll() is None:
            proc.kill()


@pytest.mark.parametrize("workers", [1, pytest.param(2, marks=pytest.mark.slow)])
def test_sigterm_under_load_loses_no_request(tmp_path, workers):
    """Four keep-alive clients send /v1/act in a loop while the server gets SIGTERM, and
    open no new connection once /readyz says 503 (what a load balancer or Kubernetes does
    with the readiness probe): every request that went out is answered, through the drain
    and the stop. (Clients that keep opening connections to the port itself can still meet
    its close: one in the listen queue at that moment is reset.) Shedding is set out of the
    way (a 1 s queue budget): on a machine shared with other work the 5 ms default sheds
    some of these requests before the SIGTERM (seen: 45 503s of 3,511 beside two trainings),
    which is load shedding doing its job, not a request the drain lost."""
    import http.client
    import threading
    from urllib.parse import urlparse

    env = {"UAQ_DRAIN_SECONDS": "2", "UAQ_MAX_QUEUE_MS": "1000"}
    proc, base = start(tmp_path, "--workers", str(workers), env=env)
    url = urlparse(base)
    body = json.dumps({"observation": ID})
    counts = {"ok": 0, "lost": 0, "after_sigterm": 0}
    errors: list[str] = []
    stopping, done, unready = threading.Event(), threading.Event(), threading.Event()
    lock = threading.Lock()

    def probe():  # the load balancer's readiness check
        while not done.is_set() and not unready.is_set():
            try:
                if request(base + "/readyz", timeout=1)[0] == 503:
                    unready.set()
            except OSError:
                pass
            time.sleep(0.05)

    def client():
        conn = None
        while not done.is_set():
            if conn is None:
                if unready.is_set():  # taken out of rotation: no new connections
                    time.sleep(0.01)
                    continue
                conn = http.client.HTTPConnection(url.hostname, url.port, timeout=10)
                try:
                    conn.connect()
                except OSError:  # not listening any more: nothing was sent
                    conn = None
                    time.sleep(0.01)
                    continue
            try:
                conn.request("POST", "/v1/act", body, {"Content-Type": "application/json"})
            except OSError:  # the server closed this connection before the request left
                conn.close()
                conn = None
                continue
            try:
                r = conn.getresponse()
                r.read()
                ok = r.status == 200
            except (OSError, http.client.HTTPException) as exc:
                ok = False
                with lock:
                    errors.append(repr(exc))
            with lock:
                counts["ok" if ok else "lost"] += 1
                counts["after_sigterm"] += ok and stopping.is_set()
            if not ok or r.will_close:
                conn.close()
                conn = None
        if conn is not None:
            conn.close()

    threads = [threading.Thread(target=client) for _ in range(4)]
    threads.append(threading.Thread(target=probe))
    try:
        for t in threads:
            t.start()
        time.sleep(1.0)
        stopping.set()
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=30) in (0, -signal.SIGTERM)
    finally:
        done.set()
        for t in threads:
            t.join(timeout=15)
        if proc.poll() is None:
            proc.kill()
    assert counts["lost"] == 0, (counts, errors[:3])
    assert counts["after_sigterm"] > 0 and counts["ok"] > 100, counts


@pytest.mark.slow
def test_two_workers_merge_their_metrics(tmp_path):
    prom = tmp_path / "prom"
    prom.mkdir()
    proc, base = start(tmp_path, "--workers", "2", env={"PROMETHEUS_MULTIPROC_DIR": str(prom)})
    try:
        n = 60
        for _ in range(n):  # new connections: the kernel spreads them over both workers
            assert request(base + "/v1/act", {"observation": ID})[0] == 200
        time.sleep(0.2)
        text = request(base + "/metrics")[1]
        total = sum(
            float(line.split()[-1])
            for line in text.splitlines()
            if line.startswith("uaq_decisions_total{")
        )
        assert total == n
        pids = {p.name.split("_")[-1] for p in prom.glob("*.db")}
        assert len(pids) >= 2  # both workers wrote metrics
    finally:
        stop(proc)


def test_sighup_reloads_and_a_bad_pair_keeps_the_old_one(tmp_path):
    from uaq_monitor.artifact import bundled_dir

    model, cal = tmp_path / "model.onnx", tmp_path / "calibration.json"

    def put(name):
        model.write_bytes((bundled_dir() / name / "model.onnx").read_bytes())
        copy_calibration(bundled_dir() / name / "calibration.json", cal)

    def served_sha(base):
        return json.loads(request(base + "/v1/act", {"observation": ID})[1])["model"]["sha256"]

    put("cartpole-energy-dqn")
    proc, base = start(tmp_path, "--model", str(model), "--calibration", str(cal))
    try:
        first = served_sha(base)
        model.write_bytes(b"garbage")
        proc.send_signal(signal.SIGHUP)
        time.sleep(1.0)
        assert served_sha(base) == first  # rejected: the old pair serves on
        put("cartpole-dqn")
        proc.send_signal(signal.SIGHUP)
        deadline = time.monotonic() + 10
        while served_sha(base) == first and time.monotonic() < deadline:
            time.sleep(0.2)
        assert served_sha(base) != first
    finally:
        stop(proc)


def calibration_buckets(name: str) -> tuple[float, ...]:
    from uaq_monitor.artifact import bundled_dir
    from uaq_monitor.runtime.calibration import Calibration
    from uaq_monitor.serve.metrics import energy_buckets

    cal = Calibration.load(bundled_dir() / name / "calibration.json")
    return energy_buckets(cal.id_quantiles, cal.threshold)


@pytest.mark.slow
def test_two_workers_report_only_the_model_they_serve_after_a_reload(tmp_path):
    from uaq_monitor.artifact import bundled_dir
    from uaq_monitor.serve.metrics import edges_label

    model, cal, prom = tmp_path / "model.onnx", tmp_path / "calibration.json", tmp_path / "prom"
    prom.mkdir()

    def put(name):
        model.write_bytes((bundled_dir() / name / "model.onnx").read_bytes())
        copy_calibration(bundled_dir() / name / "calibration.json", cal)

    def served(base):  # sha256 -> value of the uaq_model_info rows, summed over workers
        rows: dict[str, float] = {}
        for line in request(base + "/metrics")[1].splitlines():
            if line.startswith("uaq_model_info{"):
                sha = line.split('sha256="')[1].split('"')[0]
                rows[sha] = rows.get(sha, 0.0) + float(line.split()[-1])
        return rows

    put("cartpole-energy-dqn")
    proc, base = start(tmp_path, "--model", str(model), "--calibration", str(cal),
                       "--workers", "2", env={"PROMETHEUS_MULTIPROC_DIR": str(prom)})  # fmt: skip
    try:
        first = json.loads(request(base + "/v1/act", {"observation": ID})[1])["model"]["sha256"]
        deadline = time.monotonic() + 20
        while served(base) != {first: 2.0} and time.monotonic() < deadline:
            time.sleep(0.2)  # /readyz answers as soon as one worker is up
        assert served(base) == {first: 2.0}  # one row per worker
        put("cartpole-dqn")
        proc.send_signal(signal.SIGHUP)  # uvicorn's supervisor restarts the workers
        deadline, rows = time.monotonic() + 20, {}
        while time.monotonic() < deadline:
            rows = served(base) if request(base + "/readyz")[0] == 200 else {}
            if rows and rows.get(first, 0.0) == 0.0 and sum(rows.values()) == 2.0:
                break
            time.sleep(0.3)
        assert rows.get(first, 0.0) == 0.0 and sum(rows.values()) == 2.0, rows
        for _ in range(3):
            request(base + "/v1/act", {"observation": ID})
        # every energy series has one model's bucket layout: the dead workers' counts stay
        # under the old model's edges, the new model's start under its own
        layouts: dict[str, set[float]] = {}
        for line in request(base + "/metrics")[1].splitlines():
            if line.startswith("uaq_energy_bucket{") and "+Inf" not in line:
                label = line.split('edges="')[1].split('"')[0]
                layouts.setdefault(label, set()).add(float(line.split('le="')[1].split('"')[0]))
        both = map(calibration_buckets, ("cartpole-energy-dqn", "cartpole-dqn"))
        want = {edges_label(b): set(b) for b in both}
        assert layouts == want
    finally:
        stop(proc)


def test_a_wrong_token_is_answered_before_a_body_that_never_comes(tmp_path):
    """POST /v1/act declaring 1,000 bytes and sending 6, with a wrong token: 401 at once, not
    408 after the body timeout."""
    import socket
    from urllib.parse import urlparse

    proc, base = start(tmp_path, env={"UAQ_API_KEY": "right"})
    try:
        u = urlparse(base)
        with socket.create_connection((u.hostname, u.port), timeout=5) as sock:
            t0 = time.monotonic()
            sock.sendall(b"POST /v1/act HTTP/1.1\r\nHost: x\r\nAuthorization: Bearer wrong\r\n"
                         b"Content-Length: 1000\r\n\r\n{\"obs")  # fmt: skip
            head = sock.recv(4096).decode("latin-1")
            waited = time.monotonic() - t0
        assert head.startswith("HTTP/1.1 401"), head
        assert waited < 2.0  # the body timeout is 10 s
    finally:
        stop(proc)


def _raw(base: str, chunks: list[bytes], pause: float = 0.0, timeout: float = 10.0) -> str:
    """Send ``chunks`` on one connection (``pause`` seconds apart), return what came back."""
    import socket
    from urllib.parse import urlparse

    u = urlparse(base)
    with socket.create_connection((u.hostname, u.port), timeout=timeout) as sock:
        try:
            for chunk in chunks:
                sock.sendall(chunk)
                time.sleep(pause)
        except OSError:  # the server closed the connection on us: read what it said
            pass
        out = b""
        while True:
            try:
                data = sock.recv(4096)
            except OSError:
                break
            if not data:
                break
            out += data
    return out.decode("latin-1")


def test_a_request_head_that_trickles_in_is_cut_with_408(tmp_path):
    """One byte every 0.3 s of a request head: 408 with a JSON body once the head deadline
    (the body timeout setting, here 1 s) passes, and the connection closes."""
    proc, base = start(tmp_path, env={"UAQ_BODY_TIMEOUT_SECONDS": "1"})
    try:
        t0 = time.monotonic()
        head = b"GET /healthz HTTP/1.1\r\nHost: x\r\nX-Slow: " + b"a" * 20
        answer = _raw(base, [head[i : i + 1] for i in range(len(head))], pause=0.3)
        waited = time.monotonic() - t0
        assert answer.startswith("HTTP/1.1 408"), answer
        assert json.loads(answer.split("\r\n\r\n", 1)[1])["detail"].startswith("the request head")
        assert waited < 8.0
        assert request(base + "/healthz")[0] == 200  # the server is fine
    finally:
        stop(proc)


def test_an_idle_keep_alive_connection_closes_and_a_busy_one_stays(tmp_path):
    """The keep-alive deadline (UAQ_KEEP_ALIVE_SECONDS, here 0.6 s) on the worker's sweep: a
    connection idle past it is closed by the server; one whose requests come closer
    together than that stays open across more than twice the deadline."""
    import socket
    from urllib.parse import urlparse

    proc, base = start(tmp_path, env={"UAQ_KEEP_ALIVE_SECONDS": "0.6"})
    u = urlparse(base)
    get = b"GET /healthz HTTP/1.1\r\nHost: x\r\n\r\n"
    try:
        with socket.create_connection((u.hostname, u.port), timeout=5) as busy, \
                socket.create_connection((u.hostname, u.port), timeout=5) as idle:  # fmt: skip
            idle.sendall(get)
            assert idle.recv(4096).startswith(b"HTTP/1.1 200")
            t0 = time.monotonic()
            while time.monotonic() - t0 < 1.5:
                busy.sendall(get)
                assert busy.recv(4096).startswith(b"HTTP/1.1 200")  # never closed
                time.sleep(0.2)
            assert idle.recv(4096) == b""  # closed by the server, 0.6 to 0.85 s after
    finally:
        stop(proc)


def test_malformed_framing_gets_a_json_400(tmp_path):
    proc, base = start(tmp_path)
    try:
        answer = _raw(base, [b"POST /v1/act HTTP/1.1\r\nContent-Length: x\r\n\r\n"])
        assert answer.startswith("HTTP/1.1 400"), answer
        head, body = answer.split("\r\n\r\n", 1)
        assert "content-type: application/json" in head.lower()
        assert json.loads(body) == {"detail": "Invalid HTTP request received."}
    finally:
        stop(proc)

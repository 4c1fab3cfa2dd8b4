"""Real server processes on free loopback ports for the tests (bounded requests and time)."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.request


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def request(url, body=None, timeout=5.0, headers=None):
    data = None if body is None else json.dumps(body).encode()
    hdrs = {"content-type": "application/json", **(headers or {})}
    req = urllib.request.Request(url, data=data, headers=hdrs)
    try:
        with urllib.request.urlopen(req, timeout=timeout) as r:
            return r.status, r.read().decode()
    except urllib.error.HTTPError as e:
        return e.code, e.read().decode()


def read_response(f) -> tuple[int, dict[str, str], bytes]:
    """One HTTP/1.1 response off a socket's binary file: (status, headers lower-cased, body
    of its Content-Length)."""
    status = int(f.readline().split()[1])
    headers = {}
    while (line := f.readline()) not in (b"\r\n", b""):
        k, v = line.decode().rstrip("\r\n").split(": ", 1)
        headers[k.lower()] = v
    return status, headers, f.read(int(headers["content-length"]))


@contextlib.contextmanager
def in_thread(app, head_timeout: float = 10.0, **config):
    """``app`` under uvicorn with the service's protocol on a free loopback port, in a thread
    of this process (so a test can read the app's state); yields the port."""
    import uvicorn

    from uaq_monitor.serve.protocol import protocol_for

    port = free_port()
    server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port,
                                           http=protocol_for(head_timeout), log_level="warning",
                                           **config))  # fmt: skip
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    deadline = time.monotonic() + 20
    while not server.started and time.monotonic() < deadline:
        time.sleep(0.05)
    try:
        yield server, port
    finally:
        server.should_exit = True
        thread.join(timeout=10)


def wait_ready(proc: subprocess.Popen, url: str, timeout: float = 30.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            if request(url, timeout=1)[0] == 200:
                return
        except OSError:
            pass
        if proc.poll() is not None:
            raise AssertionError(proc.stdout.read().decode() if proc.stdout else "exited")
        time.sleep(0.2)
    proc.kill()
    raise AssertionError(f"{url} not ready in {timeout:.0f} s")


def start(tmp_path, *args, env=None, command=None, cwd=None):
    """``uaq serve --port P *args`` (or ``command`` + those args); returns (process, base URL)."""
    port = free_port()
    cmd = command or [sys.executable, "-m", "uaq_monitor.cli"]
    proc = subprocess.Popen(
        [*cmd, "serve", "--port", str(port), *args],
        env={**os.environ, **(env or {})},
        cwd=cwd,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
    )
    base = f"http://127.0.0.1:{port}"
    wait_ready(proc, base + "/readyz")
    return proc, base


def stop(proc, sig=signal.SIGINT):
    proc.send_signal(sig)
    try:
        proc.wait(timeout=20)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(timeout=5)

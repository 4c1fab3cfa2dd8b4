"""Service throughput: `/v1/act` against a bare FastAPI endpoint, same uvicorn, same run.

    python benchmarks/service_load.py --seconds 10 --connections 16 --repeats 3

Needs Debian's ``wrk``. Starts, on free loopback ports and one worker each: (a) a bare async
FastAPI app whose POST endpoint returns a constant, (b) ``uaq serve`` with the bundled model.
Each is loaded by wrk (2 threads, bounded duration) with single-observation requests, then
(b) also with 256 observations per request; and (c) a framework-free ASGI app returning the
same constant, the floor under both. Prints requests/s and p50 / p99 latency (medians over
repeats) and the ratio act / bare FastAPI (target >= 0.8x).
"""

from __future__ import annotations

import argparse
import json
import re
import shutil
import socket
import statistics
import subprocess
import sys
import tempfile
import textwrap
import time
import urllib.request
from pathlib import Path

from report import emit

BARE = textwrap.dedent(
    """
    from fastapi import FastAPI, Request
    app = FastAPI()
    @app.post("/v1/act")
    async def act(request: Request):
        await request.body()
        return {"action": 0}
    @app.get("/readyz")
    async def ready():
        return {"ready": True}
    """
)
# The floor under both: uvicorn with no framework at all (uaq's /v1/act and /v1/score are
# answered ahead of FastAPI's middleware and router, so this shows what is left to gain).
RAW = textwrap.dedent(
    """
    import json
    BODY = json.dumps({"action": 0}).encode()
    HEADERS = [(b"content-type", b"application/json"), (b"content-length", b"%d" % len(BODY))]
    async def app(scope, receive, send):
        if scope["type"] != "http":
            return
        more = True
        while more:
            more = (await receive()).get("more_body", False)
        await send({"type": "http.response.start", "status": 200, "headers": HEADERS})
        await send({"type": "http.response.body", "body": BODY})
    """
)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_ready(url: str, proc: subprocess.Popen, timeout: float = 30) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            with urllib.request.urlopen(url, timeout=1) as r:
                if r.status == 200:
                    return
        except OSError:
            time.sleep(0.2)
        if proc.poll() is not None:
            raise RuntimeError("server exited")
    raise RuntimeError(f"{url} not ready")


def lua(body: dict, tmp: Path, name: str) -> Path:
    p = tmp / f"{name}.lua"
    p.write_text(
        'wrk.method = "POST"\nwrk.headers["Content-Type"] = "application/json"\n'
        f"wrk.body = {json.dumps(json.dumps(body))}\n"
    )
    return p


def to_ms(v: str) -> float:
    m = re.match(r"([\d.]+)(us|ms|s)", v)
    x, unit = float(m.group(1)), m.group(2)
    return x / 1000 if unit == "us" else x * 1000 if unit == "s" else x


def run_wrk(url: str, script: Path, seconds: int, connections: int) -> dict:
    out = subprocess.run(
        ["wrk", "-t2", f"-c{connections}", f"-d{seconds}s", "--latency", "-s", str(script), url],
        capture_output=True, text=True, check=True, timeout=seconds + 30,
    ).stdout  # fmt: skip
    rps = float(re.search(r"Requests/sec:\s+([\d.]+)", out).group(1))
    p50 = to_ms(re.search(r"\s50%\s+(\S+)", out).group(1))
    p99 = to_ms(re.search(r"\s99%\s+(\S+)", out).group(1))
    non2xx = re.search(r"Non-2xx or 3xx responses: (\d+)", out)
    return {
        "rps": rps,
        "p50_ms": p50,
        "p99_ms": p99,
        "non2xx": int(non2xx.group(1)) if non2xx else 0,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=int, default=10)
    ap.add_argument("--connections", type=int, default=16)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--out", default=None)
    a = ap.parse_args()
    if shutil.which("wrk") is None:
        sys.exit("needs wrk: apt-get install wrk")

    tmp = Path(tempfile.mkdtemp())
    (tmp / "bare_app.py").write_text(BARE)
    (tmp / "raw_app.py").write_text(RAW)
    p_bare, p_raw, p_act = free_port(), free_port(), free_port()
    uv = ["--host", "127.0.0.1", "--log-level", "warning", "--workers", "1"]
    bare = subprocess.Popen([sys.executable, "-m", "uvicorn", "bare_app:app", "--port",
                             str(p_bare), *uv], cwd=tmp)  # fmt: skip
    raw = subprocess.Popen([sys.executable, "-m", "uvicorn", "raw_app:app", "--port",
                            str(p_raw), *uv], cwd=tmp)  # fmt: skip
    act = subprocess.Popen([sys.executable, "-m", "uaq_monitor.cli", "serve", "--port",
                            str(p_act)])  # fmt: skip
    try:
        wait_ready(f"http://127.0.0.1:{p_bare}/readyz", bare)
        wait_ready(f"http://127.0.0.1:{p_act}/readyz", act)
        wait_ready(f"http://127.0.0.1:{p_raw}/", raw)
        one = lua({"observation": [0.0, 0.1, 0.0, 0.0]}, tmp, "one")
        many = lua({"observations": [[0.0, 0.1, 0.0, 0.0]] * 256}, tmp, "many")
        runs = {
            "bare FastAPI (constant)": (f"http://127.0.0.1:{p_bare}/v1/act", one),
            "bare ASGI, no framework (constant)": (f"http://127.0.0.1:{p_raw}/v1/act", one),
            "uaq /v1/act, 1 obs": (f"http://127.0.0.1:{p_act}/v1/act", one),
            "uaq /v1/act, 256 obs": (f"http://127.0.0.1:{p_act}/v1/act", many),
        }
        res: dict[str, list[dict]] = {k: [] for k in runs}
        for _ in range(a.repeats):
            for k, (url, script) in runs.items():
                res[k].append(run_wrk(url, script, a.seconds, a.connections))
    finally:
        for p in (bare, raw, act):
            p.terminate()
            p.wait(timeout=20)
    med = {k: {m: statistics.median(r[m] for r in v) for m in v[0]} for k, v in res.items()}
    lines = [
        f"wrk -t2 -c{a.connections} -d{a.seconds}s, one uvicorn worker each, loopback, "
        f"{a.repeats} repeats, medians. Produced by `python benchmarks/service_load.py "
        f"--seconds {a.seconds} --connections {a.connections} --repeats {a.repeats}`.",
        "",
        "| endpoint | requests/s | observations/s | p50 (ms) | p99 (ms) | non-2xx |",
        "|---|---|---|---|---|---|",
    ]
    for k, m in med.items():
        n_obs = 256 if "256" in k else 1
        lines.append(f"| {k} | {m['rps']:,.0f} | {m['rps'] * n_obs:,.0f} | {m['p50_ms']:.2f} | "
                     f"{m['p99_ms']:.2f} | {m['non2xx']:.0f} |")  # fmt: skip
    ratio = med["uaq /v1/act, 1 obs"]["rps"] / med["bare FastAPI (constant)"]["rps"]
    floor = med["uaq /v1/act, 1 obs"]["rps"] / med["bare ASGI, no framework (constant)"]["rps"]
    lines += [
        "",
        f"- /v1/act / bare FastAPI endpoint: {ratio:.2f}x requests/s (target >= 0.8x)",
        f"- /v1/act / bare ASGI app: {floor:.2f}x requests/s",
    ]
    md = "\n".join(lines) + "\n"
    emit(md, a.out)


if __name__ == "__main__":
    main()

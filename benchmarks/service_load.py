"""Service throughput: `/v1/act` on the shipped server stack against the pure-Python one
and against a bare FastAPI endpoint, in one run.

    python benchmarks/service_load.py --seconds 10 --connections 16 --repeats 3

Needs Debian's ``wrk``. Two server stacks: the shipped one (uvicorn with httptools and
uvloop, what ``uaq serve`` runs where their wheels install) and the pure-Python fallback
(uvicorn's h11 parser and asyncio's loop: a platform without those wheels, simulated by
hiding the two modules from the server process). Starts, on free loopback ports and one
worker each: ``uaq serve`` with the bundled model and a bare async FastAPI app whose POST
endpoint returns a constant, under each stack, and a framework-free ASGI app returning the
same constant on the shipped stack (the floor). wrk (2 threads, bounded duration) sends
single-observation requests to each, and 256 observations per request to a ``uaq serve``
whose queue budget suits batches (``UAQ_MAX_QUEUE_MS`` 50: the default sheds a queue of
more than about four such requests);
the runs alternate, repeats give medians. Prints requests/s and p50 / p99 latency and the
ratios: shipped / pure-Python stack for ``/v1/act`` (target >= 1.8x) and ``/v1/act`` / bare
FastAPI on the shipped stack (target >= 1.2x).
"""

from __future__ import annotations

import argparse
import json
import os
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

# A server process on the pure-Python stack: httptools and uvloop hidden (as on a platform
# without their wheels), then the module named first run as ``python -m`` would.
PURE = textwrap.dedent(
    """
    import runpy, sys
    sys.modules["httptools"] = None
    sys.modules["uvloop"] = None
    module = sys.argv[1]
    sys.argv = [module, *sys.argv[2:]]
    runpy.run_module(module, run_name="__main__", alter_sys=True)
    """
)
ACT = "uaq /v1/act, 1 obs, shipped stack"
ACT_PURE = "uaq /v1/act, 1 obs, pure-Python stack"
#: The queue budget of the batch server: the default (5 ms) is for single observations, a
#: few 256-observation requests' work; a batch deployment raises it (docs/guides/serving.md).
BATCH_QUEUE_MS = 50
ACT_256 = f"uaq /v1/act, 256 obs, shipped stack, UAQ_MAX_QUEUE_MS={BATCH_QUEUE_MS}"
BARE_FAST = "bare FastAPI (constant), shipped stack"
BARE_PURE = "bare FastAPI (constant), pure-Python stack"
RAW_FAST = "bare ASGI, no framework (constant), shipped stack"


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
    (tmp / "pure.py").write_text(PURE)
    ports = {k: free_port() for k in ("bare", "bare_pure", "raw", "act", "act_pure", "batch")}
    uv = ["--host", "127.0.0.1", "--log-level", "warning", "--workers", "1"]
    pure = [sys.executable, str(tmp / "pure.py")]
    procs = {
        "bare": [sys.executable, "-m", "uvicorn", "bare_app:app", "--port", str(ports["bare"]),
                 *uv],
        "bare_pure": [*pure, "uvicorn", "bare_app:app", "--port", str(ports["bare_pure"]), *uv],
        "raw": [sys.executable, "-m", "uvicorn", "raw_app:app", "--port", str(ports["raw"]), *uv],
        "act": [sys.executable, "-m", "uaq_monitor.cli", "serve", "--port", str(ports["act"])],
        "act_pure": [*pure, "uaq_monitor.cli", "serve", "--port", str(ports["act_pure"])],
        "batch": [sys.executable, "-m", "uaq_monitor.cli", "serve", "--port", str(ports["batch"])],
    }  # fmt: skip
    env = {"batch": {**os.environ, "UAQ_MAX_QUEUE_MS": str(BATCH_QUEUE_MS)}}
    running = {k: subprocess.Popen(cmd, cwd=tmp, env=env.get(k)) for k, cmd in procs.items()}
    url = {k: f"http://127.0.0.1:{p}" for k, p in ports.items()}
    try:
        for k, proc in running.items():
            wait_ready(url[k] + ("/" if k == "raw" else "/readyz"), proc)
        one = lua({"observation": [0.0, 0.1, 0.0, 0.0]}, tmp, "one")
        many = lua({"observations": [[0.0, 0.1, 0.0, 0.0]] * 256}, tmp, "many")
        runs = {
            ACT: (url["act"] + "/v1/act", one),
            ACT_PURE: (url["act_pure"] + "/v1/act", one),
            BARE_FAST: (url["bare"] + "/v1/act", one),
            BARE_PURE: (url["bare_pure"] + "/v1/act", one),
            RAW_FAST: (url["raw"] + "/v1/act", one),
            ACT_256: (url["batch"] + "/v1/act", many),
        }
        res: dict[str, list[dict]] = {k: [] for k in runs}
        for _ in range(a.repeats):
            for k, (target, script) in runs.items():
                res[k].append(run_wrk(target, script, a.seconds, a.connections))
    finally:
        for p in running.values():
            p.terminate()
            p.wait(timeout=20)
    med = {k: {m: statistics.median(r[m] for r in v) for m in v[0]} for k, v in res.items()}
    lines = [
        f"wrk -t2 -c{a.connections} -d{a.seconds}s, one uvicorn worker each, loopback, "
        f"{a.repeats} repeats (the runs alternate), medians; shipped stack = httptools + "
        "uvloop, pure-Python = h11 + asyncio. Produced by `python benchmarks/service_load.py "
        f"--seconds {a.seconds} --connections {a.connections} --repeats {a.repeats}`.",
        "",
        "| endpoint | requests/s | observations/s | p50 (ms) | p99 (ms) | non-2xx |",
        "|---|---|---|---|---|---|",
    ]
    for k, m in med.items():
        n_obs = 256 if k == ACT_256 else 1
        lines.append(f"| {k} | {m['rps']:,.0f} | {m['rps'] * n_obs:,.0f} | {m['p50_ms']:.2f} | "
                     f"{m['p99_ms']:.2f} | {m['non2xx']:.0f} |")  # fmt: skip
    rps = {k: m["rps"] for k, m in med.items()}
    lines += [
        "",
        f"- /v1/act, shipped / pure-Python stack: {rps[ACT] / rps[ACT_PURE]:.2f}x requests/s "
        "(target >= 1.8x)",
        f"- /v1/act / bare FastAPI endpoint, shipped stack: {rps[ACT] / rps[BARE_FAST]:.2f}x "
        f"(target >= 1.2x); pure-Python stack: {rps[ACT_PURE] / rps[BARE_PURE]:.2f}x",
        f"- /v1/act / framework-free ASGI app (the floor): {rps[ACT] / rps[RAW_FAST]:.2f}x",
    ]
    md = "\n".join(lines) + "\n"
    emit(md, a.out)


if __name__ == "__main__":
    main()

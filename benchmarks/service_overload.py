"""Overload: `uaq serve` at twice its capacity, with and without load shedding (max_in_flight).

    python benchmarks/service_overload.py --seconds 60 --batch 64 --settings off 64:20 16:10
    python benchmarks/service_overload.py --seconds 30 --batch 1 --client c --settings off 64:20

One worker on a free loopback port per setting. First the capacity: closed-loop requests of
``--batch`` observations on 16 keep-alive connections for 10 s (requests/s). Then an open-loop
load at ``--factor`` x that rate for ``--seconds``: requests are *scheduled* at a fixed rate
and sent on a pool of up to 256 keep-alive connections (a new one opens when all are busy), and
each latency is measured from the scheduled send time, so a server that falls behind cannot
hide it (coordinated omission). ``--client asyncio``: asyncio on raw sockets, in this
process; with batches of 64 observations per request the server, not the client, is the
bottleneck on this machine. ``--client c``: the same open loop in C (``openload.c``,
compiled here with ``cc``; up to 1,024 connections, a request unanswered 1 s after its
scheduled time given up and counted as timed out), which can offer twice the capacity of
single-observation requests (``--batch 1``) from the same 2-core machine; the capacity is
then measured with h2load (16 connections, closed loop), which the asyncio client cannot
saturate either. Reports, per setting ``max_in_flight:max_queue_ms[:max_turn_ms]`` (``off`` = no
shedding, the old behaviour; ``max_turn_ms`` the served default where not given): accepted
requests/s, their p50 / p99 latency, the 503s and their p99 latency,
and socket errors. The client shares the 2-core machine with the server: its own delays are
in the latencies too.
Targets at 2x: accepted p99 <= 50 ms, the rest 503 quickly, 0 socket errors; with the C
client, <= 1% of requests timed out or failed on the socket.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

import numpy as np
from report import emit

ID = [0.01, 0.1, -0.02, 0.05]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start(setting: str) -> tuple[subprocess.Popen, int]:
    port = free_port()
    cap, queue, *turn = ("1000000", "1e9", "1e9") if setting == "off" else setting.split(":")
    env = {**os.environ, "UAQ_MAX_IN_FLIGHT": cap, "UAQ_MAX_QUEUE_MS": queue}
    if turn:
        env["UAQ_MAX_TURN_MS"] = turn[0]
    proc = subprocess.Popen([sys.executable, "-m", "uaq_monitor.cli", "serve", "--port",
                             str(port)], env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)  # fmt: skip
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        try:
            with urllib.request.urlopen(f"http://127.0.0.1:{port}/readyz", timeout=1):
                return proc, port
        except OSError:
            time.sleep(0.2)
    proc.kill()
    raise SystemExit("uaq serve did not become ready")


#: The client drops a pooled connection idle this long (s): under the server's keep-alive
#: timeout (UAQ_KEEP_ALIVE_SECONDS, 5 s), after which the server closes it. Reusing one the
#: server is closing fails as a reset or a cut-off read, an error of the client's pool, not
#: of the server (every keep-alive client needs an idle timeout below the server's).
CLIENT_IDLE_SECONDS = 4.0


class Conn:
    """One keep-alive HTTP/1.1 connection; ``request`` returns the status."""

    def __init__(self, reader, writer) -> None:
        self.reader, self.writer = reader, writer
        self.last_used = time.perf_counter()

    @classmethod
    async def open(cls, port: int) -> Conn:
        return cls(*await asyncio.open_connection("127.0.0.1", port))

    async def request(self, raw: bytes) -> int:
        self.writer.write(raw)
        head = await self.reader.readuntil(b"\r\n\r\n")
        lines = head.split(b"\r\n")
        status = int(lines[0].split()[1])
        length = next(int(v) for k, _, v in (ln.partition(b": ") for ln in lines[1:])
                      if k.lower() == b"content-length")  # fmt: skip
        await self.reader.readexactly(length)
        self.last_used = time.perf_counter()
        return status


def request_bytes(batch: int) -> bytes:
    """A /v1/act request: ``batch`` observations, or one (``"observation"``) for 1."""
    obj = {"observation": ID} if batch == 1 else {"observations": [ID] * batch}
    body = json.dumps(obj).encode()
    return (b"POST /v1/act HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
            b"Content-Length: %d\r\n\r\n%s" % (len(body), body))  # fmt: skip


async def capacity(port: int, raw: bytes, seconds: float, connections: int = 16) -> float:
    done = 0
    stop = time.perf_counter() + seconds

    async def loop():
        nonlocal done
        c = await Conn.open(port)
        while time.perf_counter() < stop:
            if await c.request(raw) == 200:
                done += 1
        c.writer.close()

    t0 = time.perf_counter()
    await asyncio.gather(*(loop() for _ in range(connections)))
    return done / (time.perf_counter() - t0)


#: The client's connection pool: beyond it a request waits for a free connection (its
#: latency still counts from its scheduled time).
MAX_CONNECTIONS = 256


async def paced(port: int, raw: bytes, rate: float, seconds: float) -> dict:
    idle: list[Conn] = []
    lat: dict[int, list[float]] = {}
    errors: dict[str, int] = {}  # socket errors by kind
    opened = 0
    tasks = set()
    slots = asyncio.Semaphore(MAX_CONNECTIONS)
    start = time.perf_counter() + 0.2

    async def one(scheduled: float) -> None:
        nonlocal errors, opened
        async with slots:
            try:
                while idle and time.perf_counter() - idle[-1].last_used > CLIENT_IDLE_SECONDS:
                    idle.pop().writer.close()  # about to be closed by the server
                fresh = not idle  # a new connection for this request
                if idle:
                    c = idle.pop()
                else:
                    c = await Conn.open(port)
                    opened += 1
                status = await c.request(raw)
                lat.setdefault(status, []).append(time.perf_counter() - scheduled)
                idle.append(c)
            except (OSError, asyncio.IncompleteReadError, ValueError, StopIteration) as exc:
                kind = type(exc).__name__ + (" on connect" if fresh else "")
                errors[kind] = errors.get(kind, 0) + 1

    n = int(rate * seconds)
    for i in range(n):
        scheduled = start + i / rate
        delay = scheduled - time.perf_counter()
        if delay > 0:
            await asyncio.sleep(delay)
        t = asyncio.create_task(one(scheduled))
        tasks.add(t)
        t.add_done_callback(tasks.discard)
    await asyncio.gather(*tasks)
    for c in idle:
        c.writer.close()
    wall = time.perf_counter() - start

    def q(status: int, p: float) -> float | None:
        v = lat.get(status)
        return None if not v else float(np.percentile(v, p) * 1000)

    return {
        "offered_rps": rate,
        "sent": n,
        "ok_rps": len(lat.get(200, [])) / wall,
        "ok": len(lat.get(200, [])),
        "p50_ms": q(200, 50),
        "p99_ms": q(200, 99),
        "shed": len(lat.get(503, [])),
        "shed_p99_ms": q(503, 99),
        "other": sum(len(v) for k, v in lat.items() if k not in (200, 503)),
        "errors": sum(errors.values()),
        "error_kinds": errors,
        "connections": opened,
    }


#: The C client's pool and deadline (openload.c).
C_CONNECTIONS, C_TIMEOUT_MS = 1024, 1000


def c_capacity(port: int, raw: bytes, seconds: int = 10) -> float:
    """Closed-loop capacity on 16 connections, measured with h2load."""
    from service_goodput import h2load

    with tempfile.NamedTemporaryFile(suffix=".json") as f:
        f.write(raw.partition(b"\r\n\r\n")[2])
        f.flush()
        return h2load(f"http://127.0.0.1:{port}/v1/act", Path(f.name), 16, seconds)["ok_per_s"]


def c_paced(binary: Path, port: int, raw: bytes, rate: float, seconds: float) -> dict:
    """The open loop of ``openload.c`` at ``rate`` for ``seconds``, in :func:`paced`'s fields."""
    with tempfile.NamedTemporaryFile(suffix=".json") as f:
        f.write(raw.partition(b"\r\n\r\n")[2])
        f.flush()
        out = subprocess.run([str(binary), "127.0.0.1", str(port), "/v1/act", f.name,
                              f"{rate:.1f}", f"{seconds:g}", str(C_CONNECTIONS),
                              str(C_TIMEOUT_MS)], capture_output=True, text=True,
                             timeout=seconds + 60, check=True).stdout  # fmt: skip
    r = json.loads(out)
    st = r["status"]

    def get(code: str, key: str):
        return st.get(code, {}).get(key)

    ok, shed = get("200", "n") or 0, get("503", "n") or 0
    return {
        "offered_rps": rate,
        "sent": r["scheduled"],
        "ok_rps": ok / seconds,
        "ok": ok,
        "p50_ms": get("200", "p50_ms"),
        "p99_ms": get("200", "p99_ms"),
        "shed": shed,
        "shed_p99_ms": get("503", "p99_ms"),
        "shed_with_retry_after": r["retry_after_503"],
        "other": sum(v["n"] for k, v in st.items() if k not in ("200", "503")),
        "timed_out": r["timed_out"],
        "errors": r["socket_errors"],
        "error_kinds": {},
        "connections": r["connections"],
    }


def build_client(folder: Path) -> Path:
    if shutil.which("cc") is None or shutil.which("h2load") is None:
        sys.exit("--client c needs a C compiler (cc) and h2load (apt-get install nghttp2-client)")
    binary = folder / "openload"
    subprocess.run(["cc", "-O2", "-o", str(binary), str(Path(__file__).with_name("openload.c"))],
                   check=True)  # fmt: skip
    return binary


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=60)
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--factor", type=float, default=2.0)
    ap.add_argument(
        "--settings",
        nargs="+",
        default=["off", "64:20", "16:10"],
        help="max_in_flight:max_queue_ms[:max_turn_ms], or off",
    )
    ap.add_argument("--client", default="asyncio", choices=["asyncio", "c"])
    ap.add_argument("--repeats", type=int, default=1, help="runs per setting, alternating")
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    raw = request_bytes(args.batch)
    rows = []
    tmp = Path(tempfile.mkdtemp(prefix="uaq-openload-"))
    binary = build_client(tmp) if args.client == "c" else None
    for cap in args.settings * args.repeats:
        proc, port = start(cap)
        try:
            if binary is None:
                cap_rps = asyncio.run(capacity(port, raw, 10))
                r = asyncio.run(paced(port, raw, args.factor * cap_rps, args.seconds))
            else:
                cap_rps = c_capacity(port, raw)
                r = c_paced(binary, port, raw, args.factor * cap_rps, args.seconds)
        finally:
            proc.terminate()
            proc.wait(timeout=30)
        rows.append({"setting": cap, "capacity_rps": cap_rps, **r})
        print(json.dumps(rows[-1]), flush=True)

    def kinds(r) -> str:
        k = r.get("error_kinds") or {}
        return "(" + ", ".join(f"{n} {name}" for name, n in sorted(k.items())) + ")" if k else ""

    default = default_setting()

    def label(setting: str) -> str:  # the setting as the table shows it, the default marked
        return f"{setting} (default)" if setting == default else setting

    def f(v, fmt=".1f"):
        return "-" if v is None else format(v, fmt)

    c = args.client == "c"
    lines = [
        f"# Overload: `uaq serve` (one worker) at {args.factor:g}x capacity for "
        f"{args.seconds:g} s, {args.batch} observation{'s' if args.batch > 1 else ''} per "
        "request",
        "",
        f"Produced by `python benchmarks/service_overload.py --seconds {args.seconds:g} "
        f"--batch {args.batch} --client {args.client} --settings {' '.join(args.settings)} "
        f"--repeats {args.repeats}`. "
        "Latency from the scheduled send time (open loop); setting = "
        "max_in_flight:max_queue_ms[:max_turn_ms], off = no shedding. The client runs on the "
        "same 2-core machine as the server"
        + (
            f"; the C client (`openload.c`, up to {C_CONNECTIONS} connections) gives a request "
            f"up {C_TIMEOUT_MS} ms after its scheduled time (timed out); capacity by h2load, 16 "
            "connections."
            if c
            else "."
        ),
        "",
        "| setting | capacity req/s | offered req/s | accepted req/s | accepted / capacity "
        "| accepted p50 / p99 ms | 503s | 503 p99 ms |"
        + (" timed out |" if c else "")
        + " socket errors | connections |",
        "|---|---|---|---|---|---|---|---|" + ("---|" if c else "") + "---|---|",
    ]
    for r in rows:
        lost = ""
        if c:
            share = (r["timed_out"] + r["errors"]) / max(r["sent"], 1)
            lost = f" {r['timed_out']} ({share:.1%} with the socket errors) |"
        lines.append(
            f"| {label(r['setting'])} | {r['capacity_rps']:.0f} | {r['offered_rps']:.0f} | "
            f"{r['ok_rps']:.0f} | {r['ok_rps'] / r['capacity_rps']:.2f} | "
            f"{f(r['p50_ms'])} / {f(r['p99_ms'])} | {r['shed']} | "
            f"{f(r['shed_p99_ms'])} |{lost} {r['errors']} {kinds(r)} | {r['connections']} |"
        )
    if args.repeats > 1:
        lines += ["", "Medians per setting:", ""]
        for setting in args.settings:
            runs = [r for r in rows if r["setting"] == setting]
            share = np.median([r["ok_rps"] / r["capacity_rps"] for r in runs])
            p99 = np.median([r["p99_ms"] or np.nan for r in runs])
            lost = np.median([(r.get("timed_out", 0) + r["errors"]) / max(r["sent"], 1)
                              for r in runs])  # fmt: skip
            lines.append(f"- {label(setting)}: accepted / capacity {share:.2f}, accepted p99 "
                         f"{p99:.1f} ms, timed out or failed {lost:.1%}")  # fmt: skip
    emit("\n".join(lines) + "\n", args.out)


def default_setting() -> str:
    """The served defaults as a ``max_in_flight:max_queue_ms:max_turn_ms`` setting."""
    from uaq_monitor.serve import Settings

    d = Settings()
    return f"{d.max_in_flight}:{d.max_queue_ms:g}:{d.max_turn_ms:g}"


if __name__ == "__main__":
    main()

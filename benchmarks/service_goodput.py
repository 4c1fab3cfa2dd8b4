"""Goodput under overload: decisions per second when far more is asked than one worker
serves, with load shedding (the default) and without.

    python benchmarks/service_goodput.py --seconds 10 --connections 256 --repeats 3

Needs Debian's ``h2load`` (nghttp2-client). With the default shedding (``max_in_flight`` 64,
``max_queue_ms`` 5, ``max_turn_ms`` 20) and without it (all three unbounded), alternating,
``--repeats`` times: ``uaq serve`` with the bundled model, one worker,
on a free loopback port; h2load (HTTP/1.1, one thread) sends single-observation ``POST
/v1/act`` requests, first on 16 connections (below ``max_in_flight`` 64: nothing is shed, the
capacity), then at ``--factor`` times that rate, paced, on ``--connections`` connections
(h2load's ``--rps`` per connection). Goodput is the 200s per second of the overload run.
Prints medians over repeats, each setting's goodput as a share of its capacity, and the two
settings' goodput ratio. h2load keeps at most one request in flight per connection, so the
load it offers falls as the answers slow down: it cannot show a queue growing without bound
(``service_overload.py``, an open-loop client, does).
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
import time
import urllib.request
from pathlib import Path

from report import emit

from uaq_monitor.serve import Settings

OBS = {"observation": [0.01, 0.1, -0.02, 0.05]}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


#: No shedding: no bound on the requests in flight, none on the queue or a turn's wait.
NO_SHEDDING = {"UAQ_MAX_IN_FLIGHT": "1000000000", "UAQ_MAX_QUEUE_MS": "1e9",
               "UAQ_MAX_TURN_MS": "1e9"}  # fmt: skip


def serve(shedding: bool) -> tuple[subprocess.Popen, str]:
    port = free_port()
    env = {**os.environ, **({} if shedding else NO_SHEDDING)}
    proc = subprocess.Popen([sys.executable, "-m", "uaq_monitor.cli", "serve", "--port",
                             str(port), "--on-ood", "report"], env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)  # fmt: skip
    base = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        try:
            with urllib.request.urlopen(base + "/readyz", timeout=1) as r:
                if r.status == 200:
                    return proc, base
        except OSError:
            time.sleep(0.2)
    proc.kill()
    sys.exit("uaq serve did not become ready")


def h2load(url: str, body: Path, connections: int, seconds: int, rps: float | None = None) -> dict:
    rate = [f"--rps={rps:.2f}"] if rps else []
    out = subprocess.run(
        ["h2load", "--h1", "-t1", f"-c{connections}", f"-D{seconds}", *rate, "-d", str(body),
         "-H", "content-type: application/json", url],
        capture_output=True, text=True, timeout=seconds + 60,
    ).stdout  # fmt: skip
    codes = re.search(r"status codes: (\d+) 2xx, (\d+) 3xx, (\d+) 4xx, (\d+) 5xx", out)
    done = re.search(r"requests: \d+ total, \d+ started, (\d+) done, (\d+) succeeded, (\d+) "
                     r"failed, (\d+) errored", out)  # fmt: skip
    if codes is None or done is None:
        raise RuntimeError(f"cannot read h2load's output:\n{out}")
    ok, _, _, shed = (int(g) for g in codes.groups())
    return {"ok_per_s": ok / seconds, "shed_per_s": shed / seconds,
            "errored": int(done.group(4))}  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=int, default=10)
    ap.add_argument("--connections", type=int, default=256)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--factor", type=float, default=2.0, help="offered load / capacity")
    ap.add_argument("--out", default="docs/results/service-goodput.md")
    a = ap.parse_args()
    if shutil.which("h2load") is None:
        sys.exit("needs h2load: apt-get install nghttp2-client")
    body = Path(tempfile.mkdtemp()) / "obs.json"
    body.write_text(json.dumps(OBS))
    runs: dict[bool, list[dict]] = {True: [], False: []}
    for _ in range(a.repeats):
        for shedding in (True, False):
            proc, base = serve(shedding)
            try:
                cap = h2load(base + "/v1/act", body, 16, a.seconds)
                rps = a.factor * cap["ok_per_s"] / a.connections  # per connection
                over = h2load(base + "/v1/act", body, a.connections, a.seconds, rps)
            finally:
                proc.terminate()
                proc.wait(timeout=30)
            runs[shedding].append({"capacity": cap["ok_per_s"], "goodput": over["ok_per_s"],
                                "shed": over["shed_per_s"],
                                "errored": over["errored"]})  # fmt: skip

    def med(shedding: bool, key: str) -> float:
        return statistics.median(r[key] for r in runs[shedding])

    lines = [
        "# Goodput under overload: `uaq serve`, one worker, single-observation `/v1/act`",
        "",
        f"Produced by `python benchmarks/service_goodput.py --seconds {a.seconds} "
        f"--connections {a.connections} --repeats {a.repeats} --factor {a.factor}`: h2load --h1 "
        f"-t1, capacity on 16 connections, overload at {a.factor}x the capacity paced over "
        f"{a.connections} connections (--rps), loopback, the client on the same 2-core "
        "machine; medians over repeats, the settings alternating.",
        "",
        "| shedding | capacity, 200/s | overload: 200/s (goodput) | goodput / capacity "
        "| overload: 503/s | errored requests |",
        "|---|---|---|---|---|---|",
    ]
    d = Settings()
    on = (f"on (default: {d.max_in_flight} in flight, {d.max_queue_ms:g} ms queued, "
          f"{d.max_turn_ms:g} ms unread)")  # fmt: skip
    for shedding, label in ((True, on), (False, "off")):
        cap, good = med(shedding, "capacity"), med(shedding, "goodput")
        errored = max(r["errored"] for r in runs[shedding])
        lines.append(f"| {label} | {cap:,.0f} | {good:,.0f} | {good / cap:.2f} | "
                     f"{med(shedding, 'shed'):,.0f} | {errored} |")  # fmt: skip
    ratio = med(True, "goodput") / med(False, "goodput")
    lines += ["", f"Goodput, shedding on / off: **{ratio:.2f}x**. Every run:", ""]
    for shedding in (True, False):
        for r in runs[shedding]:
            lines.append(f"- shedding {'on' if shedding else 'off'}: capacity "
                         f"{r['capacity']:,.0f}/s, goodput {r['goodput']:,.0f}/s, 503 "
                         f"{r['shed']:,.0f}/s, errored {r['errored']}")  # fmt: skip
    emit("\n".join(lines) + "\n", a.out)


if __name__ == "__main__":
    main()

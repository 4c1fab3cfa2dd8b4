"""Print a Prometheus config for a monitor on this machine: deploy/'s prometheus.yml with its
scrape target replaced and its rule files as absolute paths, so that a Prometheus started
anywhere (Debian's `prometheus` package, no Docker) scrapes `uaq serve` and loads the alerts.

    python deploy/prometheus/local_config.py 127.0.0.1:8000 > /tmp/uaq-prometheus.yml
"""

from __future__ import annotations

import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
#: The scrape target of the compose stack in prometheus.yml.
COMPOSE_TARGET = '"uaq-monitor:8000"'


def local_config(target: str) -> str:
    """prometheus.yml for ``target`` (host:port), rules loaded from this folder."""
    text = (HERE / "prometheus.yml").read_text()
    if COMPOSE_TARGET not in text or "  - rules/" not in text:
        raise SystemExit("prometheus.yml changed shape: update local_config.py")
    text = text.replace(COMPOSE_TARGET, f'"{target}"')
    return text.replace("  - rules/", f"  - {HERE / 'rules'}/")


if __name__ == "__main__":
    if len(sys.argv) != 2 or ":" not in sys.argv[1]:
        raise SystemExit("usage: python deploy/prometheus/local_config.py HOST:PORT")
    sys.stdout.write(local_config(sys.argv[1]))

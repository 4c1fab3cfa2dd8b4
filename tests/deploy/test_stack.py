"""`uaq serve` scraped by a real Prometheus with deploy/'s config and rules.

In-distribution traffic, then OOD traffic; through Prometheus' HTTP API: every PromQL
expression of the Grafana dashboard and of the rules returns data, and the shift alert goes
pending (or firing) once OOD traffic dominates, while the other alerts stay quiet.
"""

import json
import re
import subprocess
import sys
import time
import urllib.parse
from pathlib import Path

import numpy as np
import pytest
import yaml
from deploy_env import DEPLOY
from live_server import free_port, request, start, stop, wait_ready

PROM = DEPLOY / "prometheus"
DASHBOARD = DEPLOY / "grafana" / "dashboards" / "uaq-monitor.json"
#: Grafana's template variables, as Grafana would expand them for "All" over the last minute.
GRAFANA_VARS = {"$__rate_interval": "1m", "$job": ".*"}


def dashboard_exprs() -> dict[str, str]:
    dash = json.loads(DASHBOARD.read_text())
    exprs = {f"panel {p['title']!r} {t['refId']}": t["expr"]
             for p in dash["panels"] for t in p["targets"]}  # fmt: skip
    for a in dash["annotations"]["list"]:
        exprs[f"annotation {a['name']!r}"] = a["expr"]
    for v in dash["templating"]["list"]:  # label_values(metric, label) -> the metric
        metric, label = re.fullmatch(r"label_values\((\w+), (\w+)\)", v["query"]["query"]).groups()
        exprs[f"variable {v['name']!r}"] = f"count by ({label}) ({metric})"
    for name, value in GRAFANA_VARS.items():
        exprs = {k: e.replace(name, value) for k, e in exprs.items()}
    return exprs


def rule_exprs() -> dict[str, str]:
    out = {}
    for f in sorted((PROM / "rules").glob("*.yml")):
        for group in yaml.safe_load(f.read_text())["groups"]:
            for rule in group["rules"]:
                expr = rule["expr"]
                if "alert" in rule:
                    # Comparisons filter series out; with `bool` they keep every series they
                    # compare (as 0 / 1), so an empty result means a series does not exist.
                    expr = re.sub(r"\s(>=|<=|==|!=|>|<)\s", r" \1 bool ", expr)
                    out[f"alert {rule['alert']}"] = expr
                else:
                    out[f"record {rule['record']}"] = expr
                    out[f"recorded {rule['record']}"] = rule["record"]
    return out


def query(base: str, expr: str) -> list:
    status, body = request(f"{base}/api/v1/query?query={urllib.parse.quote(expr)}")
    assert status == 200, f"{expr}: {body}"
    reply = json.loads(body)
    assert reply["status"] == "success", f"{expr}: {reply}"
    return reply["data"]["result"]


def wait_for(predicate, what: str, timeout: float = 60.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(0.5)
    raise AssertionError(f"timed out waiting for {what}")


def alerts(base: str) -> dict[str, str]:
    return {r["metric"]["alertname"]: r["metric"]["alertstate"] for r in query(base, "ALERTS")}


@pytest.fixture(params=[1, 2], ids=["1-worker (k8s)", "2-workers (compose)"])
def stack(request, tmp_path, prometheus):
    env = {}
    if request.param > 1:  # multiprocess metrics, as in deploy/compose.yaml
        env["PROMETHEUS_MULTIPROC_DIR"] = str(tmp_path / "metrics")
    monitor, uaq = start(tmp_path, "--on-ood", "fallback", "--fallback-action", "0",
                         "--workers", str(request.param), env=env)  # fmt: skip
    # the README's live look without Docker: the same config generator, faster intervals
    out = subprocess.run([sys.executable, str(PROM / "local_config.py"),
                          uaq.removeprefix("http://")], capture_output=True, text=True,
                         check=True).stdout  # fmt: skip
    cfg = yaml.safe_load(out)
    assert cfg["scrape_configs"][0]["static_configs"] == [
        {"targets": [uaq.removeprefix("http://")]}
    ]
    assert all(Path(f).is_file() for f in cfg["rule_files"])
    cfg["global"].update(scrape_interval="1s", evaluation_interval="1s")
    (tmp_path / "prometheus.yml").write_text(yaml.safe_dump(cfg))
    port = free_port()
    prom = subprocess.Popen(
        [prometheus, f"--config.file={tmp_path / 'prometheus.yml'}",
         f"--storage.tsdb.path={tmp_path / 'tsdb'}", f"--web.listen-address=127.0.0.1:{port}"],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
    )  # fmt: skip
    base = f"http://127.0.0.1:{port}"
    try:
        wait_ready(prom, base + "/-/ready")
        yield uaq, base
    finally:
        stop(prom, sig=15)
        stop(monitor)


def send(uaq: str, states: np.ndarray, per_request: int = 50) -> None:
    for i in range(0, len(states), per_request):
        body = {"observations": states[i : i + per_request].tolist()}
        status, text = request(uaq + "/v1/act", body)
        assert status == 200, text


def decisions_seen(base: str) -> float:
    r = query(base, "sum(uaq_decisions_total)")
    return float(r[0]["value"][1]) if r else 0.0


def test_dashboard_and_rules_on_a_real_prometheus(stack):
    uaq, base = stack
    rng = np.random.default_rng(0)
    wait_for(lambda: query(base, 'up{job="uaq-monitor"} == 1'), "the first scrape")

    send(uaq, rng.normal(0, 0.02, (1000, 4)))  # in distribution
    wait_for(lambda: decisions_seen(base) >= 1000, "the ID decisions to be scraped")
    time.sleep(3)  # a few rule evaluations on ID traffic only
    assert "UAQDistributionShift" not in alerts(base)
    (ratio,) = query(base, "uaq:ood_ratio:rate5m")
    assert float(ratio["value"][1]) < 0.15

    send(uaq, rng.normal(0, 5.0, (3000, 4)))  # far from the training states
    wait_for(lambda: decisions_seen(base) >= 4000, "the OOD decisions to be scraped")
    state = wait_for(lambda: alerts(base).get("UAQDistributionShift"), "the shift alert")
    assert state in ("pending", "firing")
    (ratio,) = query(base, "uaq:ood_ratio:rate5m")
    assert float(ratio["value"][1]) > 0.5
    quiet = {"UAQErrorDecisions", "UAQMonitorDown", "UAQNoTraffic", "UAQHighLatency"}
    assert not quiet & alerts(base).keys()

    empty = [name for name, expr in {**dashboard_exprs(), **rule_exprs()}.items()
             if not query(base, expr)]  # fmt: skip
    assert not empty, f"no data for: {empty}"


def test_every_dashboard_panel_reads_the_provisioned_datasource():
    dash = json.loads(DASHBOARD.read_text())
    ds = yaml.safe_load((DEPLOY / "grafana/provisioning/datasources/prometheus.yml").read_text())
    (source,) = ds["datasources"]
    uids = {p["datasource"]["uid"] for p in dash["panels"]}
    uids |= {t["datasource"]["uid"] for p in dash["panels"] for t in p["targets"]}
    assert uids == {source["uid"]}
    titles = " ".join(p["title"].lower() for p in dash["panels"])
    for needed in ("outcome", "false-alarm", "energy distribution", "threshold", "latency",
                   "fallback", "model"):  # fmt: skip
        assert needed in titles
    assert any(p["type"] == "heatmap" for p in dash["panels"])


def test_dashboard_layout_is_well_formed():
    dash = json.loads(DASHBOARD.read_text())
    ids = [p["id"] for p in dash["panels"]]
    assert len(ids) == len(set(ids)) and dash["uid"] == "uaq-monitor"
    cells = set()
    for p in dash["panels"]:
        g = p["gridPos"]
        assert g["x"] >= 0 and g["x"] + g["w"] <= 24 and g["h"] > 0  # Grafana's 24 columns
        area = {
            (x, y) for x in range(g["x"], g["x"] + g["w"]) for y in range(g["y"], g["y"] + g["h"])
        }
        assert not cells & area, f"panel {p['title']!r} overlaps another"
        cells |= area
        refs = [t["refId"] for t in p["targets"]]
        assert len(refs) == len(set(refs)) and p["description"]

"""deploy/compose.yaml: what it builds, mounts and points at exists and fits together (no
Docker engine here: the containers' own configs are checked by the other deploy tests)."""

import subprocess
import sys
from urllib.parse import urlparse

import yaml
from deploy_env import DEPLOY, ROOT

from uaq_monitor.serve.settings import Settings

COMPOSE = yaml.safe_load((DEPLOY / "compose.yaml").read_text())
SERVICES = COMPOSE["services"]


def mounts(service: str) -> dict[str, str]:
    """container path -> host path (bind mounts, relative to deploy/)."""
    out = {}
    for v in SERVICES[service].get("volumes", []):
        host, target = v.split(":")[:2]
        if host.startswith("."):
            out[target] = host
    return out


def test_build_and_bind_mounts_exist():
    build = SERVICES["uaq-monitor"]["build"]
    assert (DEPLOY / build["context"] / build["dockerfile"]).is_file()
    for service in SERVICES:
        for host in mounts(service).values():
            assert (DEPLOY / host).exists(), f"{service}: {host}"


def test_services_point_at_each_other():
    monitor = SERVICES["uaq-monitor"]["environment"]
    assert {k for k in monitor if k.startswith("UAQ_")} <= {
        f"UAQ_{n.upper()}" for n in Settings.model_fields
    }
    # The read-only container writes metrics and temp files to tmpfs only.
    assert SERVICES["uaq-monitor"]["read_only"]
    assert monitor["PROMETHEUS_MULTIPROC_DIR"] in SERVICES["uaq-monitor"]["tmpfs"]
    # Prometheus scrapes the monitor service by name and port.
    prom_dir = DEPLOY / mounts("prometheus")["/etc/prometheus"]
    prom = yaml.safe_load((prom_dir / "prometheus.yml").read_text())
    (target,) = prom["scrape_configs"][0]["static_configs"][0]["targets"]
    assert target == f"uaq-monitor:{monitor['UAQ_PORT']}"
    for rules in prom["rule_files"]:
        assert (prom_dir / rules).is_file()
    # Grafana: the datasource URL is the prometheus service; the provider reads the mounted
    # dashboards folder, which holds the dashboard.
    g = mounts("grafana")
    prov = DEPLOY / g["/etc/grafana/provisioning"]
    (source,) = yaml.safe_load((prov / "datasources/prometheus.yml").read_text())["datasources"]
    url = urlparse(source["url"])
    assert url.hostname == "prometheus" and url.port == 9090
    assert any(p.startswith("9090") for p in SERVICES["prometheus"]["ports"])
    (provider,) = yaml.safe_load((prov / "dashboards/uaq-monitor.yml").read_text())["providers"]
    folder = provider["options"]["path"]
    assert (DEPLOY / g[folder] / "uaq-monitor.json").is_file()
    home = SERVICES["grafana"]["environment"]["GF_DASHBOARDS_DEFAULT_HOME_DASHBOARD_PATH"]
    assert home == f"{folder}/uaq-monitor.json"


def test_deploy_yaml_passes_yamllint():
    r = subprocess.run(
        [sys.executable, "-m", "yamllint", "--strict", "-c", str(ROOT / ".yamllint.yaml"),
         str(DEPLOY)],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert r.returncode == 0, r.stdout + r.stderr

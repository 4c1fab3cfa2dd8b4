"""deploy/k8s: strict schema validation (kubernetes-validate), the references between the
objects, and the Deployment's environment serving the rendered model ConfigMap for real."""

import base64
import hashlib
import json
import subprocess
import sys
from pathlib import Path

import kubernetes_validate as kv
import pytest
import yaml
from deploy_env import DEPLOY, ROOT
from live_server import request, start, stop

from uaq_monitor.serve import create_app
from uaq_monitor.serve.run import graceful_timeout
from uaq_monitor.serve.settings import Settings

K8S = DEPLOY / "k8s"
CRDS = {"ServiceMonitor", "PrometheusRule"}  # prometheus-operator kinds: no bundled schema


def rendered() -> list[dict]:
    out = subprocess.run([sys.executable, str(K8S / "render.py")], capture_output=True,
                         text=True, check=True, timeout=60).stdout  # fmt: skip
    return list(yaml.safe_load_all(out))


def objects() -> dict[str, dict]:
    docs = [d for f in sorted(K8S.glob("*.yaml")) for d in yaml.safe_load_all(f.read_text())]
    return {d["kind"]: d for d in docs + rendered()}


@pytest.mark.parametrize("version", ["1.29.0", kv.latest_version()])
def test_manifests_are_valid_in_strict_mode(version):
    objs = objects()
    assert {"Deployment", "Service", "HorizontalPodAutoscaler", "PodDisruptionBudget",
            "ConfigMap", "ServiceMonitor", "PrometheusRule"} <= objs.keys()  # fmt: skip
    for kind, obj in objs.items():
        if kind not in CRDS:
            kv.validate(obj, version, strict=True)


def test_objects_refer_to_each_other():
    o = objects()
    dep, svc = o["Deployment"], o["Service"]
    pod = dep["spec"]["template"]
    labels = pod["metadata"]["labels"]

    def selects(selector):
        return selector.items() <= labels.items()

    assert selects(dep["spec"]["selector"]["matchLabels"])
    assert selects(svc["spec"]["selector"])
    assert selects(o["PodDisruptionBudget"]["spec"]["selector"]["matchLabels"])
    target = o["HorizontalPodAutoscaler"]["spec"]["scaleTargetRef"]
    assert (target["kind"], target["name"]) == ("Deployment", dep["metadata"]["name"])
    (container,) = pod["spec"]["containers"]
    port_names = {p["name"] for p in container["ports"]}
    assert {p["targetPort"] for p in svc["spec"]["ports"]} <= port_names
    mon = o["ServiceMonitor"]["spec"]
    assert mon["selector"]["matchLabels"].items() <= svc["metadata"]["labels"].items()
    assert {e["port"] for e in mon["endpoints"]} <= {p["name"] for p in svc["spec"]["ports"]}
    # The rules and prometheus.yml name the job after the Service (the ServiceMonitor's job).
    prom = yaml.safe_load((DEPLOY / "prometheus" / "prometheus.yml").read_text())
    assert prom["scrape_configs"][0]["job_name"] == svc["metadata"]["name"]
    alerts = (DEPLOY / "prometheus" / "rules" / "uaq-alerts.yml").read_text()
    assert f'job="{svc["metadata"]["name"]}"' in alerts
    # Probes hit real routes; the readiness probe is the one that reports the drain.
    routes = set(create_app(Settings()).openapi()["paths"])
    probes = {k: container[k]["httpGet"]["path"] for k in ("livenessProbe", "readinessProbe")}
    assert set(probes.values()) <= routes and probes["readinessProbe"] == "/readyz"
    assert o["PrometheusRule"]["spec"]["groups"]  # rendered from deploy/prometheus/rules


def test_pod_security_and_shutdown():
    dep = objects()["Deployment"]
    spec = dep["spec"]["template"]["spec"]
    (c,) = spec["containers"]
    env = {e["name"]: e.get("value") for e in c["env"]}
    assert spec["securityContext"]["runAsNonRoot"] and spec["securityContext"]["runAsUser"] > 0
    user = next(line.split()[1] for line in (ROOT / "Dockerfile").read_text().splitlines()
                if line.startswith("USER "))  # fmt: skip
    assert spec["securityContext"]["runAsUser"] == int(user)  # the image's user
    sc = c["securityContext"]
    assert sc["readOnlyRootFilesystem"] and not sc["allowPrivilegeEscalation"]
    assert sc["capabilities"]["drop"] == ["ALL"]
    assert c["resources"]["requests"]["cpu"] and c["resources"]["limits"]["memory"]
    # Every UAQ_* variable is a setting (a typo would be silently ignored).
    fields = {f"UAQ_{name.upper()}" for name in Settings.model_fields}
    assert {k for k in env if k.startswith("UAQ_")} <= fields
    # Multiprocess metrics on a memory emptyDir; writable paths are all mounted volumes.
    volumes = {v["name"]: v for v in spec["volumes"]}
    mounts = {m["mountPath"]: volumes[m["name"]] for m in c["volumeMounts"]}
    assert mounts[env["PROMETHEUS_MULTIPROC_DIR"]]["emptyDir"]["medium"] == "Memory"
    assert mounts["/tmp"]["emptyDir"]
    # Grace period > the drain (not ready, still serving) + uvicorn's graceful shutdown.
    settings = Settings(drain_seconds=float(env["UAQ_DRAIN_SECONDS"]))
    drain = settings.drain_seconds + graceful_timeout(settings)
    assert spec["terminationGracePeriodSeconds"] > drain
    assert c["readinessProbe"]["periodSeconds"] * c["readinessProbe"]["failureThreshold"] < (
        settings.drain_seconds
    )  # the probe sees the drain before it ends


def test_rendered_rules_pass_promtool(tmp_path, promtool):
    rule = objects()["PrometheusRule"]
    path = tmp_path / "rules.yml"
    path.write_text(yaml.safe_dump({"groups": rule["spec"]["groups"]}))
    r = subprocess.run([promtool, "check", "rules", str(path)], capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr


def test_the_deployment_environment_serves_the_configmap_model(tmp_path):
    """The container's env and mounts, with the mount paths moved under tmp_path."""
    o = objects()
    spec = o["Deployment"]["spec"]["template"]["spec"]
    (c,) = spec["containers"]
    cm = o["ConfigMap"]
    mounts = {m["mountPath"]: tmp_path / m["name"] for m in c["volumeMounts"]}

    def local(value: str) -> str:
        for mount, path in mounts.items():
            if value.startswith(mount + "/") or value == mount:
                return str(path) + value[len(mount) :]
        return value

    for path in mounts.values():
        path.mkdir()
    model_dir = mounts["/models"]
    for key, text in cm["data"].items():
        (model_dir / key).write_text(text)
    for key, data in cm["binaryData"].items():  # the model and the alarm's dynamics model
        (model_dir / key).write_bytes(base64.b64decode(data))
    onnx = (model_dir / "model.onnx").read_bytes()
    env = {e["name"]: local(e["value"]) for e in c["env"] if "value" in e}
    env["UAQ_HOST"] = "127.0.0.1"
    # A previous run's metrics file in the emptyDir (a restarted container keeps it): a
    # corrupt one would break every scrape unless the server empties the directory.
    Path(env["PROMETHEUS_MULTIPROC_DIR"], "counter_1.db").write_bytes(b"stale")
    proc, base = start(tmp_path, env=env)
    try:
        status, body = request(base + "/v1/act", {"observation": [0.0, 0.1, 0.0, 0.0]})
        assert status == 200
        assert json.loads(body)["model"]["sha256"] == hashlib.sha256(onnx).hexdigest()
        status, text = request(base + "/metrics")
        assert status == 200 and 'uaq_decisions_total{outcome="in_distribution"} 1.0' in text
    finally:
        stop(proc)

"""Render the generated Kubernetes objects of uaq-monitor to stdout:

* ConfigMap ``uaq-monitor-model``: ``model.onnx`` and the calibration's dynamics model
  (binaryData) and ``calibration.json`` of a model directory (default: the bundled
  ``cartpole-energy-dqn``), mounted at /models by deployment.yaml; ConfigMaps hold at most
  1 MiB, so larger models belong on a volume;
* PrometheusRule ``uaq-monitor`` (prometheus-operator): the groups of
  deploy/prometheus/rules/*.yml, unchanged.

    python deploy/k8s/render.py [MODEL_DIR] | kubectl apply -f -
    kubectl apply -f deploy/k8s/
"""

from __future__ import annotations

import base64
import sys
from pathlib import Path

import yaml

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[1]
LABELS = {"app.kubernetes.io/name": "uaq-monitor"}
CONFIGMAP_LIMIT = 1024 * 1024


def model_configmap(model_dir: Path) -> dict:
    sys.path.insert(0, str(ROOT))  # the package, from a source checkout too
    from uaq_monitor.runtime.calibration import calibration_files

    onnx = (model_dir / "model.onnx").read_bytes()
    cal_path, *extra = calibration_files(model_dir / "calibration.json")
    calibration = cal_path.read_text(encoding="utf-8")
    # the alarm's dynamics model goes with the calibration that names it
    binary = {"model.onnx": onnx, **{f.name: f.read_bytes() for f in extra}}
    if sum(map(len, binary.values())) + len(calibration) > CONFIGMAP_LIMIT:
        raise SystemExit(f"{model_dir}: over 1 MiB; mount the model from a volume instead")
    return {
        "apiVersion": "v1",
        "kind": "ConfigMap",
        "metadata": {"name": "uaq-monitor-model", "labels": LABELS},
        "data": {"calibration.json": calibration},
        "binaryData": {k: base64.b64encode(v).decode("ascii") for k, v in binary.items()},
    }


def prometheus_rule(rules_dir: Path = ROOT / "deploy" / "prometheus" / "rules") -> dict:
    groups = []
    for f in sorted(rules_dir.glob("*.yml")):
        groups += yaml.safe_load(f.read_text(encoding="utf-8"))["groups"]
    return {
        "apiVersion": "monitoring.coreos.com/v1",
        "kind": "PrometheusRule",
        "metadata": {"name": "uaq-monitor", "labels": LABELS},
        "spec": {"groups": groups},
    }


def render(model_dir: Path) -> list[dict]:
    return [model_configmap(model_dir), prometheus_rule()]


class _Dumper(yaml.SafeDumper):
    """Multi-line strings (the calibration JSON) as literal blocks."""


_Dumper.add_representer(
    str,
    lambda d, s: d.represent_scalar("tag:yaml.org,2002:str", s, style="|" if "\n" in s else None),
)


def main() -> None:
    model_dir = Path(sys.argv[1]) if len(sys.argv) > 1 else ROOT / "models" / "cartpole-energy-dqn"
    sys.stdout.write(yaml.dump_all(render(model_dir), Dumper=_Dumper, sort_keys=False, width=100))


if __name__ == "__main__":
    main()

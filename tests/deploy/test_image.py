"""The container image, without a Docker engine: the Dockerfile's serve-only install steps
(deploy/docker/install-serve.sh on the wheel) in a fresh virtualenv, then the server and the
image's HEALTHCHECK command from it."""

import json
import os
import re
import subprocess
import sys

import pytest
from deploy_env import ROOT
from live_server import request, start, stop

DOCKERFILE = (ROOT / "Dockerfile").read_text()


def runtime_stage() -> str:
    stages = re.split(r"^FROM ", DOCKERFILE, flags=re.M)[1:]
    assert len(stages) >= 2, "multi-stage: a build stage and a runtime stage"
    return stages[-1]


def instruction(stage: str, name: str) -> str:
    """The instruction's text, with line continuations joined."""
    text = stage.replace("\\\n", " ")
    (line,) = [x for x in text.splitlines() if x.startswith(name + " ")]
    return line[len(name) + 1 :].strip()


def test_dockerfile_runtime_stage():
    stage = runtime_stage()
    assert "install-serve.sh" in instruction(stage, "RUN")
    assert int(instruction(stage, "USER")) > 0  # not root
    assert json.loads(instruction(stage, "CMD")) == ["uaq", "serve"]
    health = instruction(stage, "HEALTHCHECK")
    assert "/readyz" in health and "--interval" in health
    assert "torch" not in stage and "[train]" not in DOCKERFILE
    # .dockerignore is an allow-list: everything out, then what the build stage copies.
    rules = [x for x in (ROOT / ".dockerignore").read_text().splitlines() if x and x[0] != "#"]
    assert rules[0] == "*"
    allowed = {r[1:].rstrip("/") for r in rules if r.startswith("!")}
    for copied in re.findall(r"^COPY (?!--)(.+) \S+$", DOCKERFILE, flags=re.M):
        for path in copied.split():
            assert any(path == a or path.startswith(a + "/") for a in allowed), path


def image_env() -> dict[str, str]:
    env = {}
    for part in re.findall(r"(\w+)=(\S+)", instruction(runtime_stage(), "ENV")):
        env[part[0]] = part[1]
    return env


@pytest.mark.slow
def test_serve_only_install_runs_the_server_and_its_healthcheck(tmp_path):
    wheels = tmp_path / "wheels"
    subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q",
         "-w", str(wheels), str(ROOT)],
        check=True, cwd=tmp_path, timeout=300,
    )  # fmt: skip
    venv = tmp_path / "venv"
    subprocess.run(["sh", str(ROOT / "deploy/docker/install-serve.sh"), str(venv), str(wheels)],
                   check=True, timeout=900, capture_output=True)  # fmt: skip
    python = str(venv / "bin" / "python")
    absent = subprocess.run(
        [python, "-c", "import importlib.util as u; "
         "print([m for m in ('torch', 'gymnasium', 'sklearn') if u.find_spec(m)])"],
        capture_output=True, text=True, check=True, cwd=tmp_path,
    ).stdout.strip()  # fmt: skip
    assert absent == "[]"

    env = image_env()
    metrics = tmp_path / "metrics"
    env.update(
        UAQ_HOST="127.0.0.1",
        PROMETHEUS_MULTIPROC_DIR=str(metrics),
        PATH=f"{venv / 'bin'}:{os.environ['PATH']}",
        PYTHONPATH="",
    )
    proc, base = start(tmp_path, env=env, command=[str(venv / "bin" / "uaq")], cwd=tmp_path)
    try:
        status, body = request(base + "/v1/act", {"observation": [0.0, 0.1, 0.0, 0.0]})
        assert status == 200 and json.loads(body)["model"]["name"] == "cartpole-energy-dqn"
        cmd = json.loads(instruction(runtime_stage(), "HEALTHCHECK").split("CMD", 1)[1])
        assert cmd[0] == "python"
        port = base.rsplit(":", 1)[1]
        check = subprocess.run([python, *cmd[1:]], env={**env, "UAQ_PORT": port}, timeout=30,
                               cwd=tmp_path, capture_output=True, text=True)  # fmt: skip
        assert check.returncode == 0, check.stderr
        assert any(metrics.glob("*.db"))  # the image's multiprocess metrics directory is used
    finally:
        stop(proc)
    check = subprocess.run([python, *cmd[1:]], env={**env, "UAQ_PORT": port}, timeout=30,
                           cwd=tmp_path, capture_output=True)  # fmt: skip
    assert check.returncode != 0  # unhealthy once the server is gone

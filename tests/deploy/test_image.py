"""The container image, without a Docker engine: the Dockerfile's serve-only install steps
(deploy/docker/install-serve.sh on the wheel) in a fresh virtualenv, then the server and the
image's HEALTHCHECK command from it."""

import json
import os
import subprocess
import sys

import dockerfile
import pytest
from deploy_env import ROOT, require
from live_server import request, start, stop

DOCKERFILE = ROOT / "Dockerfile"


def runtime_stage() -> dict[str, list]:
    """The last stage's instructions, by the official (BuildKit) parser: name -> [command]."""
    stages: list[dict[str, list]] = []
    for c in dockerfile.parse_file(str(DOCKERFILE)):
        if c.cmd == "FROM":
            stages.append({})
        stages[-1].setdefault(c.cmd, []).append(c)
    assert len(stages) >= 2, "multi-stage: a build stage and a runtime stage"
    return stages[-1]


def test_dockerfile_passes_hadolint():
    hadolint = require("hadolint")
    r = subprocess.run([hadolint, str(DOCKERFILE)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stdout + r.stderr


def test_shell_scripts_pass_shellcheck():
    shellcheck = require("shellcheck")
    scripts = [ROOT / "deploy/docker/install-serve.sh", ROOT / ".ci/run"]
    r = subprocess.run([shellcheck, *map(str, scripts)], capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr


def test_dockerfile_runtime_stage():
    stage = runtime_stage()
    assert any("install-serve.sh" in run.value[0] for run in stage["RUN"])
    (user,) = stage["USER"]
    assert int(user.value[0]) > 0  # not root
    (cmd,) = stage["CMD"]
    assert cmd.json and list(cmd.value) == ["uaq", "serve"]
    (health,) = stage["HEALTHCHECK"]
    assert health.value[0] == "CMD" and "/readyz" in health.value[-1]
    assert any(f.startswith("--interval=") for f in health.flags)
    text = " ".join(c.original for c in dockerfile.parse_file(str(DOCKERFILE)))
    assert "torch" not in text and "[train]" not in text and "[all]" not in text
    # .dockerignore is an allow-list: everything out, then what the build copies in.
    rules = [x for x in (ROOT / ".dockerignore").read_text().splitlines() if x and x[0] != "#"]
    assert rules[0] == "*"
    allowed = {r[1:].rstrip("/") for r in rules if r.startswith("!")}
    for c in dockerfile.parse_file(str(DOCKERFILE)):
        if c.cmd == "COPY" and not c.flags:  # from the build context
            for path in c.value[:-1]:
                assert any(path == a or path.startswith(a + "/") for a in allowed), path


def image_env() -> dict[str, str]:
    env = {}
    for c in runtime_stage()["ENV"]:
        env.update(zip(c.value[::2], c.value[1::2], strict=True))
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
        (health,) = runtime_stage()["HEALTHCHECK"]
        cmd = list(health.value[1:])  # after "CMD"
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

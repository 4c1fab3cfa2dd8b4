"""The README is code: every fenced Python block runs as written, in README order, in a fresh
folder (as a user copying them would), and so does every shell block that is cheap. A shell
block the test does not run is listed in SKIPPED with the reason, so that a new block cannot
go untested silently."""

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

README = Path(__file__).resolve().parents[2] / "README.md"
FENCE = re.compile(r"^```(\w*)\n(.*?)^```", re.MULTILINE | re.DOTALL)

#: First line of each shell block the test does not run -> why.
SKIPPED = {
    'python3 -m venv .venv && .venv/bin/pip install -e ".[train]" && .venv/bin/uaq demo':
        "the set-up command: what a fresh machine runs (tests/wrappers/test_demo.py runs the demo)",
    'python3 -m venv .venv && .venv/bin/pip install -e ".[all]" && .venv/bin/python -m pytest':
        "the test command itself (CI runs it)",
    "uaq train --algo energy-dqn --env CartPole-v1 --steps 100000 --seed 0 --out runs/cp":
        "minutes of training; tests/train/test_cli_pipeline.py runs train, export, calibrate "
        "and evaluate at a small budget",
    "uaq train --algo energy-dqn --env PongNoFrameskip-v4 --steps 200000 --set "
    "learning_starts=20000 --checkpoint-every 25000 --resume --out runs/pong":
        "about an hour of CPU training; tests/train/test_atari.py trains, resumes, exports, "
        "calibrates and serves a Pong agent at a small budget",
    "uaq export runs/cp -o model.onnx                      # checks the graph and torch parity":
        "needs the checkpoint of the training block above (see its reason)",
    "docker build -t uaq-monitor . && docker run --rm -p 8000:8000 -e UAQ_WORKERS=2 uaq-monitor":
        "needs a Docker daemon; tests/deploy checks the Dockerfile and the serve-only install",
    "docker compose -f deploy/compose.yaml up --build":
        "needs a Docker daemon; tests/deploy checks the compose file and runs its Prometheus",
    "uaq serve --port 8000 --on-ood report &  # shadow mode; prints the address it serves on":
        "starts a long-running server; tests/serve/test_app.py sends these bodies and "
        "tests/serve/test_tritonclient.py a real V2 client to a real server",
    "uaq serve --port 8000 &":
        "starts long-running servers; tests/deploy/test_stack.py runs local_config.py and a "
        "real Prometheus against `uaq serve`",
    "python deploy/k8s/render.py models/cartpole-energy-dqn | kubectl apply -f -":
        "needs a cluster; tests/deploy validates the manifests strictly",
}  # fmt: skip


def blocks() -> list[tuple[str, str]]:
    return [(lang, code) for lang, code in FENCE.findall(README.read_text()) if lang]


def test_every_shell_block_is_run_or_skipped_with_a_reason():
    firsts = [code.splitlines()[0] for lang, code in blocks() if lang == "bash"]
    stale = sorted(set(SKIPPED) - set(firsts))
    assert not stale, f"SKIPPED names blocks that are not in the README: {stale}"


@pytest.mark.slow
def test_readme_blocks_run_as_written(tmp_path):
    pytest.importorskip("stable_baselines3")
    pytest.importorskip("fastapi")
    bin_dir = str(Path(sys.executable).parent)
    env = {**os.environ, "PATH": bin_dir + os.pathsep + os.environ.get("PATH", ""),
           "MPLBACKEND": "Agg"}  # fmt: skip
    ran = 0
    for lang, code in blocks():
        if lang == "bash":
            if code.splitlines()[0] in SKIPPED:
                continue
            cmd = ["bash", "-euo", "pipefail", "-c", code]
        elif lang == "python":
            cmd = [sys.executable, "-c", code]
        else:
            continue
        r = subprocess.run(cmd, cwd=tmp_path, env=env, capture_output=True, text=True,
                           timeout=900)  # fmt: skip
        assert r.returncode == 0, f"README block failed:\n{code}\n--- stderr:\n{r.stderr[-3000:]}"
        ran += 1
    assert ran >= 5

"""The README and the docs are code.

Every fenced block of the README and of the concepts and guides pages runs as written, in
the site's order (README first), in one fresh folder, as a user following them would, so a
guide may use a file an earlier page made. A block the test does not run is listed in
SKIPPED, by its first line, with the reason, so that a new block cannot go untested
silently. The site itself builds with ``mkdocs build --strict``, and the README names every
metric the service exposes."""

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
README = ROOT / "README.md"
FENCE = re.compile(r"^```(\w*)\n(.*?)^```", re.MULTILINE | re.DOTALL)
#: The pages whose blocks run, in the site's order (mkdocs.yml's nav) after the README.
RUN_SECTIONS = ("concepts/", "guides/")

#: First line of each block the test does not run -> why.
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
        "the README's newcomer block starts and queries the same server; tests/serve/test_app.py "
        "sends these bodies and tests/serve/test_tritonclient.py a real V2 client to a real server",
    "uaq serve --port 8000 &":
        "starts long-running servers; tests/deploy/test_stack.py runs local_config.py and a "
        "real Prometheus against `uaq serve`",
    "python deploy/k8s/render.py models/cartpole-energy-dqn | kubectl apply -f -":
        "needs a cluster; tests/deploy validates the manifests strictly",
}  # fmt: skip


def pages() -> list[Path]:
    """The README, then the concepts and guides pages in mkdocs.yml's nav order."""
    nav = re.findall(r":\s*([\w/.-]+\.md)\s*$", (ROOT / "mkdocs.yml").read_text(), re.M)
    return [README] + [ROOT / "docs" / p for p in nav if p.startswith(RUN_SECTIONS)]


def blocks() -> list[tuple[Path, str, str]]:
    return [
        (page, lang, code)
        for page in pages()
        for lang, code in FENCE.findall(page.read_text())
        if lang
    ]


def test_the_nav_names_every_concept_and_guide_page():
    listed = set(pages())
    on_disk = {p for s in RUN_SECTIONS for p in (ROOT / "docs" / s).glob("*.md")}
    assert on_disk - listed == set(), (
        "pages missing from mkdocs.yml's nav (their blocks would not run)"
    )


def test_every_skipped_block_exists():
    firsts = {code.splitlines()[0] for _, _, code in blocks()}
    stale = sorted(set(SKIPPED) - firsts)
    assert not stale, f"SKIPPED names blocks that are in no page: {stale}"


def test_the_readme_is_short():
    assert len(README.read_text().splitlines()) <= 250


def test_the_readme_names_every_metric():
    pytest.importorskip("prometheus_client")
    from prometheus_client import CollectorRegistry

    from uaq_monitor import Guard
    from uaq_monitor.serve.metrics import Metrics

    registry = CollectorRegistry()
    Metrics.for_guard(Guard.load("cartpole-energy-dqn", fallback_action=0), registry)
    names = {f.name + ("_total" if f.type == "counter" else "") for f in registry.collect()}
    missing = sorted(n for n in names if f"`{n}" not in README.read_text())
    assert not missing, f"metrics the README's table does not name: {missing}"


@pytest.mark.slow
def test_the_site_builds_strictly(tmp_path):
    pytest.importorskip("mkdocs")
    pytest.importorskip("material")
    r = subprocess.run(
        [sys.executable, "-m", "mkdocs", "build", "--strict", "-d", str(tmp_path / "site")],
        cwd=ROOT, capture_output=True, text=True, timeout=600,
        env={**os.environ, "NO_MKDOCS_2_WARNING": "1", "DISABLE_MKDOCS_2_WARNING": "true"},
    )  # fmt: skip
    assert r.returncode == 0, r.stderr[-3000:]
    for page in ("index.html", "reference/cli/index.html", "reference/http/index.html"):
        assert (tmp_path / "site" / page).is_file(), page
    cli = (tmp_path / "site" / "reference/cli/index.html").read_text()
    assert "uaq calibrate" in cli and "--ood-scenario" in cli


@pytest.mark.slow
def test_the_blocks_run_as_written(tmp_path):
    pytest.importorskip("stable_baselines3")
    pytest.importorskip("fastapi")
    bin_dir = str(Path(sys.executable).parent)
    env = {**os.environ, "PATH": bin_dir + os.pathsep + os.environ.get("PATH", ""),
           "MPLBACKEND": "Agg"}  # fmt: skip
    ran = 0
    for page, lang, code in blocks():
        if code.splitlines()[0] in SKIPPED:
            continue
        if lang == "bash":
            cmd = ["bash", "-euo", "pipefail", "-c", code]
        elif lang == "python":
            cmd = [sys.executable, "-c", code]
        else:
            continue
        r = subprocess.run(cmd, cwd=tmp_path, env=env, capture_output=True, text=True,
                           timeout=900)  # fmt: skip
        where = page.relative_to(ROOT)
        assert r.returncode == 0, f"{where}: block failed:\n{code}\n--- stderr:\n{r.stderr[-3000:]}"
        ran += 1
    assert ran >= 8

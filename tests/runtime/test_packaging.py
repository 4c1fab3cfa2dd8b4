import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.slow
def test_wheel_ships_the_bundled_models(tmp_path):
    subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q",
         "-w", str(tmp_path), str(ROOT)],
        check=True, cwd=tmp_path,
    )  # fmt: skip
    (wheel,) = tmp_path.glob("uaq_monitor-*.whl")
    names = set(zipfile.ZipFile(wheel).namelist())
    for model in ("cartpole-energy-dqn", "cartpole-dqn", "chain-energy-dqn"):
        # the calibration's shift alarm needs its dynamics model
        for f in ("model.onnx", "calibration.json", "calibration.dynamics.onnx", "card.md"):
            assert f"uaq_monitor/bundled/{model}/{f}" in names
    assert not any(n.startswith(("tests/", "benchmarks/", "runs/")) for n in names)
    # Every module of the source tree is in the wheel (the package list is explicit).
    for src in (ROOT / "uaq_monitor").rglob("*.py"):
        assert src.relative_to(ROOT).as_posix() in names

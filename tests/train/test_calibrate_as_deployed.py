"""`uaq calibrate` plays the alarm's nominal episodes the way the guard will run, names the
dynamics file after the calibration, and `uaq evaluate` refuses another model's calibration."""

import json

import pytest
from typer.testing import CliRunner

from uaq_monitor import Guard
from uaq_monitor.artifact import bundled_dir
from uaq_monitor.cli import app
from uaq_monitor.runtime.calibration import Calibration, calibration_files

pytest.importorskip("torch")


def calibrate(*args: str) -> None:
    r = CliRunner().invoke(app, ["calibrate", "--check-episodes", "2",
                                 *args, "--env", "CartPole-v1", "--episodes", "6",
                                 "--alarm-episodes", "8"])  # fmt: skip
    assert r.exit_code == 0, r.output
    return r.output


def test_two_calibrations_in_one_folder_both_load(tmp_path):
    calibrate("cartpole-energy-dqn", "-o", str(tmp_path / "ours.json"))
    calibrate("cartpole-dqn", "-o", str(tmp_path / "vanilla.json"))
    assert (tmp_path / "ours.dynamics.onnx").is_file()
    assert (tmp_path / "vanilla.dynamics.onnx").is_file()
    for name, cal in (("cartpole-energy-dqn", "ours.json"), ("cartpole-dqn", "vanilla.json")):
        g = Guard.load(name, tmp_path / cal, on_ood="abstain")
        assert g.transition is not None and g.new_alarm() is not None
        assert [f.name for f in calibration_files(tmp_path / cal)] == [
            cal, cal.replace(".json", ".dynamics.onnx")]  # fmt: skip


def test_the_alarm_is_calibrated_on_the_deployments_own_episodes(tmp_path):
    out = calibrate("cartpole-energy-dqn", "-o", str(tmp_path / "report.json"))
    assert "as deployed with on_ood=report" in out
    calibrate("cartpole-energy-dqn", "-o", str(tmp_path / "fallback.json"), "--on-ood",
              "fallback", "--fallback-action", "0")  # fmt: skip
    report = Calibration.load(tmp_path / "report.json").alarm
    fallback = Calibration.load(tmp_path / "fallback.json").alarm
    assert report["deployment"]["on_ood"] == "report"
    assert fallback["deployment"] == {"on_ood": "fallback", "fallback_action": 0,
                                      "noop_action": None, "fallback_policy": None}  # fmt: skip
    # a constant push on every flagged state tips the pole: those are other episodes
    assert report["mean_return"] == 500.0 and fallback["mean_return"] < 450.0
    r = CliRunner().invoke(
        app,
        [
            "calibrate",
            "--check-episodes",
            "2",
            "cartpole-energy-dqn",
            "--env",
            "CartPole-v1",
            "--on-ood",
            "fallback",
            "-o",
            str(tmp_path / "x.json"),
        ],
    )
    assert r.exit_code != 0 and "fallback" in r.output and "Traceback" not in r.output


def test_evaluate_refuses_another_models_calibration_in_every_mode():
    other = bundled_dir() / "cartpole-energy-dqn" / "calibration.json"
    for extra in ([], ["--ood-scenario", "cartpole-diagonal"]):
        r = CliRunner().invoke(
            app,
            [
                "evaluate",
                "cartpole-dqn",
                "--calibration",
                str(other),
                "--env",
                "CartPole-v1",
                "--episodes",
                "2",
                *extra,
            ],
        )
        assert r.exit_code != 0 and "calibration is for model cartpole-energy-dqn" in r.output
        assert "Traceback" not in r.output
    assert json.loads(other.read_text())["model_name"] == "cartpole-energy-dqn"

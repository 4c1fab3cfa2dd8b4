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


def calibrate(*args: str, alarm_episodes: int = 8) -> None:
    r = CliRunner().invoke(app, ["calibrate", "--check-episodes", "2",
                                 *args, "--env", "CartPole-v1", "--episodes", "6",
                                 "--alarm-episodes", str(alarm_episodes)])  # fmt: skip
    assert r.exit_code == 0, r.output
    return r.output


#: The bundled agent's fitted dynamics model: the tests of how the alarm's episodes are played
#: take it instead of fitting one per calibration (the first test fits them).
DYNAMICS = ("--transition-model",
            str(bundled_dir() / "cartpole-energy-dqn" / "calibration.dynamics.onnx"))  # fmt: skip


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
    out = calibrate("cartpole-energy-dqn", *DYNAMICS, "-o", str(tmp_path / "report.json"))
    assert "as deployed with on_ood=report" in out
    calibrate("cartpole-energy-dqn", *DYNAMICS, "-o", str(tmp_path / "fallback.json"),
              "--on-ood", "fallback", "--fallback-action", "0")  # fmt: skip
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


def test_an_alarm_confidence_raises_the_thresholds_on_the_same_episodes(tmp_path):
    """`--alarm-confidence 0.95` holds the rate for this calibration with that probability:
    on the same 40 nominal episodes (same seed) every threshold is at least the average
    rule's, and the budget's main parts' higher; the record says which rule it used."""
    args = ["cartpole-energy-dqn", "--alarm-rate", "1.0", *DYNAMICS]
    calibrate(*args, "-o", str(tmp_path / "average.json"), alarm_episodes=40)
    out = calibrate(*args, "--alarm-confidence", "0.95", "-o", str(tmp_path / "sure.json"),
                    alarm_episodes=40)  # fmt: skip
    assert "(with confidence 0.95)" in out
    average = Calibration.load(tmp_path / "average.json").alarm
    sure = Calibration.load(tmp_path / "sure.json").alarm
    assert average["confidence"] is None and sure["confidence"] == 0.95
    assert average["episodes"] == sure["episodes"] == 40
    h = {name: (average["settings"][name]["h"], part["h"])
         for name, part in sure["settings"].items()}  # fmt: skip
    assert all(b >= a for a, b in h.values())
    assert h["energy"][1] > h["energy"][0] and h["transition"][1] > h["transition"][0]
    bad = ["--alarm-confidence", "1.5", "-o", str(tmp_path / "x.json")]
    r = CliRunner().invoke(app, ["calibrate", *args, "--env", "CartPole-v1", *bad])
    assert r.exit_code != 0 and "--alarm-confidence must be in (0, 1)" in r.output
    assert "Traceback" not in r.output


def test_dynamics_none_calibrates_the_energy_alone_and_a_frame_model_is_refused(tmp_path):
    out = calibrate("cartpole-energy-dqn", "--dynamics", "none", "-o", str(tmp_path / "c.json"))
    assert "no dynamics model (--dynamics none): the alarm watches the energy" in out
    assert not (tmp_path / "c.dynamics.onnx").exists()
    alarm = Calibration.load(tmp_path / "c.json").alarm
    assert alarm["transition_model"] is None
    assert set(alarm["settings"]) <= {"energy", "energy_fast"}
    g = Guard.load("cartpole-energy-dqn", tmp_path / "c.json", on_ood="abstain")
    assert g.transition is None and g.new_alarm().part_names[0] == "energy"
    refused = [
        ("inverse", "--dynamics inverse is a model of frame observations"),
        ("forest", "--dynamics is one of auto, ridge"),
        ("auto --fit-transitions 0", "--fit-transitions must be at least 1"),
    ]
    for kind, why in refused:
        r = CliRunner().invoke(app, ["calibrate", "cartpole-energy-dqn", "--env", "CartPole-v1",
                                     "--episodes", "2", "--dynamics", *kind.split(),
                                     "-o", str(tmp_path / "refused.json")])  # fmt: skip
        assert r.exit_code != 0 and why in r.output, r.output
        assert not (tmp_path / "refused.json").exists()

import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("gymnasium")


@pytest.fixture(scope="session")
def alarm_calibration(tmp_path_factory):
    """`uaq calibrate` of the bundled CartPole agent with the shift alarm (a fitted dynamics
    model next to calibration.json): the calibration file's path."""
    from typer.testing import CliRunner

    from uaq_monitor.cli import app

    d = tmp_path_factory.mktemp("alarm-cal")
    r = CliRunner().invoke(app, ["calibrate", "--check-episodes", "2",
                                 "cartpole-energy-dqn", "--env", "CartPole-v1",
                                 "--episodes", "10", "--alarm-episodes", "40",
                                 "-o", str(d / "calibration.json")])  # fmt: skip
    assert r.exit_code == 0, r.output
    assert "shift alarm: CUSUM on energy + transition + observer" in r.output
    return d / "calibration.json"

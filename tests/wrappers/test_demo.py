import gymnasium as gym
import numpy as np
import pytest
from typer.testing import CliRunner

from uaq_monitor.cli import app
from uaq_monitor.envs.shifts import ShiftedCartPole
from uaq_monitor.evaluation.demo import run_demo


def rollout(env, steps, seed=3):
    obs, _ = env.reset(seed=seed)
    out = [obs]
    for _ in range(steps):
        obs, *_ = env.step(1 if obs[2] > 0 else 0)
        out.append(obs)
    return np.array(out)


def test_no_change_before_the_onset_then_the_fault():
    plain = rollout(gym.make("CartPole-v1"), 12)
    for sc in ("sensor-shutdown", "sensor-calibration"):
        env = ShiftedCartPole(gym.make("CartPole-v1"), sc, onset=10, seed=1)
        shifted = rollout(env, 12)
        assert np.array_equal(shifted[:10], plain[:10])
        k = env.sensor
        if sc == "sensor-shutdown":
            assert np.all(shifted[10:, k] == 0.0)
        else:
            assert np.allclose(shifted[10:, k], 3 * plain[10:, k])
    ood = rollout(ShiftedCartPole(gym.make("CartPole-v1"), "paper-ood", onset=5, seed=0), 8)
    assert np.all(ood[5:] == ood[5:, :1]) and np.abs(ood[5:]).max() <= 5


def test_physics_changes_are_real_and_reset():
    env = ShiftedCartPole(gym.make("CartPole-v1"), "physics-length", onset=2, seed=0)
    base = env.unwrapped
    env.reset(seed=0)
    nominal = (base.length, base.polemass_length)
    env.step(0)
    env.step(0)
    assert base.length == pytest.approx(3 * nominal[0])
    assert base.polemass_length == pytest.approx(base.masspole * base.length)  # derived updated
    env.reset(seed=0)
    assert (base.length, base.polemass_length) == nominal
    with pytest.raises(ValueError, match="unknown scenario"):
        ShiftedCartPole(gym.make("CartPole-v1"), "meteor", onset=1)


def test_demo_detects_the_paper_states_and_writes_the_plot(tmp_path):
    pytest.importorskip("matplotlib")
    png = tmp_path / "demo.png"
    rows, table = run_demo(scenarios=("paper-ood", "sensor-noise"), episodes=2, onset=50,
                           out_png=png, progress=False)  # fmt: skip
    by = {r["scenario"]: r for r in rows}
    assert by["paper-ood"]["state_detection_rate"] == 1.0
    assert by["paper-ood"]["state_delay"] <= 2
    assert png.is_file() and png.stat().st_size > 10_000
    assert "| paper-ood |" in table


def test_demo_cli(tmp_path):
    pytest.importorskip("matplotlib")
    r = CliRunner().invoke(app, ["demo", "--episodes", "1", "--no-progress", "--png",
                                 str(tmp_path / "d.png")])  # fmt: skip
    assert r.exit_code == 0, r.output
    assert "false alarms" in r.output and (tmp_path / "d.png").is_file()
    bad = CliRunner().invoke(app, ["demo", "--model", "chain-energy-dqn", "--no-progress"])
    assert bad.exit_code == 2 and "drives CartPole" in bad.output

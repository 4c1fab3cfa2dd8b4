"""The shift alarm beyond CartPole: an observer that cannot diverge into the alarm, and
`uaq calibrate --env` that writes the alarm and its dynamics model in the other classic worlds
and in a user's own ``module:Env-v0`` world, never a traceback."""

import json
import textwrap

import numpy as np
import pytest
from typer.testing import CliRunner

from uaq_monitor.cli import app

pytest.importorskip("torch")


def unstable_runs(n_runs: int = 30, steps: int = 150, seed: int = 0):
    """Transitions of x1' = 1.8 x1 + 0.5 u + noise (u in {-1, 0, 1}, chosen to hold x1 near
    0) beside a stable x2' = 0.5 x2 + noise: closed-loop stable, but the open-loop error of an
    observer with gain g grows by 1.8 (1 - g) per step, so g = 0.3 diverges and g = 0.5 does
    not."""
    rng = np.random.default_rng(seed)
    xs, acts, nexts = [], [], []
    gain = np.array([1.8, 0.5])
    for _ in range(n_runs):
        x = rng.normal(0, 0.1, 2)
        for _ in range(steps):
            a = int(np.argmin([abs(1.8 * x[0] + 0.5 * u) for u in (-1, 0, 1)]))
            y = gain * x + np.array([0.5 * (a - 1), 0.0]) + rng.normal(0, 0.02, 2)
            xs.append(x), acts.append(a), nexts.append(y)
            x = y
    return np.array(xs, np.float32), np.array(acts), np.array(nexts, np.float32)


def test_an_observer_that_would_diverge_gets_a_stable_gain_and_restarts_at_run_time(tmp_path):
    from uaq_monitor.runtime.transition import TransitionMonitor
    from uaq_monitor.train.dynamics import export_dynamics, fit_dynamics

    x, a, y = unstable_runs()
    model, record = fit_dynamics(x, a, y, n_actions=3)
    tried = record["observer_gain_choice"]["restarts_by_gain"]
    assert tried["0.3"] > 0  # the default gain's estimate leaves the fit's range
    assert record["observer_gain"] > 0.3 and tried[str(record["observer_gain"])] == 0
    assert np.isfinite(record["observer_residual_std"]).all()
    path = tmp_path / "dyn.onnx"
    export_dynamics(model, path, env_id=None, fit=record)
    mon = TransitionMonitor.load(path)
    one, observer = mon.episode_scores(x[:150], a[:150], y[:150])
    assert np.isfinite(one).all() and np.isfinite(observer).all()
    # an estimate far outside the nominal range: a restart, with finite scores
    r = mon.step_batch(np.full((1, 2), 1e6, np.float32), x[:1], a[:1], y[:1])
    assert r.restarted.tolist() == [True] and np.isnan(r.estimate).all()
    assert np.isfinite(r.observer_score).all() and np.isfinite(r.transition_score).all()
    assert r.innovation.shape == (1, 2)


USER_ENV = '''
import gymnasium as gym
import numpy as np


class Drift(gym.Env):
    """A user's world: a 3-d state pushed by one of 3 actions, ends after 80 steps."""

    observation_space = gym.spaces.Box(-10.0, 10.0, (3,), np.float32)
    action_space = gym.spaces.Discrete(3)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.x = self.np_random.normal(0, 0.1, 3).astype(np.float32)
        return self.x.copy(), {}

    def step(self, action):
        self.x = (0.9 * self.x + 0.1 * (int(action) - 1)
                  + self.np_random.normal(0, 0.01, 3)).astype(np.float32)
        return self.x.copy(), -float(np.abs(self.x).sum()), False, False, {}


gym.register("Drift-v0", entry_point=Drift, max_episode_steps=80)
'''


@pytest.mark.parametrize("env", ["Acrobot-v1", "MountainCar-v0", "LunarLander-v3",
                                 "userworld:Drift-v0"])  # fmt: skip
def test_calibrate_writes_the_alarm_and_its_dynamics_model_in_any_world(env, tmp_path,
                                                                        monkeypatch):  # fmt: skip
    if env.startswith("LunarLander"):
        pytest.importorskip("Box2D")
    (tmp_path / "userworld.py").write_text(textwrap.dedent(USER_ENV))
    monkeypatch.syspath_prepend(str(tmp_path))
    run = CliRunner().invoke
    r = run(app, ["train", "--env", env, "--steps", "600", "--no-progress",
                  "--out", str(tmp_path / "run"), "--set", "learning_starts=300",
                  "--set", "train_freq=100", "--set", "gradient_steps=5",
                  "--set", "eval_episodes=1"])  # fmt: skip
    assert r.exit_code == 0, r.output
    assert "hyperparameters:" in r.output
    r = run(app, ["export", str(tmp_path / "run"), "--out", str(tmp_path / "m.onnx")])
    assert r.exit_code == 0, r.output
    cal = tmp_path / "cal.json"
    r = run(app, ["calibrate", str(tmp_path / "m.onnx"), "--env", env, "--episodes", "3",
                  "--alarm-episodes", "6", "--check-episodes", "2", "-o", str(cal)])  # fmt: skip
    assert r.exit_code == 0, r.output
    assert "Traceback" not in r.output
    alarm = json.loads(cal.read_text())["alarm"]
    assert {"energy", "transition"} <= set(alarm["settings"])
    assert (tmp_path / "cal.dynamics.onnx").is_file()
    assert alarm["check"]["episodes"] == 2 and "shift alarm check on 2 fresh" in r.output
    # where a fresh episode alarmed, the check says how many of them had the lowest returns
    assert ("of the alarmed, " in r.output) == (alarm["check"]["alarmed"] > 0)
    # both dynamics models were fit, and the file says which was kept and why
    from uaq_monitor.runtime.transition import TransitionMonitor

    choice = TransitionMonitor.load(tmp_path / "cal.dynamics.onnx").metadata["fit"]["model_choice"]
    assert set(choice["heldout_loglik"]) == {"ridge", "ensemble", "hybrid"}
    assert f"dynamics model: {choice['chosen']}" in r.output
    # LunarLander's leg contacts are flags (those the untrained lander touched with): the file
    # has the contact tail count, the alarm watches it (a part whose six nominal episodes never
    # move is left out, and said so); the other worlds have none
    mon = TransitionMonitor.load(tmp_path / "cal.dynamics.onnx")
    tail = mon.has_tail
    assert tail == env.startswith("LunarLander")
    flags = mon.metadata["fit"]["tail"]["flags"] if tail else None
    assert not tail or (set(flags) <= {6, 7} and f"contact tail count: flags {flags}" in r.output)
    assert ("tail" in alarm["settings"] or "leaves out its tail part" in r.output) == tail

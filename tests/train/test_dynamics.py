"""The transition monitor: the dynamics model's ONNX export and its score."""

import numpy as np
import pytest
import torch

from uaq_monitor.errors import ArtifactError, ConfigError, ObservationError
from uaq_monitor.runtime.transition import TransitionMonitor
from uaq_monitor.train.dynamics import export_dynamics, fit_dynamics


def linear_system(rng, n):
    """s' = s + 0.1 * A s + 0.05 * (2a - 1) * b: exactly representable by the model."""
    a_mat = np.array([[0, 1, 0], [0, 0, 1], [-1, 0, 0]], np.float32)
    b = np.array([0.0, 1.0, 0.5], np.float32)
    s = rng.normal(0, 1, (n, 3)).astype(np.float32)
    act = rng.integers(2, size=n)
    nxt = s + 0.1 * s @ a_mat.T + 0.05 * (2 * act[:, None] - 1) * b
    return s, act, nxt.astype(np.float32)


@pytest.fixture
def monitor(tmp_path):
    rng = np.random.default_rng(0)
    s, a, nxt = linear_system(rng, 2000)
    nxt = nxt + rng.normal(0, 0.01, nxt.shape).astype(np.float32)  # nominal noise
    model, record = fit_dynamics(s, a, nxt, n_actions=2)
    np.testing.assert_allclose(record["residual_std"], 0.01, rtol=0.15)
    meta = export_dynamics(model, tmp_path / "dyn.onnx", env_id="test", fit=record)
    assert meta["score_direction"] == "higher_is_in_distribution"
    return model, TransitionMonitor.load(tmp_path / "dyn.onnx")


def test_export_parity_and_the_score_of_known_transitions(monitor):
    model, mon = monitor
    rng = np.random.default_rng(1)
    s, a, nxt = linear_system(rng, 500)
    got = mon.score_batch(s, a, nxt)
    with torch.no_grad():
        want = model(torch.from_numpy(s), torch.from_numpy(a), torch.from_numpy(nxt))[2]
    np.testing.assert_allclose(got, want.numpy(), rtol=1e-4, atol=1e-5)
    # the true next state (no noise): a squared error far below the nominal noise -> ~0
    assert np.median(got) > -0.1
    # a 10-sigma error on one dimension: log(1 + 100 / 3) ~ 3.5 below
    off = nxt.copy()
    off[:, 0] += 0.1
    assert np.median(mon.score_batch(s, a, off)) < -3.0
    # the wrong action is another transition
    assert np.median(mon.score_batch(s, 1 - a, nxt)) < np.median(got) - 1.0
    assert mon.score(s[0], int(a[0]), nxt[0]) == pytest.approx(got[0], abs=1e-5)
    assert np.isnan(mon.score(s[0], 0, np.full(3, np.nan)))


def test_bad_inputs(monitor, tmp_path):
    _, mon = monitor
    s = np.zeros((2, 3), np.float32)
    with pytest.raises(ObservationError, match="expected obs"):
        mon.score_batch(s, [0, 1], np.zeros((2, 4)))
    with pytest.raises(ObservationError, match="actions must be in 0..1"):
        mon.score_batch(s, [0, 2], s)
    with pytest.raises(ConfigError, match="at least 50"):
        fit_dynamics(s, [0, 1], s, n_actions=2)
    (tmp_path / "x.onnx").write_bytes(b"nope")
    with pytest.raises(ArtifactError, match="not a loadable ONNX"):
        TransitionMonitor.load(tmp_path / "x.onnx")
    with pytest.raises(ArtifactError, match="not a uaq-monitor transition model"):
        TransitionMonitor.load("models/cartpole-energy-dqn/model.onnx")

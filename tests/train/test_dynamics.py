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


def stable_system(rng, n, gain=0.9, obs_noise=0.05):
    """One run of s' = gain * s + 0.2 * (2a - 1) + small process noise, observed with white
    noise: a state the observer can follow."""
    s, xs, acts = np.zeros(3, np.float32), [], []
    for _ in range(n + 1):
        xs.append(s + rng.normal(0, obs_noise, 3))
        a = int(rng.integers(2))
        acts.append(a)
        s = gain * s + 0.2 * (2 * a - 1) + rng.normal(0, 0.01, 3)
    x = np.asarray(xs, np.float32)
    return x[:-1], np.asarray(acts[:-1]), x[1:]


def test_the_observer_catches_a_slow_change_that_sensor_noise_hides_from_one_step(tmp_path):
    from uaq_monitor.runtime.transition import TransitionTrack

    rng = np.random.default_rng(0)
    model, record = fit_dynamics(*stable_system(rng, 4000), n_actions=2)
    assert record["n_runs"] == 1 and record["observer_gain"] > 0
    export_dynamics(model, tmp_path / "dyn.onnx", env_id="test", fit=record)
    mon = TransitionMonitor.load(tmp_path / "dyn.onnx")
    nominal = stable_system(rng, 2000)
    shifted = stable_system(rng, 2000, gain=0.8)  # a change the noise hides step by step
    (one_n, obs_n), (one_s, obs_s) = mon.episode_scores(*nominal), mon.episode_scores(*shifted)

    def separation(n, s):  # drop of the median in nominal robust scales
        return (np.median(n) - np.median(s)) / (1.4826 * np.median(np.abs(n - np.median(n))))

    assert separation(obs_n, obs_s) > 2 * separation(one_n, one_s)
    # the graph's observer score is the module's, along the same estimates
    track = TransitionTrack(mon)
    x, a, y = nominal
    got = [track.update(x[t], int(a[t]), y[t]) for t in range(50)]
    np.testing.assert_allclose([g[1] for g in got], obs_n[:50], rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose([g[0] for g in got], one_n[:50], rtol=1e-5, atol=1e-6)
    est = x[0]
    with torch.no_grad():
        for t in range(3):
            blend = est + record["observer_gain"] * (x[t] - est)
            mean, _, _, want, _ = model(torch.from_numpy(blend[None]), torch.tensor([a[t]]),
                                     torch.from_numpy(y[t : t + 1]))  # fmt: skip
            est = mean[0].numpy()
            assert obs_n[t] == pytest.approx(float(want[0]), rel=1e-4, abs=1e-5)
    # a reset starts the estimate again at the observation: the first step of a run
    track.reset()
    assert track.update(x[0], int(a[0]), y[0])[1] == pytest.approx(obs_n[0], abs=1e-6)
    # a non-finite observation: NaN scores, and the estimate starts again after it
    assert all(np.isnan(v) for v in track.update(np.full(3, np.nan), 0, y[1]))
    assert track.estimate is None


def test_a_schema_1_dynamics_model_still_loads_without_an_observer(monitor, tmp_path):
    import json

    import onnx

    from uaq_monitor.runtime.transition import METADATA_KEY, TransitionTrack

    m = onnx.load(str(tmp_path / "dyn.onnx"))
    entry = next(p for p in m.metadata_props if p.key == METADATA_KEY)
    meta = json.loads(entry.value)
    meta["schema_version"] = 1
    for k in ("observer_gain", "observer_output"):
        meta.pop(k)
    entry.value = json.dumps(meta)
    onnx.save(m, str(tmp_path / "v1.onnx"))
    old = TransitionMonitor.load(tmp_path / "v1.onnx")
    assert old.observer_gain is None
    s, a, nxt = linear_system(np.random.default_rng(2), 20)
    one, observer = old.episode_scores(s, a, nxt)
    assert observer is None and one.shape == (20,)
    score, obs_score = TransitionTrack(old).update(s[0], int(a[0]), nxt[0])
    assert obs_score is None and score == pytest.approx(one[0], abs=1e-6)


def test_held_out_transitions_are_whole_runs():
    rng = np.random.default_rng(3)
    runs = [stable_system(rng, 100) for _ in range(10)]
    x, a, y = (np.concatenate(parts) for parts in zip(*runs, strict=True))
    _, record = fit_dynamics(x, a, y, n_actions=2)
    assert record["n_runs"] == 10 and record["n_heldout"] == 200  # two of the ten runs


def contact_system(rng, runs, steps=60):
    """Runs of a 2-d world whose noise depends on the state (a rough floor where s0 > 0.5,
    a smooth one below) and whose drift is not quadratic: the learned model's case."""
    xs, acts, ys = [], [], []
    for _ in range(runs):
        s = rng.uniform(-1, 1, 2).astype(np.float32)
        for _ in range(steps):
            a = int(rng.integers(2))
            noise = 0.002 + 0.1 * (s[0] > 0.5)
            nxt = s + 0.15 * np.tanh(3 * s[::-1]) * (2 * a - 1) + rng.normal(0, noise, 2)
            nxt = np.clip(nxt, -1.5, 1.5).astype(np.float32)
            xs.append(s), acts.append(a), ys.append(nxt)
            s = nxt
    return np.asarray(xs, np.float32), np.asarray(acts), np.asarray(ys, np.float32)


def test_the_fit_chooses_by_held_out_likelihood_and_the_learned_models_export_with_parity(
    tmp_path, monitor
):
    rng = np.random.default_rng(4)
    x, a, y = contact_system(rng, 80)
    model, record = fit_dynamics(x, a, y, n_actions=2)
    choice = record["model_choice"]
    lik = choice["heldout_loglik"]
    # a learned model, the more likely of the two, clearly ahead of the ridge model
    assert choice["chosen"] == max(("ensemble", "hybrid"), key=lik.__getitem__)
    assert lik[choice["chosen"]] > lik["ridge"] + 1.0
    kinds = {"ensemble": "mlp-ensemble-gaussian", "hybrid": "ridge-plus-mlp-ensemble-gaussian"}
    assert record["kind"] == kinds[choice["chosen"]]
    # where the world is what the ridge model can write, the ridge model is kept
    assert monitor[1].metadata["fit"]["model_choice"]["chosen"] == "ridge"
    fx, fa, fy = contact_system(rng, 20)
    other = "hybrid" if choice["chosen"] == "ensemble" else "ensemble"
    fits = {choice["chosen"]: (model, record), other: fit_dynamics(x, a, y, 2, kind=other)}
    for kind, (m, rec) in fits.items():
        export_dynamics(m, tmp_path / f"{kind}.onnx", env_id="test", fit=rec)
        loaded = TransitionMonitor.load(tmp_path / f"{kind}.onnx")
        assert loaded.metadata["kind"] == kinds[kind]
        got = loaded.outputs(["transition_score", "innovation", "pred_var"], fx, fa, fy)
        with torch.no_grad():
            want = m(*(torch.from_numpy(v) for v in (fx, fa, fy)))
        np.testing.assert_allclose(got[0], want[2].numpy(), rtol=1e-4, atol=1e-4)
        np.testing.assert_allclose(got[1], want[4].numpy(), rtol=1e-3, atol=1e-3)
        if kind == "ensemble":
            mon = loaded
    got = mon.outputs(["transition_score", "innovation", "pred_var"], fx, fa, fy)
    # calibrated: fresh nominal innovations have about unit variance; the predicted
    # variance follows the state (the rough floor's is far larger)
    assert 0.6 < got[1].var() < 1.6
    rough = fx[:, 0] > 0.6
    assert np.median(got[2][rough, 0]) > 20 * np.median(got[2][fx[:, 0] < 0.4, 0])
    # a small change on the smooth floor: the state's own variance shows it, the ridge
    # model's one variance for the world hides it
    ridge, ridge_record = fit_dynamics(x, a, y, n_actions=2, kind="ridge")
    export_dynamics(ridge, tmp_path / "ridge.onnx", env_id="test", fit=ridge_record)
    ridge_mon = TransitionMonitor.load(tmp_path / "ridge.onnx")
    smooth = fx[:, 0] < 0.4
    off = fy.copy()
    off[:, 1] += 0.03

    def drop(m):
        return np.median(m.score_batch(fx, fa, fy)[smooth]) - np.median(
            m.score_batch(fx, fa, off)[smooth]
        )

    assert drop(mon) > 1.0 and drop(mon) > 3 * drop(ridge_mon)
    with pytest.raises(ConfigError, match="one of auto, ridge, ensemble, hybrid"):
        fit_dynamics(x, a, y, n_actions=2, kind="gp")


def test_the_hybrid_keeps_what_the_ridge_model_writes_and_learns_the_rest():
    # a position integrated exactly from its velocity (the ridge model's case) and a velocity
    # driven by a force the quadratic features cannot write (sin 3x, the ensemble's case)
    rng = np.random.default_rng(5)
    xs, acts, ys = [], [], []
    for _ in range(60):
        s = rng.uniform(-1, 1, 2).astype(np.float32)
        for _ in range(60):
            a = int(rng.integers(2))
            v = 0.9 * s[1] + 0.1 * np.sin(3 * s[0]) + 0.05 * (2 * a - 1) + rng.normal(0, 1e-3)
            nxt = np.array([s[0] + 0.1 * s[1], v], np.float32)
            xs.append(s), acts.append(a), ys.append(nxt)
            s = nxt
    x, a, y = np.asarray(xs, np.float32), np.asarray(acts), np.asarray(ys, np.float32)
    _, record = fit_dynamics(x, a, y, n_actions=2)
    lik = record["model_choice"]["heldout_loglik"]
    assert record["model_choice"]["chosen"] == "hybrid"
    assert lik["hybrid"] > max(lik["ridge"], lik["ensemble"])
    # the exact dimension stays exact (the ensemble alone learns it to its own precision),
    # the force is learnt (the ridge model alone leaves it in the velocity's residual)
    sd = {k: fit_dynamics(x, a, y, n_actions=2, kind=k)[1]["residual_std"]
          for k in ("ridge", "ensemble")}  # fmt: skip
    assert record["residual_std"][0] < sd["ensemble"][0] / 10
    assert record["residual_std"][1] < sd["ridge"][1] / 3

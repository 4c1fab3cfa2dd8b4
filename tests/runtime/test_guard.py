import subprocess
import sys

import numpy as np
import pytest
from tiny_onnx import energy_of, linear_model

from uaq_monitor import Guard
from uaq_monitor.errors import CalibrationError, ConfigError, ObservationError, UAQError
from uaq_monitor.runtime.calibration import calibrate_scores

ID = np.array([1.0, 2.0, 3.0, 0.0], np.float32)  # energy ~ 6.9
LOW = np.array([-3.0, -3.0, -3.0, 3.0], np.float32)  # energy ~ -3.5


def test_in_distribution_and_below_threshold(model_path):
    g = Guard.load(model_path, threshold=1.0, fallback_action=0)
    d = g.decide(ID)
    assert d.in_distribution and not d.fallback_used and d.reason == "in_distribution"
    assert d.action == d.requested_action == 1
    assert d.energy == pytest.approx(energy_of(ID), rel=1e-5) and d.threshold == 1.0
    o = g.decide(LOW)
    assert not o.in_distribution and o.fallback_used and o.reason == "below_threshold"
    assert o.action == 0 and o.requested_action is not None
    assert g.counts["in_distribution"] == 1 and g.counts["below_threshold"] == 1


def test_abstain_and_fallback_policy(model_path):
    g = Guard.load(model_path, threshold=1.0, on_ood="abstain")
    d = g.decide(LOW)
    assert d.action is None and not d.fallback_used and g(LOW) is None
    seen = []
    p = Guard.load(model_path, threshold=1.0, fallback_policy=lambda o: seen.append(o) or 1)
    assert p.decide(LOW).action == 1 and np.array_equal(seen[0], LOW)


def test_a_failing_fallback_policy_never_crashes_the_loop(model_path):
    def broken(obs):
        raise RuntimeError("planner down")

    g = Guard.load(model_path, threshold=1.0, fallback_policy=broken, fallback_action=0)
    assert g.decide(LOW).action == 0 and g.counts["fallback_error"] == 1
    g = Guard.load(model_path, threshold=1.0, fallback_policy=lambda o: 9)  # not an action
    d = g.decide(LOW)
    assert d.action is None and not d.fallback_used and g.counts["fallback_error"] == 1
    with pytest.raises(UAQError, match="fallback policy failed"):
        Guard.load(model_path, threshold=1.0, fallback_policy=broken, strict=True).decide(LOW)


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_observation_takes_the_fallback(model_path, bad):
    g = Guard.load(model_path, threshold=1.0, fallback_action=0)
    x = ID.copy()
    x[2] = bad
    d = g.decide(x)
    assert (d.reason, d.action, d.fallback_used, d.requested_action) == (
        "non_finite_observation",
        0,
        True,
        None,
    )
    assert np.isnan(d.energy) and g.counts["non_finite_observation"] == 1


def test_non_finite_output_and_inference_errors(tmp_path):
    nan_model = linear_model(tmp_path / "nan.onnx", log_energy=True)  # log of a negative
    g = Guard.load(nan_model, threshold=0.0, fallback_action=0)
    d = g.decide(LOW)
    assert d.reason == "non_finite_output" and d.action == 0
    with pytest.raises(UAQError):
        Guard.load(nan_model, threshold=0.0, fallback_action=0, strict=True).decide(LOW)
    failing = linear_model(tmp_path / "fail.onnx", reshape_to=[3, -1])  # 4 values won't reshape
    g = Guard.load(failing, threshold=0.0, fallback_action=1)
    d = g.decide(ID)
    assert d.reason == "inference_error" and d.action == 1 and g.counts["inference_error"] == 1
    with pytest.raises(UAQError, match="inference failed"):
        Guard.load(failing, threshold=0.0, fallback_action=1, strict=True).decide(ID)


def test_wrong_shape_names_expected_and_received(model_path):
    g = Guard.load(model_path, threshold=1.0, fallback_action=0)
    with pytest.raises(ObservationError, match=r"expected observation shape \[4\], got \[3\]"):
        g.decide(np.zeros(3))
    with pytest.raises(ObservationError, match=r"\[B, 4\], got \[2, 5\]"):
        g.decide_batch(np.zeros((2, 5)))
    with pytest.raises(ObservationError, match="not numeric"):
        g.decide(["a", "b", "c", "d"])


def test_batch_equals_single_decisions_and_empty_batch(model_path):
    g = Guard.load(model_path, threshold=1.0, fallback_action=0)
    rng = np.random.default_rng(0)
    x = rng.normal(0, 2, (64, 4)).astype(np.float32)
    x[5, 1] = np.nan
    b = g.decide_batch(x)
    assert len(b) == 64
    for i in range(64):
        s = g.decide(x[i])
        got = b[i]
        assert (got.action, got.requested_action, got.reason, got.fallback_used) == (
            s.action,
            s.requested_action,
            s.reason,
            s.fallback_used,
        )
        assert got.energy == pytest.approx(s.energy, nan_ok=True)
    assert b[5].reason == "non_finite_observation"
    empty = g.decide_batch(np.zeros((0, 4), np.float32))
    assert len(empty) == 0 and empty.action.dtype == np.int64
    assert b.q_values is None


def test_batch_q_values_come_from_the_same_model_call(model_path):
    g = Guard.load(model_path, threshold=1.0, fallback_action=0)
    x = np.stack([ID, LOW, ID])
    x[1, 0] = np.nan
    b = g.decide_batch(x, q_values=True)
    (q,) = g.artifact.session.run(["q_values"], {"obs": x[[0, 2]]})
    assert b.q_values.shape == (3, g.artifact.n_actions) and b.q_values.dtype == np.float32
    np.testing.assert_array_equal(b.q_values[[0, 2]], q)
    assert np.isnan(b.q_values[1]).all()  # the model did not run on the NaN row
    assert list(b.reason) == ["in_distribution", "non_finite_observation", "in_distribution"]
    assert b.q_values[0].argmax() == b.action[0]


def test_no_threshold_no_guard(model_path):
    with pytest.raises(CalibrationError, match="uaq calibrate"):
        Guard.load(model_path, fallback_action=0)
    with pytest.raises(ConfigError, match="fallback_action or fallback_policy"):
        Guard.load(model_path, threshold=1.0)
    with pytest.raises(ConfigError, match="fallback_action must be in 0..1"):
        Guard.load(model_path, threshold=1.0, fallback_action=7)


def test_calibration_is_paired_with_its_model(tmp_path, model_path):
    from uaq_monitor.artifact import load_artifact

    art = load_artifact(model_path)
    cal = calibrate_scores(
        energy_of(np.random.default_rng(0).normal(size=(500, 4))), model_sha256=art.sha256
    )
    cal.save(tmp_path / "c.json")
    g = Guard.load(model_path, tmp_path / "c.json", fallback_action=0)
    assert g.threshold == cal.threshold
    other = linear_model(tmp_path / "other.onnx", reshape_to=[-1, 4])  # different bytes
    with pytest.raises(CalibrationError, match="recalibrate"):
        Guard.load(other, tmp_path / "c.json", fallback_action=0)


def test_guard_imports_neither_torch_nor_gymnasium(model_path):
    code = (
        "import sys, numpy as np\n"
        "from uaq_monitor import Guard\n"
        f"g = Guard.load({str(model_path)!r}, threshold=1.0, fallback_action=0)\n"
        "g.decide(np.zeros(4, np.float32)); g.decide_batch(np.zeros((3, 4), np.float32))\n"
        "bad = [m for m in ('torch', 'gymnasium') if m in sys.modules]\n"
        "assert not bad, bad\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


def test_single_and_batch_decisions_agree_on_a_threshold_float32_cannot_hold(model_path):
    # a threshold just above the state's float32 energy, closer than float32 resolves: the
    # float64 rule rejects the state; rounding the threshold to float32 would accept it
    e32 = np.float32(Guard.load(model_path, threshold=0.0, on_ood="abstain").decide(ID).energy)
    threshold = float(e32) + float(np.spacing(e32)) / 4
    assert np.float32(threshold) == e32  # float32 cannot represent it
    g = Guard.load(model_path, threshold=threshold, on_ood="abstain")
    single = g.decide(ID)
    batch = g.decide_batch(np.stack([ID, ID]))
    assert not single.in_distribution and single.reason == "below_threshold"
    assert not batch.in_distribution.any() and list(batch.reason) == ["below_threshold"] * 2


@pytest.mark.parametrize("kind", ["inside", "mixed", "all_nan", "faults"])
def test_with_bounds_batch_and_single_decisions_agree_row_for_row(kind):
    """The bundled model has calibration bounds: the batch's whole-array shortcut and the
    single decision's one-pass bounds check must decide as the exact checks do."""
    g = Guard.load("cartpole-energy-dqn", fallback_action=0)
    rng = np.random.default_rng(3)
    mid, half = (g._low + g._high) / 2, (g._high - g._low) / 2
    x = {
        "inside": mid + half * rng.uniform(-0.2, 0.2, (50, 4)),
        "mixed": rng.normal(0, 0.5, (50, 4)),
        "all_nan": np.full((50, 4), np.nan),
        "faults": rng.normal(0, 0.05, (50, 4)),
    }[kind]
    if kind == "faults":
        x[3, 0], x[7, 2], x[9, 1], x[11, 3] = np.nan, np.inf, -1e39, 1e30
    before = g.counts
    b = g.decide_batch(x)
    counted = {r: n - before[r] for r, n in g.counts.items()}
    singles = [g.decide(row) for row in x]
    assert [s.reason for s in singles] == b.reason.tolist()
    assert [s.action for s in singles] == [b[i].action for i in range(50)]
    assert [s.requested_action for s in singles] == [b[i].requested_action for i in range(50)]
    np.testing.assert_array_equal([s.energy for s in singles], b.energy)
    assert counted == {r: b.reason.tolist().count(r) for r in counted}
    if kind == "faults":
        assert b.reason[[3, 7, 9, 11]].tolist() == [
            "non_finite_observation", "non_finite_observation", "float32_overflow",
            "out_of_bounds"]  # fmt: skip

import numpy as np
import pytest

from uaq_monitor.envs.ood_states import cartpole_diagonal, chain_outside, draw_ood_states


def test_cartpole_diagonal_repeats_one_value_in_range():
    s = cartpole_diagonal(1000, np.random.default_rng(0))
    assert s.shape == (1000, 4) and s.dtype == np.float32
    assert np.all(s == s[:, :1])
    assert s.min() >= -5.0 and s.max() <= 5.0
    assert s.min() < -4.5 and s.max() > 4.5  # spans the range


def test_chain_outside_is_integer_positions_off_the_chain():
    s = chain_outside(2000, np.random.default_rng(0))
    assert s.shape == (2000, 1)
    assert set(np.unique(s).tolist()) == set(range(-10, 0)) | set(range(7, 17))


def test_named_sets_are_seeded():
    a = draw_ood_states("cartpole-diagonal", 10, seed=3)
    b = draw_ood_states("cartpole-diagonal", 10, seed=3)
    c = draw_ood_states("cartpole-diagonal", 10, seed=4)
    assert np.array_equal(a, b) and not np.array_equal(a, c)
    with pytest.raises(ValueError, match="unknown OOD set"):
        draw_ood_states("nope", 10, seed=0)


def test_sensor_faults_change_one_sensor_of_an_id_state():
    from uaq_monitor.envs.ood_states import sensor_fault_states

    rng = np.random.default_rng(0)
    ids = rng.normal(5.0, [1.0, 2.0, 0.5], (200, 3)).astype(np.float32)
    sets = sensor_fault_states(ids, 400, seed=7)
    assert sorted(sets) == ["sensor-noise", "sensor-scaled", "sensor-stuck"]
    stuck = sets["sensor-stuck"]
    assert stuck.shape == (400, 3) and stuck.dtype == np.float32
    assert ((stuck == 0).sum(axis=1) == 1).all()  # exactly one sensor reads 0
    scaled = sets["sensor-scaled"]
    # each scaled state is an ID state with one coordinate multiplied by 3
    diff = np.array([np.abs(ids - s).min(axis=0) for s in scaled])
    assert (np.isclose(diff, 0).sum(axis=1) >= 2).all()
    again = sensor_fault_states(ids, 400, seed=7)
    assert all(np.array_equal(sets[k], again[k]) for k in sets)
    with pytest.raises(ValueError, match=r"\[m, d\]"):
        sensor_fault_states(ids[:, :, None], 10, 0)

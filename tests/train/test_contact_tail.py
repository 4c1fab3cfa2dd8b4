"""The contact tail count (``ContactTail``): a world with a contact flag, where one Gaussian
scale for flight and ground hides a changed gravity, and the count per contact mode sees it."""

import numpy as np
import pytest

pytest.importorskip("torch")

DT, THRUST = 0.05, 12.0


def hopper_runs(n_runs: int, seed: int, gravity: float = 9.8, resting: int = 0, steps=200,
                clock: bool = False, push: float = 0.0):  # fmt: skip
    """Runs of a body over the ground, state ``[height, velocity, contact]``: in flight it
    falls, and thrust (action 1) pushes it up by an impulse with a +-50% uniform dispersion
    (as LunarLander's engines); on the ground it rests with the flag on until thrust lifts
    it. ``resting``: that many steps of each run rest on the ground with the flag *off*
    (a regime the flag does not tell). ``clock``: a fourth dimension, the run's time (the
    bundled CartPole agent's observation size, for a guarded stream). ``push``: a velocity
    change added to every step in flight without thrust (a wind from below)."""
    rng = np.random.default_rng(seed)
    runs = []
    for _ in range(n_runs):
        h, v, c = rng.uniform(1.0, 2.0), 0.0, 0.0
        xs, acts, nexts = [], [], []
        for t in range(steps):
            x = np.array([h, v, c], np.float32)
            a = int(rng.random() < (0.9 if h < 0.5 else 0.6 if v < -1 else 0.3))
            if resting and t < resting:
                y, a = np.array([0.0, 0.0, 0.0], np.float32), 0
            else:
                v = v - gravity * DT + (a * THRUST * rng.uniform(0.5, 1.5) * DT)
                v += push if (a == 0 and not c) else 0.0
                h = h + v * DT
                if h <= 0.0:
                    h, v, c = 0.0, 0.0, 1.0
                elif c and v > 0:
                    c = 0.0
                y = np.array([h, v, c], np.float32)
            xs.append(x), acts.append(a), nexts.append(y)
            h, v, c = (float(y[0]), float(y[1]), float(y[2]))
        xs, nexts = np.array(xs), np.array(nexts)
        if clock:
            t = np.arange(steps + 1, dtype=np.float32)[:, None] / steps
            xs, nexts = np.c_[xs, t[:-1]], np.c_[nexts, t[1:]]
        runs.append((xs, np.array(acts, np.int64), nexts))
    return runs


def stack(runs):
    return tuple(np.concatenate([r[i] for r in runs]) for i in range(3))


def fitted(tmp_path, selection=None, clock=False):
    from uaq_monitor.runtime.transition import TransitionMonitor
    from uaq_monitor.train.dynamics import export_dynamics, fit_contact_tail, fit_dynamics

    x, a, y = stack(hopper_runs(60, seed=0, clock=clock))
    model, record = fit_dynamics(x, a, y, n_actions=2, kind="ridge")
    selection = hopper_runs(150, seed=2, clock=clock) if selection is None else selection
    model.tail, record["tail"] = fit_contact_tail(x, a, y, 2, hopper_runs(100, seed=1,
                                                                          clock=clock),
                                                  selection)  # fmt: skip
    path = tmp_path / "dyn.onnx"
    export_dynamics(model, path, env_id=None, fit=record)
    return model, record, TransitionMonitor.load(path)


def test_the_flags_are_the_observations_zero_one_dimensions():
    from uaq_monitor.train.dynamics import flag_dims

    x, _, y = stack(hopper_runs(5, seed=0))
    assert flag_dims(x, y) == [2]
    assert flag_dims(x[:, :2], y[:, :2]) == []


def test_the_tail_count_sees_a_changed_gravity_in_flight_and_stays_quiet_on_nominal_runs(
    tmp_path,
):
    import torch

    model, record, mon = fitted(tmp_path)
    assert mon.has_tail and record["tail"]["flags"] == [2]
    assert mon.metadata["fit"]["tail"]["cells_counted"] > 0
    # the graph's count is the module's
    x, a, y = stack(hopper_runs(3, seed=9))
    with torch.no_grad():
        ours = model.tail(*(torch.from_numpy(v) for v in (x, a, y))).numpy()
    graph = mon.step_batch(None, x, a, y).tail_score
    np.testing.assert_array_equal(graph, ours)

    def share_counted(runs):
        x, a, y = stack(runs)
        flight = (x[:, 2] == 0) & (y[:, 2] == 0)
        return float((mon.step_batch(None, x, a, y).tail_score[flight] < 0).mean())

    nominal = share_counted(hopper_runs(40, seed=10))
    heavier = share_counted(hopper_runs(40, seed=10, gravity=9.8 * 1.5))
    assert nominal < 0.01
    # the thrust's dispersion spans +-0.3 of velocity change (THRUST * DT / 2): gravity x1.5
    # moves it by 0.245, past the nominal edge in about 40% of the thrust steps and in every
    # free fall (0.32 of the flight steps here)
    assert heavier > 0.25


def test_cells_whose_nominal_exceedances_come_in_stretches_are_widened_past_them(tmp_path):
    # some nominal runs rest on the ground with the flag off: the free-fall regression is
    # wrong there every step, by gravity's velocity change (+0.49; a regime the flag does
    # not tell)
    selection = hopper_runs(140, seed=2) + hopper_runs(10, seed=3, resting=30)
    _, record, mon = fitted(tmp_path / "with", selection)
    _, plain, plain_mon = fitted(tmp_path / "plain")
    assert record["tail"]["cells_widened"] > plain["tail"]["cells_widened"]
    assert record["tail"]["cells_counted"] == plain["tail"]["cells_counted"]
    x, a, y = stack(hopper_runs(5, seed=11, resting=30))
    rest = np.zeros(len(x), bool)  # the resting steps after each run's first (its fall)
    rest[np.r_[[np.arange(1, 30) + 200 * i for i in range(5)]].ravel()] = True
    assert (plain_mon.step_batch(None, x, a, y).tail_score[rest] < 0).mean() > 0.5
    assert (mon.step_batch(None, x, a, y).tail_score[rest] < 0).mean() == 0.0
    # the widened cell still counts what lies beyond the regime: a push from below of 0.75
    # a step on the flight steps without thrust (dropping the cell would lose it)
    x, a, y = stack(hopper_runs(20, seed=12, push=0.75))
    coast = (x[:, 2] == 0) & (y[:, 2] == 0) & (a == 0)
    assert (mon.step_batch(None, x, a, y).tail_score[coast] < 0).mean() > 0.9
    x, a, y = stack(hopper_runs(20, seed=12))
    coast = (x[:, 2] == 0) & (y[:, 2] == 0) & (a == 0)
    assert (mon.step_batch(None, x, a, y).tail_score[coast] < 0).mean() < 0.01


def test_a_world_without_contact_flags_gets_no_tail(tmp_path):
    from uaq_monitor.runtime.transition import TransitionMonitor
    from uaq_monitor.train.dynamics import export_dynamics, fit_contact_tail, fit_dynamics

    runs = [(x[:, :2], a, y[:, :2]) for x, a, y in hopper_runs(20, seed=0)]
    x, a, y = stack(runs)
    assert fit_contact_tail(x, a, y, 2, runs[:10], runs[10:]) is None
    model, record = fit_dynamics(x, a, y, n_actions=2, kind="ridge")
    export_dynamics(model, tmp_path / "d.onnx", env_id=None, fit=record)
    mon = TransitionMonitor.load(tmp_path / "d.onnx")
    assert not mon.has_tail and mon.step_batch(None, x[:3], a[:3], y[:3]).tail_score is None


def test_the_guarded_step_reports_the_tail_and_the_alarm_watches_it(tmp_path):
    from uaq_monitor import Guard
    from uaq_monitor.runtime.alarm import ShiftAlarm
    from uaq_monitor.runtime.stream import GuardStream, GuardStreams

    _, _, mon = fitted(tmp_path, clock=True)
    # any agent of 4-d observations and 2 actions
    guard = Guard.load("cartpole-energy-dqn", on_ood="abstain")
    guard.transition = mon
    runs = hopper_runs(2, seed=12, gravity=9.8 * 1.5, clock=True)
    want = [mon.step_batch(None, x, a, y).tail_score for x, a, y in runs]
    assert min(w.min() for w in want) < 0  # the heavier world leaves the nominal cells
    one = GuardStream(guard, on_ood="report")
    recs = [one.step(x, int(a)) for x, a in zip(runs[0][0], runs[0][1], strict=True)]
    assert recs[0].tail_score is None and "tail_score" not in recs[0].to_json()
    np.testing.assert_array_equal([r.tail_score for r in recs[1:]], want[0][:-1])
    assert recs[5].to_json()["tail_score"] == want[0][4] and "tail_score" in recs[5].to_info()
    both = GuardStreams(guard, 2, on_ood="report")
    steps = [both.step(np.stack([r[0][t] for r in runs]), np.array([r[1][t] for r in runs]))
             for t in range(len(runs[0][0]))]  # fmt: skip
    assert np.isnan(steps[0].tail_score).all()
    got = np.array([s.tail_score for s in steps[1:]])  # [T - 1, 2]
    np.testing.assert_array_equal(got, np.stack([w[:-1] for w in want], axis=1))
    # the alarm's tail part: calibrated on nominal counts, fired by a run of them
    rng = np.random.default_rng(0)
    nominal = [-(rng.random(300) < 0.002).astype(float) for _ in range(200)]
    energy = [np.zeros(300) + rng.normal(0, 1, 300) for _ in range(200)]
    alarm = ShiftAlarm.calibrate({"energy": energy, "tail": nominal}, rate_per_1000=1.0)
    assert "tail" in alarm.part_names
    assert not any(alarm.update(0.0, tail_score=0.0) for _ in range(50))
    assert any(alarm.update(0.0, tail_score=-2.0) for _ in range(10))

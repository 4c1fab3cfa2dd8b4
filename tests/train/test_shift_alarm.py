"""The episode-level shift alarm in the product: `uaq calibrate` calibrates it (with a fitted
dynamics model next to the calibration), the Guard loads it, GuardedEnv runs it."""

import gymnasium as gym
import numpy as np
import pytest

from uaq_monitor import Guard
from uaq_monitor.envs.shifts import ShiftedCartPole
from uaq_monitor.errors import CalibrationError
from uaq_monitor.runtime.calibration import Calibration
from uaq_monitor.runtime.scoring import greedy_policy
from uaq_monitor.wrappers import GuardedEnv

pytest.importorskip("prometheus_client")


@pytest.fixture
def calibrated(alarm_calibration):
    return alarm_calibration


def run(env, policy):
    obs, info = env.reset(seed=3)
    infos, done = [info["uaq"]], False
    while not done:
        obs, _, term, trunc, info = env.step(int(policy(np.asarray(obs)[None])[0]))
        infos.append(info["uaq"])
        done = term or trunc
    return infos, trunc


def test_calibration_carries_the_alarm_and_its_dynamics_model(calibrated):
    cal = Calibration.load(calibrated)
    assert cal.alarm["rate_per_1000"] == 0.1 and cal.alarm["episodes"] == 40
    assert cal.alarm["transition_model"]["file"] == "calibration.dynamics.onnx"
    assert (calibrated.parent / "calibration.dynamics.onnx").is_file()
    guard = Guard.load("cartpole-energy-dqn", calibrated, fallback_action=0)
    assert guard.transition is not None and guard.new_alarm().transition is not None


def test_guarded_env_raises_the_alarm_after_a_physics_change_not_before(calibrated):
    from uaq_monitor.serve.metrics import Metrics

    guard = Guard.load("cartpole-energy-dqn", calibrated, fallback_action=0)
    policy = greedy_policy(guard.artifact)
    metrics = Metrics.for_guard(guard)
    nominal, _ = run(GuardedEnv(gym.make("CartPole-v1"), guard, metrics=metrics), policy)
    assert nominal[0]["alarm"] is False and nominal[0]["transition_score"] is None
    assert not any(i["alarm"] for i in nominal)
    assert all(i["transition_score"] is not None for i in nominal[2:])
    env = GuardedEnv(ShiftedCartPole(gym.make("CartPole-v1"), "physics-length", 60, seed=3),
                     guard, metrics=metrics)  # fmt: skip
    shifted, _ = run(env, policy)
    first = next(t for t, i in enumerate(shifted) if i["alarm"])
    assert 60 <= first <= 60 + 40
    assert all(i["alarm"] for i in shifted[first:])  # latched
    assert metrics.registry.get_sample_value("uaq_shift_alarms_total") == 1.0
    n = metrics.registry.get_sample_value("uaq_transition_score_count")
    assert n == (len(nominal) - 2) + (len(shifted) - 2)  # every transition but the first
    assert metrics.registry.get_sample_value("uaq_observer_score_count") == n


def test_on_alarm_terminate_ends_the_episode(calibrated):
    guard = Guard.load("cartpole-energy-dqn", calibrated, fallback_action=0)
    env = GuardedEnv(ShiftedCartPole(gym.make("CartPole-v1"), "physics-length", 60, seed=3),
                     guard, on_alarm="terminate")  # fmt: skip
    infos, truncated = run(env, greedy_policy(guard.artifact))
    assert truncated and infos[-1]["alarm"] and infos[-1]["executed_action"] is None
    assert len(infos) < 200


def test_a_changed_dynamics_model_is_refused(calibrated, tmp_path):
    import shutil

    shutil.copy(calibrated, tmp_path / "calibration.json")
    dyn = "calibration.dynamics.onnx"
    (tmp_path / dyn).write_bytes((calibrated.parent / dyn).read_bytes() + b"\0")
    with pytest.raises(CalibrationError):
        Guard.load("cartpole-energy-dqn", tmp_path / "calibration.json", fallback_action=0)


def test_no_alarm_without_one_in_the_calibration():
    # an explicit threshold instead of the bundled calibration: no alarm
    guard = Guard.load("cartpole-energy-dqn", threshold=113.0, fallback_action=0)
    assert guard.new_alarm() is None
    env = GuardedEnv(gym.make("CartPole-v1"), guard)
    _, info = env.reset(seed=0)
    assert info["uaq"]["alarm"] is None and info["uaq"]["transition_score"] is None
    with pytest.raises(Exception, match="on_alarm"):
        GuardedEnv(gym.make("CartPole-v1"), guard, on_alarm="panic")


def test_guarded_policy_runs_the_alarm_across_calls_and_resets(calibrated):
    from uaq_monitor.wrappers import GuardedPolicy

    guard = Guard.load("cartpole-energy-dqn", calibrated, fallback_action=0)
    pol = GuardedPolicy(guard)
    env = ShiftedCartPole(gym.make("CartPole-v1"), "physics-length", 60, seed=3)
    obs, _ = env.reset(seed=3)
    pol.reset()
    first, t, done = None, 0, False
    while not done:
        a = pol(obs)
        if t == 0:
            assert pol.last["transition_score"] is None and pol.last["alarm"] is False
        if pol.last["alarm"] and first is None:
            first = t
        obs, _, term, trunc, _ = env.step(a)
        t, done = t + 1, term or trunc
    assert first is not None and 60 <= first <= 100
    pol.reset()
    assert pol.alarm is False


def test_vector_env_keeps_one_alarm_stream_per_sub_env(calibrated):
    from uaq_monitor.wrappers import GuardedVectorEnv

    guard = Guard.load("cartpole-energy-dqn", calibrated, fallback_action=0)
    policy = greedy_policy(guard.artifact)
    venv = gym.vector.SyncVectorEnv([
        lambda: ShiftedCartPole(gym.make("CartPole-v1"), "physics-length", 60, seed=3),
        lambda: gym.make("CartPole-v1"),
    ])  # fmt: skip
    env = GuardedVectorEnv(venv, guard)
    obs, _ = env.reset(seed=3)
    first = [None, None]
    for t in range(150):
        obs, _, term, trunc, info = env.step(policy(obs))
        u = info["uaq"]
        if t == 0:
            assert np.isnan(u["transition_score"]).all() and not u["alarm"].any()
        for i in range(2):
            if u["alarm"][i] and first[i] is None:
                first[i] = t
    assert first[0] is not None and 60 <= first[0] <= 100  # the shifted sub-env
    assert first[1] is None  # the nominal one stays quiet


def test_the_observer_part_runs_in_every_wrapper_alike(calibrated):
    """GuardedEnv, GuardedPolicy and GuardedVectorEnv give the same observer scores along
    the same episode (the stream's estimate kept by each), and reset it between episodes."""
    from uaq_monitor.wrappers import GuardedPolicy, GuardedVectorEnv

    guard = Guard.load("cartpole-energy-dqn", calibrated, fallback_action=0)
    assert guard.new_alarm().observer is not None
    policy = greedy_policy(guard.artifact)
    single = [run(GuardedEnv(gym.make("CartPole-v1"), guard), policy)[0] for _ in range(2)]
    obs_scores = [i["observer_score"] for i in single[0][:60]]
    assert obs_scores[:2] == [None, None] and all(v is not None for v in obs_scores[2:])
    assert [i["observer_score"] for i in single[1][:60]] == obs_scores  # reset between runs
    pol, env = GuardedPolicy(guard), gym.make("CartPole-v1")
    obs, _ = env.reset(seed=3)
    pol.reset()
    via_policy = []
    for _ in range(60):
        obs, *_ = env.step(pol(obs))
        via_policy.append(pol.last["observer_score"])
    # the policy scores the transition into the observation it is called on
    np.testing.assert_allclose(via_policy[1:59], obs_scores[2:60], rtol=1e-6)
    venv = GuardedVectorEnv(gym.vector.SyncVectorEnv([lambda: gym.make("CartPole-v1")] * 2),
                            guard)  # fmt: skip
    obs, _ = venv.reset(seed=[3, 3])
    rows = []
    for _ in range(59):
        obs, *_, info = venv.step(policy(obs))
        rows.append(info["uaq"]["observer_score"])
    got = np.array(rows)[1:]  # step t reports the transition into the observation it acted on
    np.testing.assert_allclose(got[:, 0], obs_scores[2:60], rtol=1e-6)
    np.testing.assert_allclose(got[:, 1], got[:, 0], rtol=1e-6)


def test_batched_streams_match_single_streams_on_every_part(alarm_calibration):
    """A fresh calibration has the innovations and every part of the alarm: the vector
    path's whiteness, change scores, sums and alarms are the single streams' ones, row by
    row."""
    import gymnasium as gym
    import numpy as np

    from uaq_monitor import Guard
    from uaq_monitor.envs.rollouts import guarded_episode
    from uaq_monitor.envs.shifts import ShiftedCartPole
    from uaq_monitor.runtime.alarm import PARTS
    from uaq_monitor.runtime.stream import GuardStream, GuardStreams

    guard = Guard.load("cartpole-energy-dqn", alarm_calibration, on_ood="abstain")
    # every part but the contact tail count's (CartPole's observation has no contact flags)
    assert guard.new_alarm().part_names == tuple(p for p in PARTS if PARTS[p][0] != "tail")

    def envs():
        return [ShiftedCartPole(gym.make("CartPole-v1"), "ar1-noise", 30, seed=s) for s in (1, 2)]

    singles = [guarded_episode(GuardStream(guard, on_alarm="report"), e, s).records
               for e, s in zip(envs(), (1, 2), strict=True)]  # fmt: skip
    assert any(r.whiteness is not None and None not in r.whiteness for r in singles[0])
    assert any(r.change is not None and None not in r.change for r in singles[0])
    streams = GuardStreams(guard, 2, on_alarm="report")
    es = envs()
    obs = np.stack([e.reset(seed=s)[0] for e, s in zip(es, (1, 2), strict=True)])
    for t in range(min(len(r) for r in singles)):
        b = streams.step(obs, starts=np.full(2, t == 0))
        for i in range(2):
            want = singles[i][t]
            assert b.alarm[i] == want.alarm and b.executed_action[i] == want.executed_action
            pairs = [
                (b.transition_score[i], want.transition_score),
                (b.observer_score[i], want.observer_score),
                *zip(b.whiteness[i], want.whiteness or (None, None), strict=True),
                *zip(b.change[i], want.change or (None, None), strict=True),
            ]
            for got, v in pairs:
                assert (v is None and np.isnan(got)) or got == pytest.approx(
                    v, rel=1e-5, abs=1e-6
                ), t
        obs = np.stack([e.step(int(a))[0] for e, a in zip(es, b.executed_action, strict=True)])


def test_the_dynamics_fit_of_a_world_of_short_episodes_plays_on_to_its_transitions():
    """The fit's rollout plays its episodes and then further ones (consecutive seeds) until
    it holds min_steps transitions, never beyond max_episodes; uaq calibrate asks for
    FIT_TRANSITIONS, so short episodes give a fit as large as long ones."""
    from uaq_monitor.artifact import load_artifact
    from uaq_monitor.envs.rollouts import rollout
    from uaq_monitor.evaluation.calibrate import FIT_EPISODES, FIT_TRANSITIONS

    assert FIT_EPISODES * 80 < FIT_TRANSITIONS  # fifty Acrobot-length episodes are not enough
    act = greedy_policy(load_artifact("chain-energy-dqn"))
    two = rollout(act, "uaq/Chain-v0", 2, seed=5)
    more = rollout(act, "uaq/Chain-v0", 2, seed=5, min_steps=10 * sum(two.lengths))
    assert two.seeds == [5, 6] and more.seeds == list(range(5, 5 + len(more.seeds)))
    assert len(more.states) >= 10 * sum(two.lengths) > sum(more.lengths[:-1])
    assert len(more.states) == len(more.actions) == len(more.next_states) == sum(more.lengths)
    capped = rollout(act, "uaq/Chain-v0", 2, seed=5, min_steps=10**6, max_episodes=4)
    assert capped.seeds == [5, 6, 7, 8]

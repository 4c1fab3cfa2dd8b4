"""One guarded step for every path: the wrappers, /v1/act, the demo and the calibration's
rollouts all step `GuardStream`, so they give the same record for the same observations."""

import gymnasium as gym
import numpy as np
import pytest
from noisy_envs import obs_noise_cartpole

from uaq_monitor import Guard
from uaq_monitor.envs.fallbacks import cartpole_balance
from uaq_monitor.envs.rollouts import guarded_episode, guarded_episodes
from uaq_monitor.envs.shifts import ShiftedCartPole
from uaq_monitor.errors import ConfigError
from uaq_monitor.runtime.stream import GuardStream, GuardStreams
from uaq_monitor.wrappers import GuardedEnv, GuardedPolicy, GuardedVectorEnv

#: The fields every path reports for one step.
FIELDS = ("energy", "in_distribution", "reason", "requested_action", "executed_action",
          "fallback_used", "transition_score", "observer_score", "alarm")  # fmt: skip


@pytest.fixture(scope="module")
def guard():
    return Guard.load("cartpole-energy-dqn", fallback_policy=cartpole_balance)


def shifted(seed=3):
    # the pole grows at step 40: the alarm fires mid-episode and the fallback takes over
    return ShiftedCartPole(gym.make("CartPole-v1"), "physics-length", 40, seed=seed)


def same(a: dict, b: dict) -> bool:
    for k in FIELDS:
        x, y = a[k], b[k]
        if isinstance(x, float) or isinstance(y, float):
            if x != pytest.approx(y, rel=1e-6, abs=1e-6):
                return False
        elif x != y:
            return False
    return True


def test_bundled_models_ship_their_alarm_and_bounds():
    for name in ("cartpole-energy-dqn", "cartpole-dqn", "chain-energy-dqn"):
        g = Guard.load(name, on_ood="abstain")
        assert g.new_alarm() is not None, name
        assert g.transition is not None and g.transition.observer_gain is not None, name
        assert g.calibration.bounds is not None, name
        assert g.calibration.alarm["deployment"]["on_ood"] == "report"


def test_every_path_gives_the_same_records_along_one_episode(guard):
    played = guarded_episode(GuardStream(guard), shifted(), 3)  # the demo's and benchmarks'
    want = [r.to_info() for r in played.records]
    assert any(r["alarm"] for r in want) and any(r["fallback_used"] for r in want)
    assert any(not r["in_distribution"] for r in want)  # per-state flags on the path

    env = GuardedEnv(shifted(), guard)
    obs, _ = env.reset(seed=3)
    infos, done = [], False
    policy = GuardedPolicy(guard)
    policy.reset()
    chosen = []
    while not done:
        policy(obs)
        chosen.append(dict(policy.last))
        obs, _, term, trunc, info = env.step(env.stream.guard.decide(obs).requested_action)
        infos.append(info["uaq"])
        done = term or trunc
    assert len(infos) == len(want) == len(chosen)
    assert all(same(a, b) for a, b in zip(infos, want, strict=True))
    assert all(same(a, b) for a, b in zip(chosen, want, strict=True))

    venv = GuardedVectorEnv(gym.vector.SyncVectorEnv([shifted]), guard.__class__.load(
        "cartpole-energy-dqn", fallback_action=0, fallback_policy=cartpole_balance))  # fmt: skip
    obs, _ = venv.reset(seed=3)
    for t, w in enumerate(want):
        obs, _, term, trunc, info = venv.step(info_actions := np.array([w["requested_action"]]))
        got = {k: (v[0].item() if hasattr(v[0], "item") else v[0]) for k, v in info["uaq"].items()
               if k not in ("threshold", "whiteness", "change")}  # fmt: skip
        got = {k: None if isinstance(v, float) and np.isnan(v) else v for k, v in got.items()}
        assert info_actions[0] == w["requested_action"]
        assert same(got, w), (t, got, w)


def test_a_stateless_client_of_v1_act_gets_the_same_records(guard):
    pytest.importorskip("fastapi")
    from fastapi.testclient import TestClient

    from uaq_monitor.serve import Settings, create_app

    played = guarded_episode(GuardStream(guard, on_ood="report", on_alarm="report"), shifted(), 3)
    env = shifted()
    obs, _ = env.reset(seed=3)
    settings = Settings(on_ood="report", on_alarm="report")
    with TestClient(create_app(settings)) as c:
        previous = None
        for want in played.records:
            body = {"observation": obs.tolist()}
            if previous is not None:
                body["previous"] = previous
            r = c.post("/v1/act", json=body)
            assert r.status_code == 200, r.text
            (d,) = r.json()["decisions"]
            assert d["reason"] == want.reason and d["alarm"] == want.alarm
            assert d["energy"] == pytest.approx(want.energy, rel=1e-6)
            assert d["action"] == want.executed_action == want.requested_action  # shadow
            for k in ("transition_score", "observer_score"):
                v = getattr(want, k)
                assert (d[k] is None) == (v is None) and (v is None or d[k] == pytest.approx(v))
            previous = {
                "observation": obs.tolist(),
                "action": d["action"],
                "estimate": d["estimate"],
                "innovations": d["innovations"],
                "cusum": d["cusum"],
                "alarm": d["alarm"],
            }
            obs, _, term, trunc, _ = env.step(d["action"])
            if term or trunc:
                break
        assert played.first_alarm() is not None and d["alarm"]


def test_shadow_mode_reports_everything_and_changes_no_action(guard):
    pytest.importorskip("prometheus_client")
    from uaq_monitor.serve.metrics import Metrics

    metrics = Metrics.for_guard(guard)
    env = GuardedEnv(shifted(), guard, on_ood="report", on_alarm="report", metrics=metrics)
    obs, _ = env.reset(seed=3)
    done, infos = False, []
    while not done:
        a = int(guard.decide(obs).requested_action)
        obs, _, term, trunc, info = env.step(a)
        infos.append(info["uaq"])
        assert info["uaq"]["executed_action"] == a and not info["uaq"]["fallback_used"]
        done = term or trunc
    ood = sum(not i["in_distribution"] for i in infos)
    assert ood > 0 and infos[-1]["alarm"]
    get = metrics.registry.get_sample_value
    assert get("uaq_decisions_total", {"outcome": "ood"}) == ood
    assert get("uaq_shift_alarms_total") == 1.0 and get("uaq_fallbacks_total") == 0.0


def test_the_default_intervenes_on_the_alarm_not_on_each_flag(guard):
    rec = guarded_episode(GuardStream(guard), shifted(), 3).records
    first = next(t for t, r in enumerate(rec) if r.alarm)
    assert all(r.executed_action == r.requested_action for r in rec[:first])
    assert all(r.fallback_used for r in rec[first:])
    nominal = guarded_episode(GuardStream(guard), gym.make("CartPole-v1"), 123_456).records
    quiet = [r for r in nominal if not r.alarm]
    assert any(not r.in_distribution for r in quiet)  # flagged, reported, not acted on
    assert all(r.executed_action == r.requested_action for r in quiet)


def test_batched_streams_match_single_streams(guard):
    envs = [shifted(3), gym.make("CartPole-v1"), shifted(5)]
    singles = [guarded_episode(GuardStream(guard), e, s).records
               for e, s in zip(envs, (3, 4, 5), strict=True)]  # fmt: skip
    streams = GuardStreams(guard, 3)
    envs = [shifted(3), gym.make("CartPole-v1"), shifted(5)]
    obs = np.stack([e.reset(seed=s)[0] for e, s in zip(envs, (3, 4, 5), strict=True)])
    for t in range(min(len(r) for r in singles)):
        b = streams.step(obs, starts=np.full(3, t == 0))
        for i in range(3):
            assert same(b[i].to_info(), singles[i][t].to_info()), (t, i)
        obs = np.stack([e.step(int(a))[0] for e, a in zip(envs, b.executed_action,
                                                             strict=True)])  # fmt: skip


@pytest.mark.parametrize("make_env", [lambda: gym.make("CartPole-v1"), obs_noise_cartpole],
                         ids=["deterministic", "obs-noise"])  # fmt: skip
@pytest.mark.parametrize("width", [3, 8])
def test_episodes_played_side_by_side_are_the_episodes_played_one_by_one(width, make_env):
    # the calibration's rollouts: rows whose episodes end (the env's end, or an abstaining
    # step: here at the first state below a threshold that one state in ten is below)
    # start the next seed's on the same env; spare rows are read by no episode
    strict = Guard.load("cartpole-energy-dqn", threshold=113.85, on_ood="abstain")
    seeds = [3, 4, 5, 6, 7, 8, 9]
    singles = [guarded_episode(GuardStream(strict, on_ood="abstain"), make_env(), s)
               for s in seeds]  # fmt: skip
    side = guarded_episodes(GuardStreams(strict, width, on_ood="abstain"), make_env, seeds)
    assert len({ep.length for ep in singles}) > 2 and any(ep.ended_by_guard for ep in singles)
    for one, many in zip(singles, side, strict=True):
        assert (many.length, many.ret, many.ended_by_guard) == (
            one.length,
            one.ret,
            one.ended_by_guard,
        )
        pairs = zip(one.records, many.records, strict=True)
        assert all(same(b.to_info(), a.to_info()) for a, b in pairs)
        pairs = zip(one.observations, many.observations, strict=True)
        assert all(np.array_equal(a, b) for a, b in pairs)


def test_out_of_bounds_and_float32_overflow_have_their_own_reasons(guard):
    far = guard.decide([1e30, 0.0, 0.0, 0.0])
    assert far.reason == "out_of_bounds" and not far.in_distribution
    assert np.isfinite(far.energy) and far.requested_action is not None  # scored, reported
    assert guard.decide([1e39, 0.0, 0.0, 0.0]).reason == "float32_overflow"
    assert guard.decide([np.inf, 0.0, 0.0, 0.0]).reason == "non_finite_observation"
    batch = guard.decide_batch([[1e30, 0, 0, 0], [1e39, 0, 0, 0], [0, 0.1, 0, 0]])
    assert batch.reason.tolist() == ["out_of_bounds", "float32_overflow", "in_distribution"]
    # nominal states of fresh episodes stay inside the bounds
    rec = guarded_episode(GuardStream(guard, on_alarm="report"), gym.make("CartPole-v1"),
                          123_456).records  # fmt: skip
    assert len(rec) == 500 and not any(r.reason == "out_of_bounds" for r in rec)


def test_service_reasons_for_far_and_overflowing_numbers():
    pytest.importorskip("fastapi")
    from fastapi.testclient import TestClient

    from uaq_monitor.serve import Settings, create_app

    with TestClient(create_app(Settings())) as c:
        for obs, reason in (([1e30, 0, 0, 0], "out_of_bounds"),
                            ([1e39, 0, 0, 0], "float32_overflow")):  # fmt: skip
            (d,) = c.post("/v1/act", json={"observation": obs}).json()["decisions"]
            assert d["reason"] == reason and d["in_distribution"] is False


def test_a_deployment_the_alarm_was_not_calibrated_for_is_warned_about(guard):
    with pytest.warns(UserWarning, match="calibrated on episodes played with on_ood='report'"):
        GuardedEnv(gym.make("CartPole-v1"), guard, on_ood="fallback")
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        GuardedEnv(gym.make("CartPole-v1"), guard)  # the default: what it was calibrated for


def test_modes_are_checked_where_the_stream_is_built():
    abstaining = Guard.load("cartpole-energy-dqn", on_ood="abstain")
    assert GuardStream(abstaining).on_alarm == "report"  # nothing to fall back on
    with pytest.raises(ConfigError, match="fallback"):
        GuardStream(abstaining, on_alarm="fallback")
    with pytest.raises(ConfigError, match="on_ood"):
        GuardedEnv(gym.make("CartPole-v1"), abstaining, on_ood="panic")
    with pytest.raises(ConfigError, match="fallback_action"):
        GuardedVectorEnv(gym.make_vec("CartPole-v1", num_envs=2), abstaining, on_ood="fallback")

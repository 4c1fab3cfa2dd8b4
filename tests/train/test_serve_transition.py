"""/v1/act with the previous transition: a stateless client gets the transition score of the
served calibration's dynamics model (the service keeps no per-stream state)."""

import numpy as np
import pytest

from uaq_monitor import Guard

fastapi = pytest.importorskip("fastapi")
from fastapi.testclient import TestClient  # noqa: E402

from uaq_monitor.serve import Settings, create_app  # noqa: E402

ID = [0.0, 0.1, 0.0, 0.0]


@pytest.fixture
def calibration(alarm_calibration):
    return alarm_calibration


def test_act_with_previous_returns_the_transition_score(calibration):
    settings = Settings(calibration=calibration, fallback_action=0, on_ood="fallback")
    guard = Guard.load("cartpole-energy-dqn", calibration, fallback_action=0)
    import gymnasium as gym

    env = gym.make("CartPole-v1")
    prev, _ = env.reset(seed=0)
    for _ in range(20):  # into the agent's own nominal regime
        a = guard.decide(prev).requested_action
        prev, *_ = env.step(a)
    a = guard.decide(prev).requested_action
    obs, *_ = env.step(a)  # a real, nominal transition
    with TestClient(create_app(settings)) as c:
        body = {"observation": obs.tolist(),
                "previous": {"observation": prev.tolist(), "action": a}}  # fmt: skip
        r = c.post("/v1/act", json=body)
        assert r.status_code == 200, r.text
        (d,) = r.json()["decisions"]
        want = guard.transition_score(prev, a, obs)
        assert d["transition_score"] == pytest.approx(want, abs=1e-6)
        # the same observation after the other action is not what the dynamics predict
        body["previous"]["action"] = 1 - a
        worse = c.post("/v1/act", json=body).json()["decisions"][0]["transition_score"]
        assert worse < want - 1.0
        # a stream's first observation: no transition yet
        assert c.post("/v1/act", json={"observation": ID}).json()["decisions"][0][
            "transition_score"] is None  # fmt: skip
        text = c.get("/metrics").text
        assert "uaq_transition_score_count 2.0" in text
        for bad, needle in (
            ({"observations": [ID], "previous": {"observation": ID, "action": 0}}, "not a batch"),
            ({"observation": ID, "previous": {"observation": ID}}, "'previous' must be"),
            ({"observation": ID, "previous": {"observation": ID, "action": 7}}, "0..1"),
            ({"observation": ID, "previous": {"observation": ID, "action": True}}, "integer"),
            ({"observation": ID, "previous": {"observation": [1, 2], "action": 0}}, "shape"),
        ):
            r = c.post("/v1/act", json=bad)
            assert r.status_code == 422 and needle in r.text, (bad, r.text)
        r = c.post("/v1/score", json={"observation": ID, "previous": {"observation": ID,
                                                                      "action": 0}})  # fmt: skip
        assert r.status_code == 422 and "unknown field" in r.text


def test_previous_without_a_dynamics_model_is_a_clear_422():
    # an explicit threshold, no calibration: no alarm, no dynamics model
    settings = Settings(threshold=113.0, fallback_action=0, on_ood="fallback")
    with TestClient(create_app(settings)) as c:
        r = c.post("/v1/act", json={"observation": ID,
                                    "previous": {"observation": ID, "action": 0}})  # fmt: skip
        assert r.status_code == 422 and "dynamics model" in r.text
        assert np.isfinite(c.post("/v1/act", json={"observation": ID}).json()["threshold"])


def test_a_stateless_client_runs_the_observer_by_sending_the_estimate_back(calibration):
    """The estimate each answer returns, sent back as 'previous.estimate', gives the observer
    scores an in-process TransitionTrack gives along the same episode."""
    import gymnasium as gym

    settings = Settings(calibration=calibration, fallback_action=0, on_ood="fallback")
    guard = Guard.load("cartpole-energy-dqn", calibration, fallback_action=0)
    track = guard.new_track()
    env = gym.make("CartPole-v1")
    obs, _ = env.reset(seed=1)
    with TestClient(create_app(settings)) as c:
        previous, got, want = None, [], []
        for _ in range(30):
            body = {"observation": obs.tolist()}
            if previous is not None:
                body["previous"] = previous
            (d,) = c.post("/v1/act", json=body).json()["decisions"]
            if previous is not None:
                got.append(d["observer_score"])
                want.append(track.update(previous["observation"], previous["action"], obs)[1])
                assert len(d["estimate"]) == 4
            previous = {"observation": obs.tolist(), "action": d["action"]}
            if "estimate" in d:
                previous["estimate"] = d["estimate"]
            obs, *_ = env.step(d["action"])
        np.testing.assert_allclose(got, want, rtol=1e-5)
        # without the estimate the stream starts again at previous.observation
        previous.pop("estimate")
        (d,) = c.post("/v1/act", json={"observation": obs.tolist(), "previous": previous}).json()[
            "decisions"]  # fmt: skip
        track.reset()
        fresh = track.update(previous["observation"], previous["action"], obs)[1]
        assert d["observer_score"] == pytest.approx(fresh, rel=1e-5)
        assert "uaq_observer_score_count 30.0" in c.get("/metrics").text  # 29 + this one
        bad = {"observation": ID, "previous": {"observation": ID, "action": 0, "estimate": [1]}}
        r = c.post("/v1/act", json=bad)
        assert r.status_code == 422 and "'previous.estimate': observation must have shape" in r.text


def test_a_stateless_client_sending_everything_back_gets_the_streams_records(calibration):
    """With every part of the alarm (a fresh calibration), the innovations, difference, sums
    and alarm each answer returns, sent back in 'previous', give the in-process stream's
    records."""
    import gymnasium as gym

    from uaq_monitor.envs.rollouts import guarded_episode
    from uaq_monitor.envs.shifts import ShiftedCartPole
    from uaq_monitor.runtime.stream import GuardStream

    guard = Guard.load("cartpole-energy-dqn", calibration, fallback_action=0)
    assert {"whiteness2_upper", "change2"} <= set(guard.new_alarm().part_names)

    def env():
        return ShiftedCartPole(gym.make("CartPole-v1"), "ar1-noise", 30, seed=2)

    want = guarded_episode(GuardStream(guard, on_ood="report", on_alarm="report"), env(), 2)
    settings = Settings(calibration=calibration, fallback_action=0, on_ood="report",
                        on_alarm="report")  # fmt: skip
    e = env()
    obs, _ = e.reset(seed=2)
    with TestClient(create_app(settings)) as c:
        previous = None
        for rec in want.records[:80]:
            body = {"observation": obs.tolist(), **({"previous": previous} if previous else {})}
            r = c.post("/v1/act", json=body)
            assert r.status_code == 200, r.text
            (d,) = r.json()["decisions"]
            assert d["alarm"] == rec.alarm
            assert d["cusum"] == pytest.approx(list(rec.cusum), rel=1e-5, abs=1e-6)
            w = rec.whiteness
            assert (d["whiteness"] is None) == (w is None)
            if w is not None:
                assert [v is None for v in d["whiteness"]] == [v is None for v in w]
                assert [v for v in d["whiteness"] if v is not None] == pytest.approx(
                    [v for v in w if v is not None], rel=1e-5, abs=1e-6)  # fmt: skip
            c_ = rec.change
            assert (d["change"] is None) == (c_ is None)
            if c_ is not None:
                assert [v is None for v in d["change"]] == [v is None for v in c_]
                assert [v for v in d["change"] if v is not None] == pytest.approx(
                    [v for v in c_ if v is not None], rel=1e-5, abs=1e-6)  # fmt: skip
            previous = {k: d[k] for k in ("estimate", "innovations", "difference", "cusum",
                                          "alarm") if d.get(k) is not None}  # fmt: skip
            previous.update(observation=obs.tolist(), action=d["action"])
            obs, *_ = e.step(d["action"])
        bad = dict(previous, innovations=[[0.0] * 4] * 3)
        r = c.post("/v1/act", json={"observation": obs.tolist(), "previous": bad})
        assert r.status_code == 422 and "previous.innovations" in r.text


@pytest.mark.parametrize("field", ["estimate", "innovations", "difference"])
@pytest.mark.parametrize("value", ["NaN", "Infinity", "1e39"])
def test_a_returned_vector_the_server_never_sends_is_refused(calibration, field, value):
    """``previous.estimate`` / ``innovations`` / ``difference`` with NaN, Infinity or a
    number beyond float32: a 422 naming the field, never zeros or a silent restart."""
    settings = Settings(calibration=calibration, fallback_action=0, on_ood="fallback")
    vec = f"[0.0, {value}, 0.0, 0.0]"
    sent = f"[{vec}]" if field == "innovations" else vec
    body = ('{"observation": [0.0, 0.1, 0.0, 0.0], "previous": {"observation": '
            f'[0.0, 0.1, 0.0, 0.0], "action": 0, "{field}": {sent}}}}}')  # fmt: skip
    with TestClient(create_app(settings)) as c:
        r = c.post("/v1/act", content=body, headers={"content-type": "application/json"})
        assert r.status_code == 422, r.text
        assert f"'previous.{field}' must be the finite numbers" in r.text

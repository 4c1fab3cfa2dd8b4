import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from uaq_monitor import Guard
from uaq_monitor.errors import ConfigError
from uaq_monitor.wrappers import GuardedEnv, GuardedPolicy, GuardedVectorEnv


@pytest.fixture
def guard():
    return Guard.load("cartpole-energy-dqn", fallback_action=0)


class SensorFault(gym.ObservationWrapper):
    """From step ``onset`` on, sensor 2 reads x3 (a calibration fault)."""

    def __init__(self, env, onset):
        super().__init__(env)
        self.onset, self.t = onset, 0

    def reset(self, **kw):
        self.t = 0
        return super().reset(**kw)

    def step(self, action):
        self.t += 1
        return super().step(action)

    def observation(self, obs):
        obs = np.array(obs, dtype=np.float32)
        if self.t >= self.onset:
            obs[1] = 50.0
        return obs


def test_passes_gymnasium_env_checker(guard):
    check_env(GuardedEnv(gym.make("CartPole-v1").unwrapped, guard), skip_render_check=True)


#: The reasons a state read by the model is OOD (its score, or outside the bounds).
OOD_SCORED = ("below_threshold", "out_of_bounds")


def test_each_step_executes_the_policy_action_or_the_fallback(guard):
    env = GuardedEnv(gym.make("CartPole-v1"), guard, on_ood="fallback", on_alarm="report")
    obs, info = env.reset(seed=0)
    assert info["uaq"]["in_distribution"]
    policy = GuardedPolicy(guard, on_ood="fallback", on_alarm="report")
    flags, done = [], False
    while not done:
        a = policy(obs)
        chosen = policy.last
        obs, r, term, trunc, info = env.step(a)
        u = info["uaq"]
        # the policy and the wrapper see the same state and reach the same decision
        assert u["in_distribution"] == chosen["in_distribution"]
        if u["in_distribution"]:
            assert u["executed_action"] == u["requested_action"] == chosen["requested_action"]
        else:
            assert u["executed_action"] == 0 and u["reason"] in OOD_SCORED
        flags.append(u["in_distribution"])
        done = term or trunc
    assert np.mean(flags) > 0.8  # mostly accepted: calibrated for 95% of ID states


@pytest.mark.parametrize("mode", ["fallback", "noop", "terminate"])
def test_ood_states_trigger_the_configured_response(guard, mode):
    env = GuardedEnv(SensorFault(gym.make("CartPole-v1"), onset=5), guard, on_ood=mode,
                     noop_action=1 if mode == "noop" else None, on_alarm="report")  # fmt: skip
    obs, _ = env.reset(seed=0)
    steps = 0
    while steps < 8:
        obs, r, term, trunc, info = env.step(guard.decide(obs).requested_action)
        steps += 1
        u = info["uaq"]
        if not u["in_distribution"]:
            break
    # the fault appears in the observation after step 5; the next step's decision flags it
    assert u["reason"] in OOD_SCORED and steps == 6
    if mode == "fallback":
        assert u["executed_action"] == 0
    elif mode == "noop":
        assert u["executed_action"] == 1
    else:
        assert u["executed_action"] is None and trunc and r == 0.0


def test_constructor_validates(guard):
    with pytest.raises(ConfigError, match="noop_action"):
        GuardedEnv(gym.make("CartPole-v1"), guard, on_ood="noop")
    with pytest.raises(ConfigError, match="expects"):
        GuardedEnv(gym.make("MountainCar-v0"), guard)
    with pytest.raises(ConfigError, match="on_ood"):
        GuardedEnv(gym.make("CartPole-v1"), guard, on_ood="panic")
    with pytest.raises(gym.error.ResetNeeded):
        GuardedEnv(gym.make("CartPole-v1"), guard).step(0)


def test_vector_variant_decides_per_sub_env(guard):
    venv = gym.make_vec("CartPole-v1", num_envs=3, vectorization_mode="sync")
    env = GuardedVectorEnv(venv, guard, on_ood="fallback", on_alarm="report")
    obs, _ = env.reset(seed=0)
    obs, r, term, trunc, info = env.step(np.ones(3, np.int64))
    u = info["uaq"]
    assert u["in_distribution"].shape == (3,) and u["in_distribution"].all()
    assert np.array_equal(u["executed_action"], [1, 1, 1])
    env._obs = np.array(obs)
    env._obs[1, 1] = 50.0  # sub-env 1 sees a fault
    _, _, _, _, info = env.step(np.ones(3, np.int64))
    assert info["uaq"]["in_distribution"].tolist() == [True, False, True]
    assert info["uaq"]["executed_action"].tolist() == [1, 0, 1]


def test_in_process_metrics_use_the_service_names(guard):
    pytest.importorskip("prometheus_client")
    from uaq_monitor.serve.metrics import Metrics

    m = Metrics.for_guard(guard)
    env = GuardedEnv(SensorFault(gym.make("CartPole-v1"), onset=5), guard, metrics=m,
                     on_ood="fallback", on_alarm="report")  # fmt: skip
    obs, _ = env.reset(seed=0)
    for _ in range(8):
        obs, *_ = env.step(guard.decide(obs).requested_action)
    get = m.registry.get_sample_value
    ind = get("uaq_decisions_total", {"outcome": "in_distribution"})
    ood = get("uaq_decisions_total", {"outcome": "ood"})
    assert ind + ood == 8 and ood >= 1
    assert get("uaq_fallbacks_total") == ood
    assert get("uaq_threshold") == guard.threshold
    assert get("uaq_model_info", {"name": "cartpole-energy-dqn", "sha256": guard.artifact.sha256,
                                  "algorithm": "energy-dqn"}) == 1.0  # fmt: skip


def test_each_observation_is_decided_once(guard):
    from uaq_monitor.serve.metrics import Metrics

    pytest.importorskip("prometheus_client")
    metrics = Metrics.for_guard(guard)
    env = GuardedEnv(gym.make("CartPole-v1"), guard, metrics=metrics)
    env.reset(seed=0)
    for _ in range(3):
        env.step(0)
    assert sum(guard.counts.values()) == 3
    decided = sum(
        metrics.registry.get_sample_value("uaq_decisions_total", {"outcome": r}) or 0.0
        for r in ("in_distribution", "ood", "error")
    )
    assert decided == 3

"""The shift registry beyond CartPole: every scenario of every registered world leaves the
episode alone before its onset, changes it from the onset on, and is undone by the reset."""

import numpy as np
import pytest
from noisy_envs import obs_noise_cartpole

from uaq_monitor.envs.scenarios import SCENARIOS, ShiftedEnv, make_shifted, scenario_names

pytest.importorskip("gymnasium")

WORLDS = [w for w in SCENARIOS if w != "LunarLander-v2"]


def play(env, seed: int, steps: int, actions) -> np.ndarray:
    obs, _ = env.reset(seed=seed)
    out = [obs]
    for t in range(steps):
        obs, _, term, trunc, _ = env.step(actions[t])
        out.append(obs)
        if term or trunc:
            break
    return np.array(out)


@pytest.mark.parametrize("world", WORLDS)
def test_each_scenario_waits_for_its_onset_changes_the_episode_and_is_undone(world):
    if world.startswith("LunarLander"):
        pytest.importorskip("Box2D")
    n_act = make_shifted(world, "none", 0).action_space.n
    actions = np.random.default_rng(0).integers(n_act, size=60)
    nominal = play(make_shifted(world, "none", 0), 7, 60, actions)
    for name in scenario_names(world)[1:]:
        env = make_shifted(world, name, 20, seed=1)
        shifted = play(env, 7, 60, actions)
        n = min(len(nominal), len(shifted))
        assert np.array_equal(shifted[:20], nominal[:20]), name  # nothing before the onset
        assert not np.allclose(shifted[21:n], nominal[21:n]), name  # something after it
        again = play(env, 7, 60, actions)  # the reset undid it: same shifted episode again
        assert np.allclose(again[:20], nominal[:20]), name


def test_unknown_scenarios_and_worlds_are_refused_with_the_known_ones():
    with pytest.raises(ValueError, match="no shift scenarios for 'Pendulum-v1'"):
        scenario_names("Pendulum-v1")
    with pytest.raises(ValueError, match="unknown scenario 'nope' for Acrobot-v1"):
        make_shifted("Acrobot-v1", "nope", 5)
    assert "sensor-noise" in scenario_names("CartPole-v1")
    assert isinstance(make_shifted("Acrobot-v1", "actuator", 5), ShiftedEnv)


def _dexter():
    from uaq_monitor.envs import make_env, peers

    return make_env(peers.env_id("ARNO", "Light"))


def _pixel_noise():
    pytest.importorskip("ale_py")
    from uaq_monitor.envs.atari_shifts import make_atari_shifted

    return make_atari_shifted("PongNoFrameskip-v4", "pixel-noise", 0, seed=0)


NOISY = {  # envs with noise of their own, built alike (the same construction seed)
    "obs-noise variant": obs_noise_cartpole,
    "Atari pixel noise": _pixel_noise,
    "CartPole sensor noise": lambda: make_shifted("CartPole-v1", "sensor-noise", 0, seed=0),
    "Acrobot sensor noise": lambda: make_shifted("Acrobot-v1", "sensor-noise", 0, seed=0),
    "DEXTER ARNO": _dexter,
}


@pytest.mark.parametrize("make", list(NOISY.values()), ids=list(NOISY))
def test_an_episodes_noise_follows_its_seed_not_the_envs_history(make):
    # a calibration plays its seeds on envs built alike, several episodes on each: an
    # episode must be its seed's whichever env plays it and whatever it played before
    actions = np.zeros(30, int)
    reused = make()
    first = play(reused, 1, 30, actions)
    second = play(reused, 2, 30, actions)
    assert np.array_equal(play(make(), 2, 30, actions), second)
    assert np.array_equal(play(make(), 1, 30, actions), first)


def test_a_wrappers_noise_is_its_own_not_the_envs_nor_another_wrappers():
    # gymnasium seeds the env's np_random with default_rng(seed); a wrapper seeded from the
    # same seed must not replay those draws (LunarLander draws its engine dispersion from
    # them) nor those of another wrapper given the same seed (a nominal variant under a shift)
    import gymnasium as gym

    from uaq_monitor.envs.shifts import NominalVariant, ShiftedCartPole

    built = [
        NominalVariant(gym.make("CartPole-v1"), "obs-noise", seed=3),
        ShiftedCartPole(gym.make("CartPole-v1"), "sensor-noise", onset=0, seed=3),
        make_shifted("Acrobot-v1", "sensor-noise", 0, seed=3),
    ]
    reset = NominalVariant(gym.make("CartPole-v1"), "force-jitter", seed=0)
    reset.reset(seed=3)  # draws nothing at the reset: its stream as the seed made it
    draws = [w.rng.normal(size=8) for w in [*built, reset]]
    env_stream = np.random.default_rng(3).normal(size=8)
    for i, d in enumerate(draws):
        assert not np.allclose(d, env_stream), i
        for j in range(i):
            if j < len(built) and i < len(built):  # two wrappers of one seed
                assert not np.allclose(d, draws[j]), (i, j)

import gymnasium as gym
import numpy as np
import pytest
import torch

from uaq_monitor.envs import CHAIN_ENV_ID, register_envs
from uaq_monitor.envs.chain import optimal_q
from uaq_monitor.train import train
from uaq_monitor.train.config import preset
from uaq_monitor.train.networks import ood_score


def test_chain_dynamics():
    register_envs()
    env = gym.make(CHAIN_ENV_ID)
    starts = {float(env.reset(seed=s)[0][0]) for s in range(200)}
    assert starts == {1.0, 2.0, 3.0, 4.0, 5.0}
    env.reset(seed=0)
    env.unwrapped._pos = 1
    obs, r, term, trunc, _ = env.step(0)
    assert (obs[0], r, term) == (0.0, 1.0, True)
    env.unwrapped._pos = 4
    obs, r, term, _, _ = env.step(1)
    assert (obs[0], r, term) == (5.0, 0.0, False)
    with pytest.raises(ValueError):
        env.step(2)


def test_optimal_q():
    q = optimal_q([1, 3, 5], gamma=0.9)
    assert np.allclose(q, [[1.0, 0.81], [0.81, 0.81], [0.81, 1.0]])
    with pytest.raises(ValueError):
        optimal_q([0], 0.9)


@pytest.mark.slow
@pytest.mark.parametrize("algo", ["dqn", "energy-dqn"])
def test_vanilla_and_ours_converge_to_q_star_on_the_chain(algo):
    # 20,000 steps: a converged network (0.008 / 0.010 from Q* here); at 10,000 the
    # energy-DQN was 0.030 off on one machine and under 0.02 on another
    r = train(preset(algo, CHAIN_ENV_ID, seed=0, total_steps=20_000))
    positions = np.arange(1, 6)
    with torch.no_grad():
        q = r.q_net.q_values(torch.tensor(positions, dtype=torch.float32).view(-1, 1)).numpy()
    assert np.abs(q - optimal_q(positions, r.config.gamma)).max() < 0.02
    assert r.eval_return == 1.0
    if algo == "energy-dqn":  # and OOD positions fall below the margin
        ood = np.array([[-10.0], [-5.0], [10.0], [16.0]], dtype=np.float32)
        assert np.all(ood_score(r.q_net, ood) < r.config.e_out)

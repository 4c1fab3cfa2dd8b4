import pytest

from uaq_monitor.errors import ConfigError
from uaq_monitor.train.config import TrainConfig, preset


def test_cartpole_presets_are_table3():
    c = preset("energy-dqn", "CartPole-v0")
    assert (c.buffer_size, c.learning_rate, c.batch_size, c.learning_starts) == (
        100_000,
        2.3e-3,
        64,
        1000,
    )
    assert (c.target_update_interval, c.train_freq, c.gradient_steps) == (10, 256, 128)
    assert (c.exploration_fraction, c.exploration_final_eps) == (0.16, 0.04)
    assert c.hidden_sizes == (256, 256)
    assert (c.reg_weight, c.e_out) == (0.01, 0.0)
    assert c.ood_std == (2.0, 5.0, 0.2, 5.0)
    q = preset("energy-qrdqn", "CartPole-v0")
    assert (q.q_kind, q.reg_weight, q.n_quantiles, q.max_grad_norm) == ("qrdqn", 0.001, 25, None)
    assert preset("dqn", "CartPole-v0").reg_weight == 0.0


def test_atari_preset_uses_cnn_and_noise_squares():
    c = preset("energy-qrdqn", "ALE/Pong-v5")
    assert (c.net, c.ood_source, c.n_quantiles, c.batch_size) == (
        "nature_cnn",
        "noise_square",
        200,
        32,
    )


def test_round_trip_and_validation():
    c = preset("ensemble", "CartPole-v1", seed=3)
    assert TrainConfig.from_dict(c.to_dict()) == c
    with pytest.raises(ConfigError, match="unknown config fields"):
        TrainConfig.from_dict({**c.to_dict(), "bogus": 1})
    with pytest.raises(ConfigError, match="q_kind"):
        TrainConfig(q_kind="c51")
    with pytest.raises(ConfigError, match="gamma"):
        TrainConfig(gamma=1.5)
    with pytest.raises(ConfigError, match="ensemble"):
        preset("ensemble", reg_weight=0.01)
    with pytest.raises(ConfigError, match="unknown algorithm"):
        preset("ppo")


def test_qrdqn_adam_eps_follows_the_batch_size_it_trains_with():
    assert preset("qrdqn", "CartPole-v1").adam_eps == pytest.approx(0.01 / 64)
    assert preset("qrdqn", "CartPole-v1", batch_size=32).adam_eps == pytest.approx(0.01 / 32)
    assert preset("energy-qrdqn", "ALE/Pong-v5").adam_eps == pytest.approx(0.01 / 32)
    assert preset("qrdqn", "CartPole-v1", batch_size=32, adam_eps=1e-3).adam_eps == 1e-3
    assert preset("dqn", "CartPole-v1", batch_size=32).adam_eps == 1e-8


def test_ood_fraction_is_validated():
    assert preset("energy-dqn", "CartPole-v1", ood_fraction=0.25).ood_fraction == 0.25
    for bad in (0.0, 1.5):
        with pytest.raises(ConfigError, match="ood_fraction"):
            preset("energy-dqn", "CartPole-v1", ood_fraction=bad)

import numpy as np
import pytest

from uaq_monitor.train.replay import ReplayBuffer


def fill(buf, episodes, rng):
    """Episodes of observations [ep, t]; returns the list of true transitions."""
    truth = []
    for ep, length in enumerate(episodes):
        obs = np.array([ep, 0], dtype=np.float32)
        for t in range(length):
            nxt = np.array([ep, t + 1], dtype=np.float32)
            end = t == length - 1
            buf.add(obs, t % 2, float(t), nxt, terminated=end, episode_end=end, rng=rng)
            truth.append((tuple(obs), t % 2, float(t), float(end), tuple(nxt)))
            obs = nxt
    return truth


def test_samples_are_true_transitions_never_across_episodes():
    rng = np.random.default_rng(0)
    buf = ReplayBuffer(100, (2,), np.float32)
    truth = set(fill(buf, [3, 1, 5, 2], rng))
    assert len(buf) == len(truth) == 11
    b = buf.sample(500, rng)
    got = {
        (tuple(o), int(a), float(r), float(d), tuple(n))
        for o, a, r, d, n in zip(
            b.obs.numpy(),
            b.actions.numpy(),
            b.rewards.numpy(),
            b.terminated.numpy(),
            b.next_obs.numpy(),
            strict=True,
        )
    }
    assert got == truth  # every sample is real and, with 500 draws, all 11 appear


def test_each_observation_is_stored_once():
    rng = np.random.default_rng(0)
    buf = ReplayBuffer(100, (2,), np.float32)
    fill(buf, [4, 4], rng)
    # 8 transitions use 8 + 2 slots (one final observation per episode), not 16.
    assert buf.filled == 10


def test_wraparound_drops_overwritten_transitions():
    rng = np.random.default_rng(0)
    buf = ReplayBuffer(8, (2,), np.float32)
    truth = fill(buf, [6, 6], rng)  # 14 slots written into 8
    b = buf.sample(400, rng)
    pairs = {(tuple(o), tuple(n)) for o, n in zip(b.obs.numpy(), b.next_obs.numpy(), strict=True)}
    real = {(t[0], t[4]) for t in truth}
    assert pairs <= real
    assert all(o[0] == n[0] and n[1] == o[1] + 1 for o, n in pairs)


def test_uint8_frames_keep_their_dtype():
    rng = np.random.default_rng(0)
    buf = ReplayBuffer(10, (1, 4, 4), np.uint8)
    frame = np.full((1, 4, 4), 200, np.uint8)
    buf.add(frame, 0, 1.0, frame, False, False, rng)
    b = buf.sample(2, rng)
    assert buf.obs.dtype == np.uint8 and b.obs.dtype.is_floating_point is False
    assert int(b.obs.max()) == 200


def test_bootstrap_masks_follow_probability():
    rng = np.random.default_rng(0)
    buf = ReplayBuffer(5000, (1,), np.float32, n_heads=10, bootstrap_prob=0.9)
    o = np.zeros(1, np.float32)
    for _ in range(2000):
        buf.add(o, 0, 0.0, o, False, False, rng)
    b = buf.sample(1000, rng)
    assert b.masks.shape == (1000, 10)
    assert 0.87 < float(b.masks.mean()) < 0.93


def test_empty_buffer_cannot_be_sampled():
    with pytest.raises(ValueError, match="no complete transition"):
        ReplayBuffer(10, (1,), np.float32).sample(4, np.random.default_rng(0))

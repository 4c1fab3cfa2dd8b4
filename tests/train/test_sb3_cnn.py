"""SB3 CnnPolicy agents on Atari frame stacks through `uaq import sb3`: tiny agents trained
for a few hundred steps with SB3's own Atari wrappers, imported unpickled, checked against
SB3's own loading of the same zip on our pipeline's frames, and guarded."""

import numpy as np
import pytest
import torch

from uaq_monitor import Guard
from uaq_monitor.errors import ArtifactError
from uaq_monitor.train.sb3 import import_sb3, read_sb3_zip, to_q_network_state

pytest.importorskip("ale_py")
pytest.importorskip("cv2")
sb3 = pytest.importorskip("stable_baselines3")
sb3_contrib = pytest.importorskip("sb3_contrib")

GAME = "PongNoFrameskip-v4"
pytestmark = pytest.mark.slow


def _sb3_atari_env():
    from stable_baselines3.common.env_util import make_atari_env
    from stable_baselines3.common.vec_env import VecFrameStack

    from uaq_monitor.envs.atari import register_atari

    register_atari()
    return VecFrameStack(make_atari_env(GAME, n_envs=1, seed=0), n_stack=4)


@pytest.fixture(scope="module")
def zips(tmp_path_factory):
    """A DQN, a QR-DQN and a PPO CnnPolicy, trained for a few hundred steps."""
    torch.set_num_threads(1)
    out = tmp_path_factory.mktemp("sb3-cnn")
    env = _sb3_atari_env()
    off = dict(buffer_size=1000, learning_starts=100, train_freq=4, seed=0, device="cpu")
    sb3.DQN("CnnPolicy", env, **off).learn(300).save(out / "dqn.zip")
    sb3_contrib.QRDQN("CnnPolicy", env, policy_kwargs=dict(n_quantiles=20),
                      **off).learn(300).save(out / "qrdqn.zip")  # fmt: skip
    sb3.PPO("CnnPolicy", env, n_steps=64, batch_size=32, n_epochs=1, seed=0,
            device="cpu").learn(64).save(out / "ppo.zip")  # fmt: skip
    sb3.PPO("CnnPolicy", env, n_steps=64, batch_size=32, n_epochs=1, seed=0, device="cpu",
            policy_kwargs=dict(share_features_extractor=False)).learn(64).save(
        out / "ppo-separate.zip")  # fmt: skip
    env.close()
    return out


def _frames(n: int = 200) -> np.ndarray:
    """Frame stacks of our own Atari pipeline (uaq calibrate's env), random play."""
    from uaq_monitor.envs import make_env

    env = make_env(GAME)
    obs, _ = env.reset(seed=3)
    rng = np.random.default_rng(3)
    out = []
    for _ in range(n):
        out.append(obs)
        obs, _, term, trunc, _ = env.step(int(rng.integers(env.action_space.n)))
        if term or trunc:
            obs, _ = env.reset()
    env.close()
    return np.stack(out)


@pytest.mark.parametrize("kind", ["dqn", "qrdqn"])
def test_a_cnn_q_agent_is_imported_with_parity_on_500_frame_stacks(zips, tmp_path, kind):
    meta = import_sb3(zips / f"{kind}.zip", tmp_path / "m.onnx", env_id=GAME)
    parity = meta["source"]["sb3_parity"]
    assert parity["n_states"] == 500 and parity["action_mismatches"] == 0
    assert meta["source"]["features_extractor"] == "NatureCNN"
    assert meta["observation"]["shape"] == [4, 84, 84]
    # SB3's own loading of the same zip (it unpickles: fine here) on our pipeline's frames
    algo = sb3.DQN if kind == "dqn" else sb3_contrib.QRDQN
    model = algo.load(zips / f"{kind}.zip", device="cpu")
    frames = _frames()
    theirs, _ = model.predict(frames, deterministic=True)
    guard = Guard.load(tmp_path / "m.onnx", threshold=-1e9, fallback_action=0)
    batch = guard.decide_batch(frames)  # uint8 frames as the env gives them
    assert np.array_equal(batch.requested_action, theirs)
    with torch.no_grad():
        obs = model.policy.obs_to_tensor(frames)[0]
        q = model.q_net(obs) if kind == "dqn" else model.policy.quantile_net(obs).mean(dim=1)
    want = torch.logsumexp(q, dim=1).numpy()
    np.testing.assert_allclose(batch.energy, want, rtol=1e-5, atol=1e-4)


def test_a_cnn_actor_critic_exports_its_value_and_entropy(zips, tmp_path):
    meta = import_sb3(zips / "ppo.zip", tmp_path / "ppo.onnx")  # no env: random frames
    assert meta["source"]["sb3_parity"]["n_states"] == 500
    model = sb3.PPO.load(zips / "ppo.zip", device="cpu")
    frames = _frames(64)
    guard = Guard.load(tmp_path / "ppo.onnx", threshold=-1e9, fallback_action=0)
    with torch.no_grad():
        values = model.policy.predict_values(model.policy.obs_to_tensor(frames)[0])
    np.testing.assert_allclose(guard.decide_batch(frames).energy, values.squeeze(-1).numpy(),
                               rtol=1e-5, atol=1e-4)  # fmt: skip


def test_separate_actor_critic_extractors_are_refused_with_a_reason(zips, tmp_path):
    with pytest.raises(ArtifactError, match="share_features_extractor=False"):
        import_sb3(zips / "ppo-separate.zip", tmp_path / "x.onnx")


def test_a_cnn_agent_is_not_finetuned_silently(zips):
    with pytest.raises(ArtifactError, match="CnnPolicy"):
        to_q_network_state(read_sb3_zip(zips / "dqn.zip"))


def test_a_cnn_agent_refuses_an_env_of_another_shape(zips):
    with pytest.raises(ArtifactError, match="CartPole-v1 observes"):
        read_sb3_zip(zips / "dqn.zip", "CartPole-v1")

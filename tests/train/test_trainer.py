import json

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium import spaces
from typer.testing import CliRunner

from uaq_monitor.cli import app
from uaq_monitor.errors import ArtifactError
from uaq_monitor.train import train
from uaq_monitor.train.checkpoint import load_checkpoint
from uaq_monitor.train.config import preset
from uaq_monitor.train.networks import ood_score
from uaq_monitor.train.trainer import linear_epsilon

FAST = dict(
    total_steps=1500,
    learning_starts=200,
    train_freq=100,
    gradient_steps=10,
    hidden_sizes=(32, 32),
    eval_episodes=2,
    log_interval=500,
)


def weights(result):
    return {k: v.clone() for k, v in result.q_net.state_dict().items()}


@pytest.mark.parametrize("algo", ["dqn", "energy-dqn", "qrdqn", "energy-qrdqn", "ensemble"])
def test_smoke_run_every_method(algo, tmp_path):
    r = train(preset(algo, "CartPole-v1", **FAST), tmp_path)
    assert r.n_updates == 13 * 10  # phases at 300, 400, ..., 1500
    assert len(r.evaluation.returns) == 2 and r.evaluation.states.shape[1] == 4
    rows = [json.loads(line) for line in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert [row["step"] for row in rows] == [500, 1000, 1500]
    assert rows[-1]["td_loss"] > 0
    if algo.startswith("energy"):
        assert rows[-1]["reg_loss"] >= 0 and np.isfinite(rows[-1]["energy_ood"])
    s = ood_score(r.q_net, r.evaluation.states)
    assert s.shape == (len(r.evaluation.states),) and np.all(np.isfinite(s))


def test_same_seed_same_result_different_seed_differs():
    a = train(preset("energy-dqn", "CartPole-v1", seed=1, **FAST))
    b = train(preset("energy-dqn", "CartPole-v1", seed=1, **FAST))
    c = train(preset("energy-dqn", "CartPole-v1", seed=2, **FAST))
    wa, wb, wc = weights(a), weights(b), weights(c)
    assert all(torch.equal(wa[k], wb[k]) for k in wa)
    assert a.evaluation.returns == b.evaluation.returns
    assert [r["td_loss"] for r in a.log] == [r["td_loss"] for r in b.log]
    assert not all(torch.equal(wa[k], wc[k]) for k in wa)


def test_regulariser_lowers_energy_of_ood_training_states():
    cfg = dict(FAST, total_steps=3000)
    vanilla = train(preset("dqn", "CartPole-v1", seed=0, **cfg))
    ours = train(preset("energy-dqn", "CartPole-v1", seed=0, reg_weight=0.1, **cfg))
    x = np.random.default_rng(5).normal(size=(2000, 4)) * [2.0, 5.0, 0.2, 5.0]
    x = np.clip(x, [-4.8, -np.inf, -0.418, -np.inf], [4.8, np.inf, 0.418, np.inf])
    x = x.astype(np.float32)
    e_ours, e_vanilla = ood_score(ours.q_net, x), ood_score(vanilla.q_net, x)
    assert np.mean(np.maximum(e_ours, 0.0) ** 2) < 0.5 * np.mean(np.maximum(e_vanilla, 0.0) ** 2)


def test_epsilon_schedule_is_sb3_linear():
    c = preset("dqn", "CartPole-v0", total_steps=100_000)
    assert linear_epsilon(c, 0) == 1.0
    assert linear_epsilon(c, 8000) == pytest.approx(0.52)
    assert linear_epsilon(c, 16_000) == 0.04 and linear_epsilon(c, 99_999) == 0.04


def test_checkpoint_round_trip_and_tamper_detection(tmp_path):
    r = train(preset("energy-qrdqn", "CartPole-v1", **FAST), tmp_path)
    config, net, meta = load_checkpoint(tmp_path)
    assert config == r.config
    assert meta["score_direction"] == "higher_is_in_distribution"
    assert meta["observation"]["shape"] == [4] and meta["observation"]["high"][1] is None
    x = torch.randn(16, 4)
    assert torch.equal(net.q_values(x), r.q_net.q_values(x))

    w = tmp_path / "weights.safetensors"
    data = bytearray(w.read_bytes())
    data[-1] ^= 0xFF
    w.write_bytes(bytes(data))
    with pytest.raises(ArtifactError, match="SHA-256"):
        load_checkpoint(tmp_path)
    (tmp_path / "config.json").write_text("{not json")
    with pytest.raises(ArtifactError, match="not valid JSON"):
        load_checkpoint(tmp_path)
    (tmp_path / "config.json").write_text(json.dumps({"format": "something-else"}))
    with pytest.raises(ArtifactError, match="not a uaq-checkpoint"):
        load_checkpoint(tmp_path)
    with pytest.raises(ArtifactError, match="not a checkpoint"):
        load_checkpoint(tmp_path / "missing")


class TinyFrames(gym.Env):
    """uint8 frames [2, 36, 36]; the reward says whether the action matched the frame's side."""

    def __init__(self):
        self.observation_space = spaces.Box(0, 255, (2, 36, 36), np.uint8)
        self.action_space = spaces.Discrete(2)

    def _frame(self):
        self.side = int(self.np_random.integers(2))
        f = np.zeros((2, 36, 36), np.uint8)
        f[:, :, self.side * 18 : (self.side + 1) * 18] = 255
        return f

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return self._frame(), {}

    def step(self, action):
        r = float(action == self.side)
        self.t += 1
        return self._frame(), r, False, self.t >= 10, {}


def test_image_observations_train_with_cnn_and_noise_squares(tmp_path):
    if "uaq-test/TinyFrames-v0" not in gym.registry:
        gym.register("uaq-test/TinyFrames-v0", entry_point=TinyFrames)
    c = preset(
        "energy-dqn",
        "uaq-test/TinyFrames-v0",
        ood_source="noise_square",
        **dict(FAST, total_steps=600, buffer_size=500),
    )
    r = train(c, tmp_path)
    assert isinstance(r.q_net.torso[1][0], torch.nn.Conv2d)  # 'auto' picked the CNN
    assert r.evaluation.states.dtype == np.uint8
    _, net, meta = load_checkpoint(tmp_path)
    assert meta["observation"]["dtype"] == "uint8"


def test_cli_train_reports_detection(tmp_path):
    out = tmp_path / "run"
    res = CliRunner().invoke(
        app,
        [
            "train",
            "--steps",
            "1200",
            "--no-progress",
            "--out",
            str(out),
            "--set",
            "hidden_sizes=[32,32]",
            "--set",
            "eval_episodes=3",
        ],
    )
    assert res.exit_code == 0, res.output
    assert "FPR95" in res.output and "chain-outside" in res.output
    assert (out / "weights.safetensors").is_file()
    bad = CliRunner().invoke(app, ["train", "--algo", "ppo", "--no-progress"])
    assert bad.exit_code == 2 and "unknown algorithm" in bad.output


class Float64Line(gym.Env):
    """float64 observations; moving right (1) pays."""

    def __init__(self):
        self.observation_space = spaces.Box(-10.0, 10.0, (3,), np.float64)
        self.action_space = spaces.Discrete(2)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return self.np_random.uniform(-1, 1, 3), {}

    def step(self, action):
        self.t += 1
        return self.np_random.uniform(-1, 1, 3), float(action), False, self.t >= 5, {}


def test_float64_envs_and_the_box_default_source(tmp_path):
    if "uaq-test/Float64Line-v0" not in gym.registry:
        gym.register("uaq-test/Float64Line-v0", entry_point=Float64Line)
    r = train(preset("energy-dqn", "uaq-test/Float64Line-v0", **FAST), tmp_path)
    assert r.eval_return == 5.0
    _, _, meta = load_checkpoint(tmp_path)
    assert meta["observation"]["dtype"] == "float32"


def test_non_box_observations_are_refused():
    with pytest.raises(ValueError, match="need a Box"):
        train(preset("dqn", "FrozenLake-v1", **FAST))


@pytest.mark.parametrize("algo", ["dqn", "qrdqn", "ensemble"])
def test_double_dqn_targets_take_the_online_argmax(algo):
    """r + gamma (1 - d) Q_target(s', argmax_a Q_online(s', a)); the ensemble per member."""
    from uaq_monitor.train.networks import build_q_network
    from uaq_monitor.train.replay import ReplayBatch
    from uaq_monitor.train.trainer import _Learner

    c = preset(algo, "CartPole-v1", double_dqn=True, hidden_sizes=(16,))
    torch.manual_seed(0)
    online = build_q_network(c, (4,), np.float32, 2)
    target = build_q_network(c, (4,), np.float32, 2)  # different weights
    learner = _Learner(c, online, target, None)
    n = 64
    b = ReplayBatch(
        obs=torch.randn(n, 4), actions=torch.randint(0, 2, (n,)), rewards=torch.rand(n),
        terminated=(torch.rand(n) < 0.2).float(), next_obs=torch.randn(n, 4) * 3, masks=None,
    )  # fmt: skip
    got = learner._targets(b, learner._online_next(b.next_obs))
    with torch.no_grad():
        on, tg = online(b.next_obs), target(b.next_obs)
    keep = (1 - b.terminated) * c.gamma
    if algo == "ensemble":  # [B, K, A]: each member's own online argmax
        a = on.argmax(dim=2, keepdim=True)
        want = b.rewards[:, None] + keep[:, None] * tg.gather(2, a).squeeze(2)
    elif algo == "qrdqn":  # [B, N, A]: argmax of the online mean, all target quantiles
        a = on.mean(dim=1).argmax(dim=1)
        want = b.rewards[:, None] + keep[:, None] * tg[torch.arange(n), :, a]
    else:
        a = on.argmax(dim=1)
        want = b.rewards + keep * tg[torch.arange(n), a]
    torch.testing.assert_close(got, want)
    plain = learner._targets(b)  # the target network's own argmax: a different target
    assert not torch.allclose(got, plain)


def test_train_puts_torch_process_settings_back(tmp_path):
    before = torch.get_num_threads()
    torch.set_num_threads(2)  # differs from the run's 1 thread, so a leak would show
    try:
        cfg = preset("dqn", "CartPole-v1", **{**FAST, "total_steps": 300}, torch_threads=1)
        train(cfg, tmp_path)
        assert torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(before)
    tiny = torch.tensor([1e-42])  # a float32 denormal survives with flushing off
    assert (tiny * 1.0).item() != 0.0


def test_select_every_keeps_the_weights_of_the_best_greedy_evaluation(tmp_path):
    """select_every: the online network is evaluated greedily every that many steps (and at
    the end); the weights kept, saved and exported are those of the best mean return, which
    the checkpoint records with its step: re-evaluated on the selection seeds they give that
    return, and no evaluation in the log beats it."""
    from uaq_monitor.envs.rollouts import SELECT_SEED_OFFSET, rollout
    from uaq_monitor.train.networks import greedy_policy

    # learns enough that the evaluations differ (here the best, 158, is at 3,000 of 4,000
    # steps, the last 145: the kept weights are not the last)
    cfg = preset("dqn", "CartPole-v1", **{**FAST, "total_steps": 4000, "train_freq": 50,
                                          "gradient_steps": 50, "select_every": 500,
                                          "select_episodes": 3})  # fmt: skip
    r = train(cfg, tmp_path)
    extra = r.config.extra
    rows = [json.loads(line) for line in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    scored = {row["step"]: row["select_return"] for row in rows if "select_return" in row}
    assert sorted(scored) == list(range(500, 4001, 500))  # after learning_starts
    assert len(set(scored.values())) > 1
    assert extra["selected_step"] in scored
    assert extra["selected_return"] == max(scored.values()) == scored[extra["selected_step"]]
    again = rollout(greedy_policy(r.q_net), "CartPole-v1", 3, seed=SELECT_SEED_OFFSET + cfg.seed)
    assert again.mean_return == extra["selected_return"]
    saved_config, saved_net, _ = load_checkpoint(tmp_path)
    assert saved_config.extra["selected_step"] == extra["selected_step"]
    for k, v in saved_net.state_dict().items():
        assert torch.equal(v, r.q_net.state_dict()[k])


def test_select_every_is_refused_beside_checkpoint_every():
    from uaq_monitor.errors import ConfigError

    with pytest.raises(ConfigError, match="select_every cannot be combined"):
        preset("dqn", "CartPole-v1", select_every=1000, checkpoint_every=1000)

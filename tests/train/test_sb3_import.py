"""Bring your own agent: real Stable-Baselines3 agents through `uaq import sb3`, the Guard and
`uaq finetune`; zips we must refuse, refused without being unpickled."""

import base64
import io
import json
import pickle
import zipfile

import numpy as np
import pytest
import torch
from torch import nn

from uaq_monitor import Guard
from uaq_monitor.artifact import load_artifact
from uaq_monitor.errors import ArtifactError, ConfigError
from uaq_monitor.evaluation.calibrate import calibrate_model, rollout_states
from uaq_monitor.train.export import export_q_network
from uaq_monitor.train.sb3 import import_sb3, read_sb3_zip

sb3 = pytest.importorskip("stable_baselines3")
sb3_contrib = pytest.importorskip("sb3_contrib")
gym = pytest.importorskip("gymnasium")

ENV = "CartPole-v1"
SMALL = dict(policy_kwargs=dict(net_arch=[32, 32]), seed=0, device="cpu")
OFF_POLICY = dict(learning_starts=200, train_freq=4, gradient_steps=1, target_update_interval=100)


def _train(kind: str, path):
    torch.set_num_threads(1)
    if kind == "dqn":
        model = sb3.DQN("MlpPolicy", ENV, **SMALL, **OFF_POLICY)
    elif kind == "qrdqn":
        kw = dict(SMALL, policy_kwargs=dict(net_arch=[32, 32], n_quantiles=10))
        model = sb3_contrib.QRDQN("MlpPolicy", ENV, **kw, **OFF_POLICY)
    elif kind == "ppo":
        model = sb3.PPO("MlpPolicy", ENV, n_steps=256, batch_size=64, n_epochs=2, **SMALL)
    else:
        model = sb3.A2C("MlpPolicy", ENV, **SMALL)
    model.learn(2000)
    model.save(path)
    return model


@pytest.fixture(scope="module")
def agents(tmp_path_factory):
    d = tmp_path_factory.mktemp("sb3")
    return {k: (d / f"{k}.zip", _train(k, d / f"{k}.zip")) for k in ("dqn", "qrdqn", "ppo", "a2c")}


def _states(n=1000, seed=0):
    # CartPole-like states in and around the training range
    rng = np.random.default_rng(seed)
    return (rng.normal(0, 1, (n, 4)) * [1.0, 1.0, 0.1, 1.0]).astype(np.float32)


@pytest.mark.parametrize("kind", ["dqn", "qrdqn"])
def test_q_agents_import_with_parity_to_sb3(agents, kind, tmp_path):
    zip_path, model = agents[kind]
    meta = import_sb3(zip_path, tmp_path / "m.onnx", env_id=ENV)
    assert meta["algorithm"] == f"sb3-{kind}" and meta["q_kind"] == kind
    assert meta["source"]["sb3_parity"]["action_mismatches"] == 0
    art = load_artifact(tmp_path / "m.onnx")
    x = _states()
    q, e, a = art.session.run(["q_values", "energy", "action"], {"obs": x})
    with torch.no_grad():
        t = torch.from_numpy(x)
        want = model.q_net(t) if kind == "dqn" else model.policy.quantile_net(t).mean(dim=1)
    np.testing.assert_allclose(q, want.numpy(), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(e, torch.logsumexp(want, 1).numpy(), rtol=1e-5, atol=1e-5)
    np.testing.assert_array_equal(a, model.predict(x, deterministic=True)[0])


@pytest.mark.parametrize("kind", ["ppo", "a2c"])
def test_actor_critic_agents_export_value_and_entropy(agents, kind, tmp_path):
    zip_path, model = agents[kind]
    meta = import_sb3(zip_path, tmp_path / "m.onnx", env_id=ENV)
    assert meta["algorithm"] == f"sb3-{kind}" and meta["q_kind"] == "actor_critic"
    assert meta["score_output"] == "value" and meta["score_outputs"] == ["value", "neg_entropy"]
    assert "baseline" in meta["score_note"]
    art = load_artifact(tmp_path / "m.onnx")
    x = _states()
    logits, a, v, ne = art.session.run(["logits", "action", "value", "neg_entropy"], {"obs": x})
    with torch.no_grad():
        t = torch.from_numpy(x)
        dist = model.policy.get_distribution(t)
        want_v = model.policy.predict_values(t).squeeze(-1).numpy()
        want_ne = -dist.entropy().numpy()
        want_logp = dist.distribution.logits.numpy()
    np.testing.assert_allclose(v, want_v, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(ne, want_ne, rtol=1e-5, atol=1e-5)
    logp = logits - np.log(np.exp(logits).sum(axis=1, keepdims=True))
    np.testing.assert_allclose(logp, want_logp, rtol=1e-5, atol=1e-5)
    np.testing.assert_array_equal(a, model.predict(x, deterministic=True)[0])


@pytest.mark.parametrize("kind,score", [("dqn", "energy"), ("ppo", "neg_entropy")])
def test_imported_model_calibrates_and_guards(agents, kind, score, tmp_path):
    import_sb3(agents[kind][0], tmp_path / "m.onnx", env_id=ENV)
    art = load_artifact(tmp_path / "m.onnx", score=score)
    states, source = rollout_states(art, ENV, 3, seed=0)
    cal = calibrate_model(art, states, source=source, confidence=0.5)
    assert cal.score_output == score
    cal.save(tmp_path / "cal.json")
    # the Guard thresholds the calibration's score without being told
    guard = Guard.load(tmp_path / "m.onnx", tmp_path / "cal.json", on_ood="abstain")
    assert guard.artifact.score_output == score
    d = guard.decide(states[0])
    want = art.session.run([score], {"obs": states[:1]})[0][0]
    assert d.energy == pytest.approx(float(want)) and d.threshold == cal.threshold
    b = guard.decide_batch(states[:5], q_values=True)
    assert b.q_values.shape == (5, 2)


def test_unknown_score_is_refused(agents, tmp_path):
    import_sb3(agents["dqn"][0], tmp_path / "m.onnx", env_id=ENV)
    with pytest.raises(ArtifactError, match="offers \\['energy'\\]"):
        load_artifact(tmp_path / "m.onnx", score="value")


def test_import_without_env_reads_bounds_from_the_zip(agents, tmp_path):
    meta = import_sb3(agents["dqn"][0], tmp_path / "m.onnx")
    assert meta["env_id"] is None
    assert meta["observation"]["low"][0] == pytest.approx(-4.8)
    assert meta["observation"]["low"][1] is None  # unbounded: JSON has no infinity


def test_cli_import(agents, tmp_path):
    from typer.testing import CliRunner

    from uaq_monitor.cli import app

    out = tmp_path / "m.onnx"
    r = CliRunner().invoke(app, ["import", "sb3", str(agents["a2c"][0]), "-o", str(out),
                                 "--env", ENV])  # fmt: skip
    assert r.exit_code == 0, r.output
    assert "scores value, neg_entropy" in r.output and "actions identical" in r.output
    r = CliRunner().invoke(app, ["import", "sb3", str(tmp_path / "missing.zip")])
    assert r.exit_code == 2 and r.output.startswith("error: cannot read")


# --- refusals, and nothing unpickled ----------------------------------------------------


class WritesFileWhenUnpickled:
    """Unpickling this object creates the file at ``path``: proof of unpickling."""

    def __init__(self, path):
        self.path = str(path)

    def __reduce__(self):
        return (open, (self.path, "w"))


def _rewrite(src, dst, *, data=None, policy=None):
    with zipfile.ZipFile(src) as z:
        files = {n: z.read(n) for n in z.namelist()}
    if data is not None:
        d = json.loads(files["data"])
        data(d)
        files["data"] = json.dumps(d).encode()
    if policy is not None:
        files["policy.pth"] = policy
    with zipfile.ZipFile(dst, "w") as z:
        for n, b in files.items():
            z.writestr(n, b)
    return dst


def test_the_payload_does_write_when_unpickled(tmp_path):
    # the control for the two tests below: their payload is live
    marker = tmp_path / "pwned"
    pickle.loads(pickle.dumps(WritesFileWhenUnpickled(marker))).close()
    assert marker.exists()


def test_custom_policy_class_is_refused_unpickled(agents, tmp_path):
    marker = tmp_path / "pwned"
    blob = base64.b64encode(pickle.dumps(WritesFileWhenUnpickled(marker))).decode()

    def custom(d):
        d["policy_class"] = {
            ":type:": "<class 'abc.ABCMeta'>",
            ":serialized:": blob,
            "__module__": "my_project.policies",
            "__init__": "<function MyPolicy.__init__ at 0x7f0000000000>",
        }

    bad = _rewrite(agents["dqn"][0], tmp_path / "custom.zip", data=custom)
    with pytest.raises(ArtifactError, match="my_project.policies.MyPolicy is not supported"):
        import_sb3(bad, tmp_path / "m.onnx", env_id=ENV)
    assert not marker.exists() and not (tmp_path / "m.onnx").exists()


def test_weights_with_a_pickled_object_are_refused_unpickled(agents, tmp_path):
    marker = tmp_path / "pwned"
    buf = io.BytesIO()
    torch.save({"q_net.q_net.0.weight": WritesFileWhenUnpickled(marker)}, buf)
    bad = _rewrite(agents["dqn"][0], tmp_path / "evil.zip", policy=buf.getvalue())
    with pytest.raises(ArtifactError, match="refused unread"):
        read_sb3_zip(bad, ENV)
    assert not marker.exists()


DICT_SPACE = "<class 'gymnasium.spaces.dict.Dict'>"


@pytest.mark.parametrize(
    "edit,message",
    [
        (lambda d: d["observation_space"].update({":type:": DICT_SPACE}), "dict observations"),
        (lambda d: d["policy_class"].update({"__init__": "<function CnnPolicy.__init__ at 0x0>"}),
         "NatureCNN takes channel-first uint8 frames"),
        (lambda d: d.update(policy_kwargs={
            "features_extractor_class": "<class 'my_project.Extractor'>"}),
         "features extractor"),
        (lambda d: d.update(policy_kwargs={"dueling": True}), "policy_kwargs \\['dueling'\\]"),
        (lambda d: d.update(policy_kwargs={
            "activation_fn": "<class 'my_project.Act'>"}), "activation"),
        (lambda d: d["action_space"].update(
            {":type:": "<class 'gymnasium.spaces.box.Box'>"}), "need Discrete"),
    ],
)  # fmt: skip
def test_unsupported_zips_get_one_clear_error(agents, tmp_path, edit, message):
    bad = _rewrite(agents["dqn"][0], tmp_path / "bad.zip", data=edit)
    with pytest.raises(ArtifactError, match=message):
        import_sb3(bad, tmp_path / "m.onnx", env_id=ENV)


def test_env_must_match_the_agent(agents, tmp_path):
    with pytest.raises(ArtifactError, match="Acrobot-v1 observes"):
        read_sb3_zip(agents["dqn"][0], "Acrobot-v1")


def test_not_a_zip(tmp_path):
    (tmp_path / "x.zip").write_bytes(b"not a zip")
    with pytest.raises(ArtifactError, match="cannot read"):
        read_sb3_zip(tmp_path / "x.zip")


# --- any torch module -------------------------------------------------------------------


def test_export_q_network_on_a_hand_built_module(tmp_path):
    torch.manual_seed(0)
    net = nn.Sequential(nn.Linear(4, 16), nn.Tanh(), nn.Linear(16, 3))
    space = gym.spaces.Box(-5.0, 5.0, (4,), np.float32)
    x = _states(200)
    meta = export_q_network(net, space, tmp_path / "m.onnx", env_id="my/Env-v0", id_states=x)
    assert (meta["q_kind"], meta["n_actions"], meta["algorithm"]) == ("dqn", 3, "custom-dqn")
    guard = Guard.load(tmp_path / "m.onnx", threshold=0.0, on_ood="abstain")
    with torch.no_grad():
        q = net(torch.from_numpy(x))
    b = guard.decide_batch(x)
    np.testing.assert_allclose(b.energy, torch.logsumexp(q, 1).numpy(), rtol=1e-5, atol=1e-5)
    np.testing.assert_array_equal(b.requested_action, q.argmax(1).numpy())


class SumOfInputs(nn.Module):
    def forward(self, obs):
        return obs.sum(dim=1)  # [B]: not Q-values


def test_export_q_network_refuses_a_module_of_the_wrong_shape(tmp_path):
    space = gym.spaces.Box(-5.0, 5.0, (4,), np.float32)
    with pytest.raises(ConfigError, match="Q-values \\[B, A\\].*got \\[2\\]"):
        export_q_network(SumOfInputs(), space, tmp_path / "m.onnx", env_id="x")
    assert not (tmp_path / "m.onnx").exists()


# --- finetune ---------------------------------------------------------------------------


def test_finetune_starts_from_the_zip_weights(agents, tmp_path):
    from uaq_monitor.train.finetune import finetune_sb3

    zip_path, model = agents["dqn"]
    # fewer steps than learning_starts (200): no gradient step, so the exported network
    # must be the SB3 network itself, mapped into our trainer's layout
    result, meta = finetune_sb3(
        zip_path, ENV, 150, tmp_path / "m.onnx", checkpoint=tmp_path / "ck",
        overrides={"eval_episodes": 1},
    )  # fmt: skip
    assert result.n_updates == 0
    assert meta["algorithm"] == "energy-dqn" and meta["source"]["finetuned"] is True
    assert meta["reg_weight"] == 0.01
    assert result.config.hidden_sizes == (32, 32) and result.config.learning_rate == 1e-4
    x = _states()
    q = load_artifact(tmp_path / "m.onnx").session.run(["q_values"], {"obs": x})[0]
    with torch.no_grad():
        want = model.q_net(torch.from_numpy(x)).numpy()
    np.testing.assert_allclose(q, want, rtol=1e-5, atol=1e-5)


def test_finetune_refuses_actor_critic_and_non_relu(agents, tmp_path):
    from uaq_monitor.train.finetune import finetune_sb3

    with pytest.raises(ArtifactError, match="only DQN / QR-DQN"):
        finetune_sb3(agents["ppo"][0], ENV, 100, tmp_path / "m.onnx", checkpoint=tmp_path / "c")


def test_uaq_finetune_reports_detection_before_and_after_and_where_it_wrote(agents, tmp_path):
    from typer.testing import CliRunner

    from uaq_monitor.cli import app

    zip_path, _ = agents["dqn"]
    ck = tmp_path / "ck"
    r = CliRunner().invoke(app, [
        "finetune", str(zip_path), "--env", ENV, "--steps", "400", "--checkpoint", str(ck),
        "-o", str(tmp_path / "m.onnx"), "--set", "eval_episodes=1", "--set", "train_freq=50",
    ])  # fmt: skip
    assert r.exit_code == 0, r.output
    line = next(x for x in r.output.splitlines() if x.startswith("detection (AUROC"))
    # the paper's CartPole set and the generic sensor faults, each before -> after
    for name in ("cartpole-diagonal", "sensor-noise", "sensor-stuck", "sensor-scaled"):
        assert f"{name} 0." in line or f"{name} 1." in line, line
    assert line.split("): ", 1)[1].count(" -> ") == 4
    assert f"checkpoint {ck}" in r.output and (ck / "config.json").is_file()
    assert "exploration on" in r.output

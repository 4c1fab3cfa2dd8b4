import numpy as np
import onnxruntime as ort
import pytest
import torch

from uaq_monitor import Guard
from uaq_monitor.artifact import load_artifact
from uaq_monitor.errors import ArtifactError
from uaq_monitor.train import train
from uaq_monitor.train.checkpoint import load_checkpoint
from uaq_monitor.train.config import preset
from uaq_monitor.train.export import export_onnx
from uaq_monitor.train.networks import ensemble_score

FAST = dict(
    total_steps=800,
    learning_starts=200,
    train_freq=100,
    gradient_steps=5,
    hidden_sizes=(32, 32),
    eval_episodes=2,
)


@pytest.mark.parametrize("algo", ["energy-dqn", "energy-qrdqn", "ensemble"])
def test_export_parity_and_metadata(algo, tmp_path):
    train(preset(algo, "CartPole-v1", seed=3, **FAST), tmp_path / "ck")
    meta = export_onnx(tmp_path / "ck", tmp_path / "m.onnx")
    art = load_artifact(tmp_path / "m.onnx")
    assert art.metadata == meta
    cfg, net, ck = load_checkpoint(tmp_path / "ck")
    assert (meta["algorithm"], meta["env_id"], meta["seed"]) == (algo, "CartPole-v1", 3)
    assert meta["weights_sha256"] == ck["weights_sha256"]
    assert meta["reg_weight"] == cfg.reg_weight and meta["training_steps"] == 800
    assert meta["score_direction"] == "higher_is_in_distribution"
    x = np.random.default_rng(0).normal(0, 2, (300, 4)).astype(np.float32)
    sess = ort.InferenceSession(str(tmp_path / "m.onnx"))
    q, e, a = sess.run(["q_values", "energy", "action"], {"obs": x})
    with torch.no_grad():
        raw = net(torch.from_numpy(x))
        want_q = net.q_values(torch.from_numpy(x)).numpy()
    assert np.abs(q - want_q).max() <= 1e-4
    assert np.abs(e - np.log(np.exp(want_q.astype(np.float64)).sum(1))).max() <= 1e-4
    assert a.dtype == np.int64 and np.array_equal(a, want_q.argmax(1))
    if algo == "ensemble":
        assert meta["score_output"] == "ensemble_score"
        (s,) = sess.run(["ensemble_score"], {"obs": x})
        assert np.abs(s - ensemble_score(raw).numpy()).max() <= 1e-4
        g = Guard.load(tmp_path / "m.onnx", threshold=-1.0, fallback_action=0)
        assert g.decide(x[0]).energy == pytest.approx(float(s[0]), rel=1e-5)
    else:
        assert meta["score_output"] == "energy"
    assert sess.get_inputs()[0].shape[0] == "batch"  # dynamic batch axis


def test_export_fails_loudly_on_parity_and_leaves_no_file(tmp_path):
    train(preset("dqn", "CartPole-v1", **FAST), tmp_path / "ck")
    with pytest.raises(ArtifactError, match="parity"):
        export_onnx(tmp_path / "ck", tmp_path / "m.onnx", tolerance=-1.0)
    assert not (tmp_path / "m.onnx").exists()


def test_float16_weights_halve_the_file_and_stay_within_their_tolerance(tmp_path):
    from uaq_monitor.errors import ConfigError
    from uaq_monitor.train.export import HALF_TOLERANCE, halve_weights, parity_inputs

    train(preset("energy-dqn", "CartPole-v1", seed=1, **{**FAST, "hidden_sizes": (256, 256)}),
          tmp_path / "ck")  # fmt: skip
    full = export_onnx(tmp_path / "ck", tmp_path / "full.onnx")
    meta = export_onnx(tmp_path / "ck", tmp_path / "half.onnx", weights="float16")
    assert "weights" not in full and meta["weights"]["dtype"] == "float16"
    assert load_artifact(tmp_path / "half.onnx").metadata == meta
    sizes = [(tmp_path / f).stat().st_size for f in ("full.onnx", "half.onnx")]
    assert sizes[1] < 0.6 * sizes[0]
    x = np.random.default_rng(2).normal(0, 2, (400, 4)).astype(np.float32)
    (e32, a32), (e16, a16) = (
        ort.InferenceSession(str(tmp_path / f)).run(["energy", "action"], {"obs": x})
        for f in ("full.onnx", "half.onnx")
    )
    assert e16.dtype == np.float32 and np.abs(e16 - e32).max() <= HALF_TOLERANCE
    assert np.mean(a16 == a32) > 0.95
    assert max(meta["weights"]["max_abs_error_vs_float32"].values()) <= HALF_TOLERANCE
    assert set(meta["weights"]["same_action"]) == {"in-distribution", "random"}
    assert min(meta["weights"]["same_action"].values()) > 0.95
    # a file already halved stays as it is
    before = (tmp_path / "half.onnx").read_bytes()
    halve_weights(tmp_path / "half.onnx", parity_inputs(x, (4,), False, 0))
    assert (tmp_path / "half.onnx").read_bytes() == before
    with pytest.raises(ConfigError, match="weights must be one of float32, float16"):
        export_onnx(tmp_path / "ck", tmp_path / "x.onnx", weights="int8")


def test_float16_parity_scales_with_the_output_where_it_is_large():
    """Rounding weights to float16 moves an output in proportion to its size: a difference of
    0.05 on Q-values near 120 (a trained Pong network on random frames) is within
    HALF_RELATIVE of them; the same on values near 2 is not, and the float32 export's own
    parity stays absolute."""
    from uaq_monitor.errors import ArtifactError
    from uaq_monitor.train.export import HALF_RELATIVE, HALF_TOLERANCE, check_parity

    big, small = np.full((3, 6), 120.0, np.float32), np.full((3, 6), 2.0, np.float32)
    assert check_parity(["q_values"], [big + 0.05], [big], HALF_TOLERANCE, "x",
                        HALF_RELATIVE) == {"q_values": pytest.approx(0.05, abs=1e-5)}  # fmt: skip
    with pytest.raises(ArtifactError, match=r"q_values differs by 0\.05 > 0\.022 on x input"):
        check_parity(["q_values"], [small + 0.05], [small], HALF_TOLERANCE, "x", HALF_RELATIVE)
    with pytest.raises(ArtifactError, match="differs by"):
        check_parity(["q_values"], [big + 0.05], [big], HALF_TOLERANCE, "x")


def test_float32_parity_allows_rounding_in_proportion_to_large_outputs():
    """Q-values of a few hundred (a LunarLander DQN on random inputs) differ between torch
    and onnxruntime by a few 1e-4 from float32 rounding alone: within PARITY_RELATIVE of them;
    the same difference on values near 1 is a real one, and so is 1% of a large value."""
    from uaq_monitor.errors import ArtifactError
    from uaq_monitor.train.export import PARITY_RELATIVE, PARITY_TOLERANCE, check_parity

    big, small = np.full((2, 4), 400.0, np.float32), np.full((2, 4), 1.0, np.float32)
    check_parity(["q_values"], [big + 4e-4], [big], PARITY_TOLERANCE, "random",
                 PARITY_RELATIVE)  # fmt: skip
    with pytest.raises(ArtifactError, match="differs by"):
        check_parity(["q_values"], [small + 4e-4], [small], PARITY_TOLERANCE, "random",
                     PARITY_RELATIVE)  # fmt: skip
    with pytest.raises(ArtifactError, match="differs by"):
        check_parity(["q_values"], [big * 1.01], [big], PARITY_TOLERANCE, "random",
                     PARITY_RELATIVE)  # fmt: skip

"""The Atari pipeline: SB3-style preprocessing, cross-game OOD sets, the CNN through training,
resume, export, the Guard, the wrapper and the service on frame stacks."""

import numpy as np
import pytest

pytest.importorskip("ale_py")
pytest.importorskip("cv2")

from uaq_monitor.envs import make_env  # noqa: E402
from uaq_monitor.envs.atari import (  # noqa: E402
    FRAME_SKIP,
    NOOP_MAX,
    needs_fire,
    random_policy_states,
)

PONG = "PongNoFrameskip-v4"
BREAKOUT = "BreakoutNoFrameskip-v4"
TINY = dict(
    total_steps=400,
    learning_starts=100,
    buffer_size=500,
    target_update_interval=100,
    eval_episodes=1,
    log_interval=100,
)


def _frame(env) -> int:
    return env.unwrapped.ale.getEpisodeFrameNumber()


@pytest.mark.parametrize("training", [True, False])
def test_preprocessing_shapes_frame_skip_and_noop_reset(training):
    env = make_env(PONG, training=training)
    assert env.observation_space.shape == (4, 84, 84)
    assert env.observation_space.dtype == np.uint8
    starts = set()
    for seed in range(6):
        obs, _ = env.reset(seed=seed)
        assert obs.shape == (4, 84, 84) and obs.dtype == np.uint8
        # SB3's VecFrameStack pads with zeros: only the newest frame is set after reset
        assert not obs[:3].any() and obs[3].any()
        # no-ops in [1, 30], then FIRE and action 2 (Pong's action 1 is FIRE)
        noops = _frame(env) - 2 * FRAME_SKIP
        assert 1 <= noops <= NOOP_MAX
        starts.add(noops)
        before = _frame(env)
        obs2, *_ = env.step(0)
        assert _frame(env) - before == FRAME_SKIP
        assert np.array_equal(obs2[:3], obs[1:])  # the stack shifts by one frame
    assert len(starts) > 1  # the no-op count is random
    assert needs_fire(env)


def test_training_env_ends_episodes_on_a_lost_life_and_clips_rewards():
    rng = np.random.default_rng(0)
    train_env, eval_env = make_env(BREAKOUT, training=True), make_env(BREAKOUT)
    train_env.reset(seed=0)
    lives0 = train_env.unwrapped.ale.lives()
    rewards = []
    for _ in range(3000):
        _, r, terminated, truncated, _ = train_env.step(int(rng.integers(4)))
        rewards.append(r)
        if terminated or truncated:
            break
    assert terminated and 0 < train_env.unwrapped.ale.lives() < lives0  # a life, not the game
    train_env.reset()
    assert train_env.unwrapped.ale.lives() < lives0  # the reset continued the same game
    assert set(rewards) <= {-1.0, 0.0, 1.0}
    # the evaluation env plays whole games with the raw score
    eval_env.reset(seed=0)
    steps = 0
    while True:
        _, _, terminated, truncated, _ = eval_env.step(int(rng.integers(4)))
        steps += 1
        if terminated or truncated:
            break
    assert terminated and eval_env.unwrapped.ale.lives() == 0 and steps > 100
    names = {type(w).__name__ for w in _wrappers(eval_env)}
    assert "TransformReward" not in names and "EpisodicLife" not in names


def _wrappers(env):
    while hasattr(env, "env"):
        yield env
        env = env.env


def test_ood_sets_are_deterministic():
    a = random_policy_states(BREAKOUT, 40, seed=5)
    b = random_policy_states(BREAKOUT, 40, seed=5)
    c = random_policy_states(BREAKOUT, 40, seed=6)
    assert a.shape == (40, 4, 84, 84) and a.dtype == np.uint8
    assert np.array_equal(a, b) and not np.array_equal(a, c)


@pytest.fixture(scope="module")
def pong_run(tmp_path_factory):
    from uaq_monitor.train import train
    from uaq_monitor.train.config import preset

    d = tmp_path_factory.mktemp("pong")
    result = train(preset("energy-dqn", PONG, seed=1, **TINY), d / "ck")
    return d, result


def test_a_few_hundred_steps_on_pong_through_the_cnn(pong_run):
    _, result = pong_run
    assert result.n_updates == (400 - 100) // 4
    assert result.evaluation.states.shape[1:] == (4, 84, 84)
    assert np.isfinite(result.log[-1]["reg_loss"]) and result.log[-1]["reg_loss"] > 0
    assert np.isfinite(result.scores(result.evaluation.states[:10])).all()


def test_a_run_cut_off_resumes_from_its_last_state(tmp_path, monkeypatch):
    import json

    from uaq_monitor.train import trainer
    from uaq_monitor.train.config import preset

    config = preset("energy-dqn", PONG, seed=2, checkpoint_every=200, **TINY)
    real = trainer.make_env

    class Cut(Exception):
        pass

    def cut_after_300(env_id, **kw):
        env, n = real(env_id, **kw), [0]
        step = env.step

        def counted(action):
            n[0] += 1
            if n[0] > 300:
                raise Cut
            return step(action)

        env.step = counted
        return env

    monkeypatch.setattr(trainer, "make_env", cut_after_300)
    with pytest.raises(Cut):
        trainer.train(config, tmp_path)
    assert (tmp_path / "resume" / "state.json").is_file()
    monkeypatch.setattr(trainer, "make_env", real)
    with pytest.raises(Exception, match="different config"):
        trainer.train(preset("dqn", PONG, seed=2, **TINY), tmp_path, resume=True)
    # a state written before the config had the selection fields resumes (their defaults
    # are the old behaviour)
    meta_file = tmp_path / "resume" / "state.json"
    meta = json.loads(meta_file.read_text())
    for key in ("select_every", "select_episodes"):
        del meta["config"][key]
    meta_file.write_text(json.dumps(meta))
    result = trainer.train(config, tmp_path, resume=True)
    # the updates of steps 101..200 were restored, those of 201..400 were run again
    assert result.n_updates == (400 - 100) // 4
    lines = (tmp_path / "metrics.jsonl").read_text().splitlines()
    steps = [json.loads(line)["step"] for line in lines]
    assert steps == [100, 200, 300, 400]  # the rows after the cut are not duplicated
    assert not (tmp_path / "resume").exists()  # the final checkpoint replaces the state


@pytest.fixture(scope="module")
def pong_onnx(pong_run):
    from uaq_monitor.train.export import export_onnx

    d, _ = pong_run
    export_onnx(d / "ck", d / "pong.onnx")
    return d / "pong.onnx"


def test_export_parity_on_frames(pong_run, pong_onnx):
    import onnxruntime as ort
    import torch

    from uaq_monitor.artifact import load_artifact

    _, result = pong_run
    art = load_artifact(pong_onnx)
    # frames enter the graph as numbers 0..255 (float32); the graph divides by 255
    assert art.obs_shape == (4, 84, 84)
    assert art.metadata["observation"]["stored_dtype"] == "uint8"
    frames = result.evaluation.states[:64]
    sess = ort.InferenceSession(str(pong_onnx))
    q, e, a = sess.run(["q_values", "energy", "action"], {"obs": frames.astype(np.float32)})
    with torch.no_grad():
        want = result.q_net.q_values(torch.from_numpy(frames)).numpy()
    assert np.abs(q - want).max() <= 1e-4
    assert np.array_equal(a, want.argmax(1))
    assert np.abs(e - np.log(np.exp(want.astype(np.float64)).sum(1))).max() <= 1e-4


def test_guard_wrapper_and_service_on_frame_stacks(pong_run, pong_onnx):
    from uaq_monitor import Guard
    from uaq_monitor.wrappers import GuardedEnv

    _, result = pong_run
    frames = result.evaluation.states
    energies = result.scores(frames)
    threshold = float(np.quantile(energies, 0.05))
    guard = Guard.load(pong_onnx, threshold=threshold, fallback_action=0)
    d = guard.decide(frames[0])
    assert d.energy == pytest.approx(energies[0], rel=1e-5, abs=1e-5)
    batch = guard.decide_batch(frames[:32])
    assert np.allclose(batch.energy, energies[:32], rtol=1e-5, atol=1e-5)
    noise = np.random.default_rng(0).integers(0, 256, (4, 84, 84), dtype=np.uint8)
    assert guard.decide(noise).energy != pytest.approx(d.energy)

    env = GuardedEnv(make_env(PONG), guard, on_ood="fallback")
    obs, _ = env.reset(seed=0)
    for _ in range(20):
        want = guard.decide(obs)
        obs, _, terminated, truncated, info = env.step(want.requested_action)
        # info describes the decision on the state the action was chosen for
        assert info["uaq"]["energy"] == pytest.approx(want.energy, abs=1e-9)
        assert info["uaq"]["executed_action"] == want.action
        if terminated or truncated:
            break
    env.close()

    pytest.importorskip("fastapi")
    from fastapi.testclient import TestClient

    from uaq_monitor.serve import Settings, create_app

    settings = Settings(model=str(pong_onnx), threshold=threshold, fallback_action=0,
                        on_ood="fallback")  # fmt: skip
    with TestClient(create_app(settings)) as c:
        r = c.post("/v1/act", json={"observation": frames[0].tolist()})
        assert r.status_code == 200, r.text
        (dec,) = r.json()["decisions"]
        assert dec["energy"] == pytest.approx(d.energy, rel=1e-5, abs=1e-5)
        name = c.get("/v1/models").json()["model"]["name"]
        meta = c.get(f"/v2/models/{name}").json()
        assert meta["inputs"][0] == {"name": "obs", "datatype": "FP32", "shape": [-1, 4, 84, 84]}
        req = {"inputs": [{"name": "obs", "shape": [1, 4, 84, 84], "datatype": "FP32",
                           "data": frames[0].ravel().tolist()}]}  # fmt: skip
        r = c.post(f"/v2/models/{name}/infer", json=req)
        assert r.status_code == 200, r.text
        out = {t["name"]: t for t in r.json()["outputs"]}
        assert out["energy"]["data"][0] == pytest.approx(d.energy, rel=1e-5, abs=1e-5)
        assert out["action"]["data"] == [d.action]


def test_ray_fan_out_gives_the_in_process_numbers(tmp_path):
    pytest.importorskip("ray")
    from uaq_monitor.evaluation import atari as bench

    kwargs = dict(steps=300, learning_starts=100, checkpoint_every=0, eval_episodes=1, n_id=200,
                  n_ood=50, games=["Pong", "Breakout"])  # fmt: skip
    here = bench.run_one("Pong", "energy-dqn", 0, cache=str(tmp_path / "a"), **kwargs)
    (there,) = bench.run_on_ray("local", [("Pong", "energy-dqn", 0)],
                                {**kwargs, "cache": str(tmp_path / "b")}, gpu=False)  # fmt: skip
    assert there["pairs"] == here["pairs"] and there["returns"] == here["returns"]
    assert set(here["pairs"]) == {"Breakout"}
    # a finished run is reused, not trained again
    assert bench.run_one("Pong", "energy-dqn", 0, cache=str(tmp_path / "a"), **kwargs) == here


def test_an_ablation_fine_tune_starts_from_a_run_and_keeps_its_own_folder(tmp_path):
    import json

    from safetensors.torch import load_file

    from uaq_monitor.evaluation import atari as bench

    kwargs = dict(steps=300, learning_starts=100, checkpoint_every=0, eval_episodes=1, n_id=200,
                  n_ood=50, games=["Pong", "Breakout"], cache=str(tmp_path))  # fmt: skip
    base = bench.run_one("Pong", "dqn", 0, **kwargs)
    base_dir = bench.run_dir("Pong", "dqn", 0, 300, 100, tmp_path)
    init = str(base_dir / "weights.safetensors")
    over = {"init_weights": init, "noise_location": "lower-right", "noise_alpha": 0.5}
    row = bench.run_one("Pong", "energy-dqn", 0, overrides=over, tag="ft-lr", **kwargs)
    run = bench.run_dir("Pong", "energy-dqn", 0, 300, 100, tmp_path, tag="ft-lr")
    assert run.name.endswith("-ft-lr") and row["tag"] == "ft-lr" and row["overrides"] == over
    config = json.loads((run / "config.json").read_text())["config"]
    assert {k: config[k] for k in over} == over
    # the starting run is reused as it was, and the fine-tune moved away from its weights
    assert bench.run_one("Pong", "dqn", 0, **kwargs) == base
    start, end = load_file(init), load_file(str(run / "weights.safetensors"))
    assert start.keys() == end.keys() and any((start[k] != end[k]).any() for k in start)


def test_frame_stacks_get_the_model_free_change_score(pong_run, pong_onnx):
    """Without a dynamics model, a stream of frames scores how far its observation moved:
    log1p of the mean squared one-step difference (lag 1 only), the same from one stream
    and from B at once; 0 for a frozen stack, lower for a darker picture, missing on the
    first step."""
    from uaq_monitor import Guard
    from uaq_monitor.runtime.stream import GuardStream, GuardStreams

    _, result = pong_run
    frames = result.evaluation.states[:6]
    guard = Guard.load(pong_onnx, threshold=0.0, fallback_action=0)
    one = GuardStream(guard, on_alarm="report")
    got = [one.step(f).change for f in frames]
    assert got[0] is None  # the first step has no transition
    d = frames[1:].astype(np.float64) - frames[:-1]
    want = np.log1p((d.reshape(len(d), -1) ** 2).mean(axis=1))
    assert [c[1] for c in got[1:]] == [None] * 5
    assert np.allclose([c[0] for c in got[1:]], want)
    many = GuardStreams(guard, 2, on_alarm="report")
    for t in range(3):
        rec = many.step(np.stack([frames[t], frames[0]]))
    assert rec.change[0][0] == pytest.approx(want[1]) and rec.change[1][0] == 0.0
    assert np.isnan(rec.change[:, 1]).all()
    dark = GuardStream(guard, on_alarm="report")
    dark.step(frames[0] // 2)
    assert dark.step(frames[1] // 2).change[0] < got[1][0]


def test_calibrate_on_atari_rollouts_fits_the_inverse_dynamics_model(pong_run, pong_onnx,
                                                                     tmp_path):  # fmt: skip
    """On frames `uaq calibrate` fits the inverse-dynamics model beside the calibration; the
    alarm watches its transition score, the energy and the frames' change score, and a
    stream of frames gives the model's score of each transition (one stream and B at once
    alike) with the change score beside it."""
    from typer.testing import CliRunner

    from uaq_monitor import Guard
    from uaq_monitor.cli import app
    from uaq_monitor.runtime.stream import GuardStream, GuardStreams

    out = tmp_path / "new-folder" / "calibration.json"  # the folder is created
    r = CliRunner().invoke(app, ["calibrate", "--check-episodes", "2",
                                 str(pong_onnx), "--env", PONG, "--episodes", "2",
                                 "--alarm-episodes", "2", "--fit-transitions", "300",
                                 "-o", str(out)])  # fmt: skip
    assert r.exit_code == 0, r.output
    assert "calibration.dynamics.onnx (inverse dynamics (held-out log p" in r.output
    guard = Guard.load(pong_onnx, out, fallback_action=0)
    assert guard.transition.metadata["kind"] == "inverse"
    parts = set(guard.new_alarm().part_names)
    assert {"energy", "change1", "transition"} <= parts
    assert "change2" not in parts and "observer" not in parts  # no lag 2, no observer
    _, result = pong_run
    frames = result.evaluation.states[:5]
    actions = [guard.decide(f).requested_action for f in frames]
    one = GuardStream(guard, on_alarm="report")
    got = [one.step(f) for f in frames]
    assert got[0].transition_score is None and got[0].change is None
    want = guard.transition.score_batch(frames[:-1].reshape(4, -1).astype(np.float32),
                                        actions[:-1], frames[1:].reshape(4, -1))  # fmt: skip
    assert np.allclose([g.transition_score for g in got[1:]], want, atol=1e-5)
    assert all(g.change[0] is not None and g.whiteness is None for g in got[1:])
    many = GuardStreams(guard, 2, on_alarm="report")
    for t in range(3):
        rec = many.step(np.stack([frames[t], frames[t]]))
    assert np.allclose(rec.transition_score, want[1], atol=1e-5)
    assert np.allclose(rec.change[:, 0], got[2].change[0])

    # a stateless client of /v1/act sends the previous frame stack and the action executed
    pytest.importorskip("fastapi")
    from fastapi.testclient import TestClient

    from uaq_monitor.serve import Settings, create_app

    settings = Settings(model=str(pong_onnx), calibration=out, fallback_action=0)
    with TestClient(create_app(settings)) as c:
        body = {
            "observation": frames[1].tolist(),
            "previous": {"observation": frames[0].tolist(), "action": actions[0]},
        }
        r = c.post("/v1/act", json=body)
        assert r.status_code == 200, r.text
        (dec,) = r.json()["decisions"]
        assert dec["transition_score"] == pytest.approx(want[0], abs=1e-5)
        assert dec["change"][0] == pytest.approx(got[1].change[0])
    with pytest.raises(Exception, match="--dynamics ridge is a model of vector observations"):
        from uaq_monitor.artifact import load_artifact
        from uaq_monitor.evaluation.calibrate import calibrate_alarm

        calibrate_alarm(load_artifact(str(pong_onnx)), PONG, episodes=2, seed=0,
                        rate_per_1000=1.0, out=tmp_path / "c.json", calibration=guard.calibration,
                        dynamics="ridge")  # fmt: skip
    frames = random_policy_states(PONG, 3, seed=0)
    assert guard.decide_batch(frames).energy.shape == (3,)


def test_the_bundled_pong_model_flags_other_games_frames():
    from uaq_monitor import Guard

    guard = Guard.load("pong-energy-dqn", fallback_action=0)  # its calibration comes with it
    assert guard.calibration.method == "episode"
    # its alarm watches the inverse-dynamics model shipped beside the calibration
    assert guard.transition.metadata["kind"] == "inverse"
    assert {"energy", "transition", "change1"} <= set(guard.new_alarm().part_names)
    seaquest = random_policy_states("SeaquestNoFrameskip-v4", 100, seed=1)
    assert not guard.decide_batch(seaquest).in_distribution.any()  # the card: FPR 0.0000
    d = guard.decide(seaquest[0])
    assert d.reason == "below_threshold" and d.fallback_used and d.action == 0

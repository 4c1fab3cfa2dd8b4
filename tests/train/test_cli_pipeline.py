import json

import numpy as np
from typer.testing import CliRunner

from uaq_monitor.artifact import bundled_dir
from uaq_monitor.cli import app
from uaq_monitor.runtime.calibration import Calibration

run = CliRunner().invoke


def test_train_export_calibrate_evaluate(tmp_path):
    ck, model, cal = tmp_path / "ck", tmp_path / "m.onnx", tmp_path / "cal.json"
    steps = ["--steps", "1000", "--set", "hidden_sizes=[32,32]", "--set", "eval_episodes=2"]
    r = run(app, ["train", "--env", "CartPole-v1", "--no-progress", "--out", str(ck), *steps])
    assert r.exit_code == 0, r.output
    r = run(app, ["export", str(ck), "-o", str(model)])
    assert r.exit_code == 0 and "score energy" in r.output, r.output

    r = run(app, ["calibrate", "--check-episodes", "2", "--alarm-episodes", "20",
                  str(model), "--env", "CartPole-v1", "--episodes", "8",
                  "--ood-scenario", "cartpole-diagonal", "-o", str(cal)])  # fmt: skip
    assert r.exit_code == 0, r.output
    c = Calibration.load(cal)
    assert c.source["seeds"] == list(range(8)) and c.ood["source"] == "cartpole-diagonal"
    assert c.heldout["n"] > 0 and 0 < c.rank < c.n

    states = tmp_path / "id.npz"
    np.savez(states, states=np.random.default_rng(0).normal(0, 0.05, (300, 4)))
    r = run(
        app,
        [
            "calibrate",
            "--check-episodes",
            "2",
            str(model),
            "--states",
            str(states),
            "-o",
            str(tmp_path / "c2.json"),
        ],
    )
    assert r.exit_code == 0, r.output

    r = run(app, ["evaluate", str(model), "--calibration", str(cal), "--env", "CartPole-v1",
                  "--episodes", "3", "--ood-scenario", "cartpole-diagonal", "--json"])  # fmt: skip
    assert r.exit_code == 0, r.output
    res = json.loads(r.output)
    assert {"fpr95", "auroc", "aupr_in", "tpr_at_threshold", "fpr_at_threshold"} <= set(res)
    assert res["threshold"] == c.threshold and "interval" not in res

    # the same evaluation with bootstrap intervals over its 3 episodes
    r = run(app, ["evaluate", str(model), "--calibration", str(cal), "--env", "CartPole-v1",
                  "--episodes", "3", "--ood-scenario", "cartpole-diagonal", "--intervals",
                  "--resamples", "50"])  # fmt: skip
    assert r.exit_code == 0, r.output
    line = next(x for x in r.output.splitlines() if x.startswith("fpr95"))
    value, lo, hi = (float(v.strip("[],")) for v in line.split()[1:])
    assert value == round(res["fpr95"], 4) and lo <= value <= hi
    r = run(app, ["evaluate", str(model), "--calibration", str(cal), "--id-states", str(states),
                  "--ood-scenario", "cartpole-diagonal", "--intervals"])  # fmt: skip
    assert r.exit_code == 2 and "--intervals needs --env" in r.output


def test_cli_errors_are_messages_not_tracebacks(tmp_path):
    r = run(
        app,
        ["calibrate", "--check-episodes", "2", "chain-energy-dqn", "-o", str(tmp_path / "c.json")],
    )
    assert r.exit_code == 2 and "exactly one of --env" in r.output
    bad = tmp_path / "bad.npy"
    bad.write_bytes(b"not numpy")
    r = run(app, ["calibrate", "--check-episodes", "2", "chain-energy-dqn", "--states", str(bad)])
    assert r.exit_code == 2 and "cannot read states" in r.output
    r = run(
        app,
        ["calibrate", "--check-episodes", "2", str(tmp_path / "nope.onnx"), "--env", "CartPole-v1"],
    )
    assert r.exit_code == 2 and "no model at" in r.output
    # a calibration of one model cannot evaluate another
    other = bundled_dir() / "cartpole-energy-dqn" / "calibration.json"
    r = run(app, ["evaluate", "cartpole-dqn", "--calibration", str(other), "--env", "CartPole-v1",
                  "--ood-scenario", "cartpole-diagonal"])  # fmt: skip
    assert r.exit_code == 2 and "recalibrate" in r.output
    r = run(app, ["export", str(tmp_path / "missing"), "-o", str(tmp_path / "x.onnx")])
    assert r.exit_code == 2 and "not a checkpoint" in r.output

"""A newcomer's journey through the CLI: mistakes end in one `error:` line and exit code 2,
never a traceback; every Box env gets a detection report; the calibration plot."""

import pytest
from typer.testing import CliRunner

from uaq_monitor import __version__
from uaq_monitor.cli import app

FAST = ["--set", "learning_starts=100", "--set", "train_freq=50", "--set", "gradient_steps=2",
        "--set", "hidden_sizes=[16]", "--set", "eval_episodes=2", "--no-progress"]  # fmt: skip


def run(*args):
    return CliRunner().invoke(app, list(args))


def one_line_error(r, needle):
    assert r.exit_code == 2, r.output
    lines = [x for x in r.output.splitlines() if x.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: ") and needle in lines[0], r.output
    assert r.exception is None or isinstance(r.exception, SystemExit)


def test_unknown_env_id(tmp_path):
    one_line_error(run("train", "--env", "NoSuchEnv-v3", "--out", str(tmp_path)), "NoSuchEnv-v3")
    one_line_error(
        run("calibrate", "--check-episodes", "2", "cartpole-energy-dqn", "--env", "Nope-v0"),
        "unknown env id",
    )


def test_unknown_set_field_lists_the_valid_ones(tmp_path):
    r = run("train", "--env", "CartPole-v1", "--set", "learning_rat=0.1", "--out", str(tmp_path))
    one_line_error(r, "unknown config fields ['learning_rat']")
    assert "learning_rate" in r.output


def test_continuous_actions(tmp_path):
    r = run("train", "--env", "MountainCarContinuous-v0", "--steps", "10", "--out", str(tmp_path))
    one_line_error(r, "needs a Discrete one")


def test_missing_gymnasium_extra_names_it(tmp_path):
    try:
        import Box2D  # noqa: F401
    except ImportError:
        r = run("train", "--env", "LunarLander-v3", "--steps", "10", "--out", str(tmp_path))
        one_line_error(r, "pip install 'gymnasium[box2d]'")
    else:
        pytest.skip("Box2D is installed")


def test_calibrate_episodes(tmp_path):
    one_line_error(run("calibrate", "--check-episodes", "2",
                       "cartpole-energy-dqn", "--env", "CartPole-v1",
                       "--episodes", "0"), "--episodes must be at least 1")  # fmt: skip
    # the energy threshold's episodes: the alarm (tests/train/test_shift_alarm.py) left out
    r = run("calibrate", "--no-alarm",
            "cartpole-energy-dqn", "--env", "CartPole-v1", "--episodes", "1",
            "-o", str(tmp_path / "c.json"))  # fmt: skip
    assert r.exit_code == 0 and "correlated" in r.output and "optimistic" in r.output
    r = run("calibrate", "--no-alarm",
            "cartpole-energy-dqn", "--env", "CartPole-v1", "--episodes", "20",
            "-o", str(tmp_path / "c.json"))  # fmt: skip
    assert r.exit_code == 0 and "correlated" not in r.output
    assert "episode-level: TPR >= 0.95 on fresh episodes" in r.output
    assert "sensor-scaled" in r.output and "FPR at threshold" in r.output


def test_version():
    r = run("--version")
    assert r.exit_code == 0 and r.output.strip() == f"uaq-monitor {__version__}"


def test_any_box_env_gets_a_report_and_a_warning_when_not_learned(tmp_path):
    r = run("train", "--env", "Acrobot-v1", "--steps", "300", "--out", str(tmp_path), *FAST)
    assert r.exit_code == 0, r.output
    assert "has not learned" in r.output
    for fault in ("sensor-noise", "sensor-stuck", "sensor-scaled"):
        assert f"OOD detection on {fault}" in r.output


def test_calibrate_plot(tmp_path):
    pytest.importorskip("matplotlib")
    png = tmp_path / "cal.png"
    r = run("calibrate", "--no-alarm",
            "cartpole-energy-dqn", "--env", "CartPole-v1", "--episodes", "10",
            "--ood-scenario", "cartpole-diagonal", "--plot", str(png),
            "-o", str(tmp_path / "c.json"))  # fmt: skip
    assert r.exit_code == 0, r.output
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 10_000
    # it ends with a verdict in words: the threshold's, and no weak-detection advice here
    verdicts = [x for x in r.output.splitlines() if x.startswith("verdict:")]
    assert verdicts and verdicts[0].startswith("verdict: the threshold holds"), r.output
    assert "finetune" not in r.output


def test_the_verdict_says_when_the_tpr_misses_or_the_score_is_inverted_or_weak():
    from types import SimpleNamespace

    from uaq_monitor.evaluation.calibrate import verdict

    def says(tpr, n, auroc):
        cal = SimpleNamespace(heldout={"n": n, "realised_tpr": tpr},
                              ood={"auroc": auroc, "source": "their states"})  # fmt: skip
        return verdict(cal, 0.95)

    noise, inverted = says(0.947, 400, 0.3)
    assert "within sampling noise" in noise and "includes 0.95" in noise
    assert "below 0.5" in inverted and "inverted" in inverted and "uaq finetune" in inverted
    low, weak = says(0.90, 5000, 0.8)
    assert "below 0.95 beyond its 95% interval" in low
    assert "weak (AUROC 0.8000 < 0.9)" in weak
    assert says(0.96, 400, 0.99) == ["verdict: the threshold holds: held-out TPR 0.9600 >= 0.95"]


def test_a_named_ood_set_is_listed_and_refused_on_another_env():
    out = CliRunner().invoke(app, ["calibrate", "--help"], env={"COLUMNS": "200"}).output
    assert "cartpole-diagonal (CartPole-v0, CartPole-v1)" in out and "chain-outside" in out
    r = run("calibrate", "chain-energy-dqn", "--env", "uaq/Chain-v0", "--episodes", "3",
            "--ood-scenario", "cartpole-diagonal")  # fmt: skip
    one_line_error(r, "--ood-scenario cartpole-diagonal is the test OOD set of CartPole-v0, "
                      "CartPole-v1, not of uaq/Chain-v0")  # fmt: skip


def test_the_server_and_the_guard_say_their_ood_default_first():
    """`uaq serve` abstains by default and Guard.load falls back: each says so at once."""
    from uaq_monitor import Guard

    out = CliRunner().invoke(app, ["serve", "--help"], env={"COLUMNS": "200"}).output
    first = next(line for line in out.splitlines() if "Serve the guarded model" in line)
    assert "abstains" in first
    assert "fallback" in Guard.load.__doc__.split(".")[0]


@pytest.mark.parametrize(
    ("value", "needle"),
    [("learning_rate=abc", "learning_rate must be a number, got 'abc'"),
     ("batch_size=1.5", "batch_size must be an integer, got 1.5"),
     ("hidden_sizes=64,64", "hidden_sizes must be a JSON list of integers"),
     ("double_dqn=maybe", "double_dqn must be true or false, got 'maybe'")],
)  # fmt: skip
def test_set_values_are_checked_against_the_fields_types(tmp_path, value, needle):
    one_line_error(run("train", "--env", "CartPole-v1", "--set", value, "--out", str(tmp_path)),
                   needle)  # fmt: skip


def test_a_model_of_another_env_is_refused_naming_both_shapes():
    r = run("calibrate", "cartpole-energy-dqn", "--env", "Acrobot-v1")
    one_line_error(r, "the model cartpole-energy-dqn takes observations of shape [4] and has 2 "
                      "actions; Acrobot-v1 gives [6] and 3 actions")  # fmt: skip

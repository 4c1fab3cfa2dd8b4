"""The ``uaq`` command line. Each subcommand parses into a config and calls one library function."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Any

import typer

from uaq_monitor.envs.ood_states import DEFAULT_TEST_OOD, TEST_OOD_SETS
from uaq_monitor.evaluation.calibrate import FIT_TRANSITIONS, FRAME_FIT_TRANSITIONS

#: The --ood-scenario help: the named sets and the envs they are for.
OOD_SCENARIO_HELP = "named test OOD set: " + "; ".join(
    f"{name} ({', '.join(e for e, n in DEFAULT_TEST_OOD.items() if n == name)})"
    for name in TEST_OOD_SETS
)

app = typer.Typer(
    help="uaq-monitor: energy-based OOD monitoring for deep Q-learning agents.",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    # Markdown: a docstring's wrapped lines join into one paragraph in --help.
    rich_markup_mode="markdown",
)


def _version(value: bool) -> None:
    if value:
        from uaq_monitor import __version__

        typer.echo(f"uaq-monitor {__version__}")
        raise typer.Exit()


@app.callback()
def _root(
    version: Annotated[
        bool,
        typer.Option("--version", callback=_version, is_eager=True, help="print the version"),
    ] = False,
) -> None:
    """uaq-monitor: energy-based OOD monitoring for deep Q-learning agents."""


def _parse_overrides(items: list[str]) -> dict[str, Any]:
    """``key=value`` pairs; values are read as JSON where they parse, else as strings."""
    out: dict[str, Any] = {}
    for item in items:
        key, sep, raw = item.partition("=")
        if not sep or not key:
            raise typer.BadParameter(f"expected key=value, got {item!r}", param_hint="--set")
        try:
            out[key.strip()] = json.loads(raw)
        except json.JSONDecodeError:
            out[key.strip()] = raw
    return out


@app.command()
def train(
    algo: Annotated[
        str, typer.Option(help="dqn | energy-dqn | qrdqn | energy-qrdqn | ensemble")
    ] = "energy-dqn",
    env: Annotated[str, typer.Option(help="gymnasium env id")] = "uaq/Chain-v0",
    steps: Annotated[int | None, typer.Option(help="env steps (default: the env's preset)")] = None,
    seed: Annotated[int, typer.Option(help="seed of torch, numpy and the env")] = 0,
    reg_weight: Annotated[float | None, typer.Option(help="lambda of eq. 7 (0 = off)")] = None,
    e_out: Annotated[float | None, typer.Option(help="energy margin E_out of eq. 7")] = None,
    out: Annotated[Path | None, typer.Option(help="checkpoint directory")] = None,
    set_: Annotated[
        list[str] | None,
        typer.Option("--set", help="any TrainConfig field, e.g. --set double_dqn=true"),
    ] = None,
    progress: Annotated[bool, typer.Option(help="show a progress bar")] = True,
    checkpoint_every: Annotated[
        int, typer.Option(help="save the run's whole state every N env steps (0 = never)")
    ] = 0,
    resume: Annotated[
        bool, typer.Option(help="continue from the state saved in --out, if there is one")
    ] = False,
) -> None:
    """Train an agent (default: energy-regularised DQN on the chain world, seconds), save a
    checkpoint, and report its return and OOD detection on the env's test OOD states (Atari:
    random play of the paper's other four games).

    Example: `uaq train --algo energy-dqn --env CartPole-v1 --steps 100000 --out runs/cp`

    Example: `uaq train --env PongNoFrameskip-v4 --steps 200000 --checkpoint-every 25000
    --resume --out runs/pong` (extra atari; run it again to continue after a stop)
    """
    from uaq_monitor.errors import ConfigError, DependencyNotInstalled, UAQError

    try:
        from uaq_monitor.envs import is_atari
        from uaq_monitor.evaluation.detection import (
            OOD_SEED_OFFSET,
            evaluate_detection,
            not_learned_warning,
            sensor_fault_report,
        )
        from uaq_monitor.train import train as run_training
        from uaq_monitor.train.config import preset, preset_source
    except DependencyNotInstalled as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2) from exc

    overrides = _parse_overrides(set_ or [])
    if checkpoint_every:
        overrides["checkpoint_every"] = checkpoint_every
    for key, value in (("total_steps", steps), ("reg_weight", reg_weight), ("e_out", e_out)):
        if value is not None:
            overrides[key] = value
    try:
        config = preset(algo, env, seed=seed, **overrides)
    except (ConfigError, TypeError) as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2) from exc
    out_dir = out or Path("runs") / f"{algo}-{env.replace('/', '_')}-s{seed}"
    try:  # the env first: the line below is about it
        from uaq_monitor.envs import make_env
        from uaq_monitor.train.trainer import check_spaces

        probe = make_env(env)
        try:
            check_spaces(probe, env)
        finally:
            probe.close()
    except UAQError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2) from exc
    given = sorted(_parse_overrides(set_ or []))
    typer.echo(
        f"hyperparameters: {preset_source(env)}"
        + (f"; yours: {', '.join(given)}" if given else ""),
        err=True,
    )
    try:
        result = run_training(config, out_dir, progress=progress, resume=resume)
    except UAQError as exc:
        raise _fail(exc) from exc
    typer.echo(f"checkpoint: {out_dir}")
    typer.echo(
        f"return over {config.eval_episodes} greedy episodes: "
        f"{result.eval_return:.2f} ± {result.evaluation.std_return:.2f}"
    )
    typer.echo(f"training: {result.steps_per_second:.0f} env steps/s")
    ev = result.evaluation
    warning = not_learned_warning(
        config.env_id, result.q_net.n_actions, ev.mean_return, len(ev.seeds), ev.seeds[0]
    )
    if warning:
        typer.echo(warning, err=True)
    if is_atari(config.env_id):
        from uaq_monitor.envs.atari import game_name
        from uaq_monitor.evaluation.atari import cross_game_report

        rows = cross_game_report(result.scores, ev.states, game_name(config.env_id))
    else:
        try:
            rows = [evaluate_detection(result)]
        except ValueError:
            rows = []  # no test OOD set of the paper for this env: the generic sensor faults
        rows += sensor_fault_report(result.scores, ev.states, seed=OOD_SEED_OFFSET + config.seed)
    _print_detection(rows, len(ev.states))


def _print_detection(rows: list[dict], n_id: int) -> None:
    for row in rows:
        at = row.get("fpr_at_threshold")
        typer.echo(
            f"OOD detection on {row['ood_set']} ({row['n_ood']} states) vs {n_id} ID states: "
            f"FPR95 {row['fpr95']:.4f}  AUROC {row['auroc']:.4f}  AUPR-In {row['aupr_in']:.4f}"
            + ("" if at is None else f"  FPR at threshold {at:.4f}")
        )


def _fail(exc: Exception) -> typer.Exit:
    typer.echo(f"error: {exc}", err=True)
    return typer.Exit(2)


@app.command()
def export(
    checkpoint: Annotated[Path, typer.Argument(help="checkpoint directory from `uaq train`")],
    out: Annotated[Path, typer.Option("-o", "--out", help="ONNX file to write")] = Path(
        "model.onnx"
    ),
    weights: Annotated[
        str,
        typer.Option(
            help="float32 | float16 (the large weights stored as float16, the arithmetic "
            "float32: about half the file; checked against the float32 graph)"
        ),
    ] = "float32",
) -> None:
    """Export a checkpoint to ONNX (q_values, energy and action computed in the graph), after
    checking the graph and its parity with torch.

    Example: `uaq export runs/cp -o model.onnx`
    """
    from uaq_monitor.errors import UAQError

    try:
        from uaq_monitor.train.export import export_onnx

        meta = export_onnx(checkpoint, out, weights=weights)
    except UAQError as exc:
        raise _fail(exc) from exc
    typer.echo(
        f"wrote {out}: {meta['algorithm']} on {meta['env_id']}, score {meta['score_output']}"
    )
    if "weights" in meta:
        errs = meta["weights"]["max_abs_error_vs_float32"]
        typer.echo("float16 weights; largest difference from the float32 graph: "
                   + ", ".join(f"{k} {v:.2g}" for k, v in errs.items()))  # fmt: skip


import_app = typer.Typer(
    help="Bring your own agent: import a trained agent into the ONNX contract."
)
app.add_typer(import_app, name="import")


@import_app.command("sb3")
def import_sb3(
    model: Annotated[Path, typer.Argument(help="Stable-Baselines3 / sb3-contrib .zip")],
    out: Annotated[Path, typer.Option("-o", "--out", help="ONNX file to write")] = Path(
        "model.onnx"
    ),
    env: Annotated[
        str | None, typer.Option(help="gymnasium env id: exact bounds and parity states")
    ] = None,
    seed: Annotated[int, typer.Option(help="first seed of the parity episodes")] = 0,
) -> None:
    """Import a Stable-Baselines3 DQN, QR-DQN, A2C or PPO zip (MlpPolicy or CnnPolicy) without
    unpickling it, check parity with SB3's own policy, and write an ONNX model that
    `uaq calibrate` and `Guard.load` take.

    Example: `uaq import sb3 dqn-cartpole.zip -o model.onnx --env CartPole-v1`
    """
    from uaq_monitor.errors import UAQError

    try:
        from uaq_monitor.train.sb3 import import_sb3 as run_import

        meta = run_import(model, out, env_id=env, seed=seed)
    except UAQError as exc:
        raise _fail(exc) from exc
    parity = meta["source"]["sb3_parity"]
    typer.echo(
        f"wrote {out}: {meta['algorithm']} ({meta['n_actions']} actions, observation "
        f"{meta['observation']['shape']}), scores {', '.join(meta['score_outputs'])} "
        f"(default {meta['score_output']}; higher = in-distribution)"
    )
    if parity is None:
        typer.echo("parity with SB3's own policy: skipped (stable-baselines3 not installed)")
    else:
        actor_critic = "value" in meta["score_outputs"]
        words = {"per_action": "log-probabilities" if actor_critic else "Q-values",
                 "value": "V(s)", "neg_entropy": "negative entropy"}  # fmt: skip
        errs = ", ".join(f"{words.get(k, k)} {v:.2g}" for k, v in parity["max_abs_error"].items())
        typer.echo(
            f"parity with SB3's own policy on {parity['n_states']} states: actions identical; "
            f"largest absolute difference: {errs}"
        )
    if "score_note" in meta:
        typer.echo(f"note: {meta['score_note']}")


@app.command()
def finetune(
    model: Annotated[Path, typer.Argument(help="Stable-Baselines3 DQN / QR-DQN .zip")],
    env: Annotated[str, typer.Option(help="gymnasium env id to train in")],
    steps: Annotated[int, typer.Option(help="env steps of finetuning")] = 20_000,
    reg_weight: Annotated[float | None, typer.Option(help="lambda of eq. 7")] = None,
    e_out: Annotated[float | None, typer.Option(help="energy margin E_out of eq. 7")] = None,
    seed: Annotated[int, typer.Option(help="seed of torch, numpy and the env")] = 0,
    out: Annotated[Path, typer.Option("-o", "--out", help="ONNX file to write")] = Path(
        "model.onnx"
    ),
    checkpoint: Annotated[Path | None, typer.Option(help="checkpoint directory")] = None,
    set_: Annotated[
        list[str] | None, typer.Option("--set", help="any TrainConfig field, e.g. --set gamma=0.98")
    ] = None,
    progress: Annotated[bool, typer.Option(help="show a progress bar")] = True,
) -> None:
    """Continue training an imported SB3 DQN / QR-DQN with eq. 7 (the zip's hyperparameters
    where it records them), then export it.

    Example: `uaq finetune dqn-cartpole.zip --env CartPole-v1 --steps 20000 -o model.onnx`
    """
    import tempfile

    from uaq_monitor.errors import UAQError

    overrides = _parse_overrides(set_ or [])
    try:
        from uaq_monitor.artifact import load_artifact
        from uaq_monitor.envs.rollouts import rollout
        from uaq_monitor.evaluation.detection import detection_aurocs
        from uaq_monitor.runtime.scoring import greedy_policy
        from uaq_monitor.train.finetune import finetune_run_dir, finetune_sb3
        from uaq_monitor.train.sb3 import import_sb3

        ckpt = checkpoint or finetune_run_dir(model, seed)
        with tempfile.TemporaryDirectory() as tmp:  # the agent as it came, to compare
            import_sb3(model, Path(tmp) / "before.onnx", env_id=env, check_sb3=False)
            before = load_artifact(Path(tmp) / "before.onnx")
            if progress:
                typer.echo("training with exploration on: the bar's returns are not greedy ones",
                           err=True)  # fmt: skip
            result, meta = finetune_sb3(
                model, env, steps, out, checkpoint=ckpt, seed=seed, reg_weight=reg_weight,
                e_out=e_out, overrides=overrides, progress=progress,
            )  # fmt: skip
            after = load_artifact(out)
            states = rollout(greedy_policy(after), env, 10, 1000).states
            aurocs = [detection_aurocs(a, states, env, seed) for a in (before, after)]
    except UAQError as exc:
        raise _fail(exc) from exc
    cfg = result.config
    typer.echo(
        f"finetuned {cfg.total_steps} steps with lambda {cfg.reg_weight}, E_out {cfg.e_out}: "
        f"return {result.eval_return:.2f} over {cfg.eval_episodes} greedy episodes"
    )
    pairs = ", ".join(f"{k} {aurocs[0][k]:.3f} -> {v:.3f}" for k, v in aurocs[1].items())
    typer.echo("detection (AUROC of the energy, before -> after, on the finetuned agent's "
               f"states of 10 greedy episodes): {pairs}")  # fmt: skip
    typer.echo(f"wrote {out}: {meta['algorithm']} on {meta['env_id']}; checkpoint {ckpt}")


@app.command()
def calibrate(
    model: Annotated[str, typer.Argument(help="ONNX file or bundled model name")],
    out: Annotated[Path, typer.Option("-o", "--out", help="calibration JSON to write")] = Path(
        "calibration.json"
    ),
    env: Annotated[str | None, typer.Option(help="roll out the greedy policy in this env")] = None,
    episodes: Annotated[int, typer.Option(help="episodes to roll out")] = 20,
    seed: Annotated[int, typer.Option(help="first episode seed; also the split seed")] = 0,
    states: Annotated[Path | None, typer.Option(help="recorded ID states, .npy or .npz")] = None,
    tpr: Annotated[float, typer.Option(help="target true-positive rate on ID states")] = 0.95,
    confidence: Annotated[float, typer.Option(help="P(true TPR >= target)")] = 0.95,
    heldout: Annotated[float, typer.Option(help="fraction held out to report the TPR")] = 0.2,
    ood: Annotated[Path | None, typer.Option(help="OOD states (.npy/.npz) to report on")] = None,
    ood_scenario: Annotated[str | None, typer.Option(help=OOD_SCENARIO_HELP)] = None,
    ood_seed: Annotated[int, typer.Option(help="seed of the named OOD set")] = 20_000,
    score: Annotated[
        str | None,
        typer.Option(help="score output to threshold (A2C / PPO: value or neg_entropy)"),
    ] = None,
    plot: Annotated[
        Path | None, typer.Option(help="PNG: score histograms with the threshold")
    ] = None,
    method: Annotated[
        str,
        typer.Option(help="auto | episode (episodes exchangeable) | state (states exchangeable)"),
    ] = "auto",
    alarm: Annotated[
        bool, typer.Option(help="with --env: also calibrate the episode-level shift alarm")
    ] = True,
    alarm_rate: Annotated[
        float, typer.Option(help="the alarm's false alarms per 1,000 nominal steps")
    ] = 0.1,
    alarm_episodes: Annotated[
        int | None,
        typer.Option(
            help="nominal episodes for the alarm (default: as many as --alarm-rate "
            "needs to be resolved, 100 to 3000)"
        ),
    ] = None,
    alarm_confidence: Annotated[
        float | None,
        typer.Option(
            help="P(this calibration's false-alarm rate <= --alarm-rate), as --confidence "
            "for the threshold (default: the rate holds on average over calibrations; a "
            "confidence raises the thresholds and the episodes needed)"
        ),
    ] = None,
    check_episodes: Annotated[
        int,
        typer.Option(
            help="fresh nominal episodes to check the alarm's realised false alarms "
            "on (0: no check)"
        ),
    ] = 100,
    transition_model: Annotated[
        Path | None,
        typer.Option(help="dynamics model ONNX for the alarm (default: fit one, extra train)"),
    ] = None,
    dynamics: Annotated[
        str,
        typer.Option(
            help="the dynamics model to fit: auto (vectors: all three, the more likely "
            "learned one where its held-out likelihood is clearly higher than ridge's, else "
            "ridge; frames: inverse) | ridge | ensemble | hybrid (the ensemble on the ridge "
            "model's residual) | inverse (frames: which action the frames show) | none"
        ),
    ] = "auto",
    fit_transitions: Annotated[
        int | None,
        typer.Option(
            help="transitions the dynamics fit plays for (default: "
            f"{FIT_TRANSITIONS:,} on vectors, {FRAME_FIT_TRANSITIONS:,} on frames)"
        ),
    ] = None,
    on_ood: Annotated[
        str,
        typer.Option(
            help="how the guard will run, for the alarm's rollouts: report (the "
            "default: per-state decisions only reported) | fallback | noop"
        ),
    ] = "report",
    fallback_action: Annotated[
        int | None, typer.Option(help="the deployment's fallback action (with --on-ood fallback)")
    ] = None,
    noop_action: Annotated[
        int | None, typer.Option(help="the deployment's no-op action (with --on-ood noop)")
    ] = None,
) -> None:
    """Calibrate the OOD threshold at a target TPR on in-distribution states; report the OOD
    set given and the generic sensor faults (vector observations).

    Example: `uaq calibrate model.onnx --env CartPole-v1 --episodes 20 -o calibration.json`
    """
    from uaq_monitor.artifact import load_artifact
    from uaq_monitor.errors import UAQError
    from uaq_monitor.evaluation import calibrate as lib

    try:
        artifact = load_artifact(model, score=score)
        id_states, source = _id_states(artifact, lib, env, episodes, seed, states)
        ood_states, label = _ood_states(lib, ood, ood_scenario, ood_seed, artifact, env)
        cal = lib.calibrate_model(
            artifact, id_states, source=source, tpr=tpr, confidence=confidence,
            heldout_fraction=heldout, seed=seed, ood_states=ood_states, ood_label=label,
            method=method,
        )  # fmt: skip
        notes: list[str] = []
        if alarm and env is not None:
            cal.alarm, notes = lib.calibrate_alarm(
                artifact, env, episodes=alarm_episodes, seed=seed, rate_per_1000=alarm_rate,
                out=out, calibration=cal, transition_model=transition_model,
                dynamics=dynamics, fit_transitions=fit_transitions, on_ood=on_ood,
                fallback_action=fallback_action, noop_action=noop_action,
                check_episodes=check_episodes, confidence=alarm_confidence,
            )  # fmt: skip
        cal.save(out)
    except (UAQError, OSError) as exc:
        raise _fail(exc) from exc
    if cal.method == "episode":
        rule = (f"episode-level: TPR >= {tpr} on fresh episodes with confidence {confidence}, "
                f"from {cal.n_episodes} episodes, {cal.n} states")  # fmt: skip
    else:
        rule = (f"rank {cal.rank} of {cal.n} states; TPR >= {tpr} with probability "
                f"{cal.guaranteed_probability:.3f} if states are exchangeable")  # fmt: skip
    typer.echo(
        f"threshold {cal.threshold:.4f} ({rule}); plain {1 - tpr:.2f} quantile "
        f"{cal.empirical_quantile:.4f}"
    )
    for warning in _calibration_warnings(artifact, cal, env):
        typer.echo(warning, err=True)
    for note in notes:
        typer.echo(note)
    if cal.alarm:
        a = cal.alarm
        watches = " + ".join(k for k, v in a["settings"].items() if v)
        held = lib.alarm_rule_text(a.get("confidence"))
        typer.echo(f"shift alarm: CUSUM on {watches}, calibrated on {a['episodes']} nominal "
                   f"episodes for {a['rate_per_1000']} false alarms per 1,000 steps "
                   f"({held}), played as deployed with "
                   f"on_ood={a['deployment']['on_ood']}")  # fmt: skip
        if a.get("check"):
            c = a["check"]
            lo, hi = c["interval_per_1000"]
            verdict = (
                "holds"
                if c["per_1000"] <= c["asked_per_1000"]
                else (
                    "within its interval" if lo <= c["asked_per_1000"] else "ABOVE the asked rate"
                )
            )
            typer.echo(f"shift alarm check on {c['episodes']} fresh nominal episodes "
                       f"({c['steps']} steps): {c['alarmed']} alarmed, {c['per_1000']:.3f} false "
                       f"alarms per 1,000 steps (95% interval {lo:.3f} to {hi:.3f}; asked "
                       f"{c['asked_per_1000']}): {verdict}")  # fmt: skip
            if (low := c.get("low_return")) and c["alarmed"]:
                typer.echo(f"  of the alarmed, {low['alarmed']} in the {low['episodes']} "
                           f"episodes with the lowest return (the lowest {low['share']:.0%}: "
                           "alarms there may be the agent's own failures)")  # fmt: skip
            if verdict == "within its interval" and a.get("confidence") is None:
                typer.echo("note: the rate holds on average over calibrations and one "
                           "calibration's scatters around it; --alarm-confidence 0.95 holds "
                           "it for this calibration with probability 0.95 (higher "
                           "thresholds)")  # fmt: skip
    if cal.heldout:
        typer.echo(f"held-out TPR: {cal.heldout['realised_tpr']:.4f} on {cal.heldout['n']} states")
    if cal.ood:
        o = cal.ood
        typer.echo(
            f"OOD ({o['source']}, {o['n']}): FPR95 {o['fpr95']:.4f}  AUROC {o['auroc']:.4f}  "
            f"FPR at threshold {o['fpr_at_threshold']:.4f}"
        )
    _print_detection(_sensor_faults(artifact, id_states, seed, cal.threshold), len(id_states))
    for line in lib.verdict(cal, tpr):
        typer.echo(line)
    typer.echo(f"wrote {out}")
    if plot is not None:
        from uaq_monitor.runtime.scoring import score_states

        try:
            oods = {label: score_states(artifact, ood_states)} if ood_states is not None else {}
            lib.plot_calibration(score_states(artifact, id_states), cal.threshold, plot, oods,
                                 title=f"{artifact.name}: {artifact.score_output}")  # fmt: skip
        except UAQError as exc:
            raise _fail(exc) from exc
        typer.echo(f"wrote {plot}")


def _calibration_warnings(artifact, cal, env: str | None) -> list[str]:
    from uaq_monitor.evaluation import calibrate as lib
    from uaq_monitor.evaluation.detection import not_learned_warning

    if env is None:
        return []
    src = cal.source
    fallback = None
    if "episode_bound" in src:
        fallback = (
            "warning: these episodes cannot bound the TPR episode by episode; the threshold "
            "assumes exchangeable states (optimistic on fresh episodes)"
        )
    out = [
        fallback,
        lib.few_episodes_warning(src["episodes"]),
        not_learned_warning(
            env, artifact.n_actions, src["mean_return"], src["episodes"], src["seeds"][0]
        ),  # fmt: skip
    ]
    return [w for w in out if w]


def _sensor_faults(artifact, id_states, seed: int, threshold: float | None) -> list[dict]:
    """The generic sensor-fault report of a model on its ID states (vector observations)."""
    from uaq_monitor.evaluation.detection import OOD_SEED_OFFSET, sensor_fault_report
    from uaq_monitor.runtime.scoring import score_states

    def score(states):
        return score_states(artifact, states)

    return sensor_fault_report(score, id_states, OOD_SEED_OFFSET + seed, threshold)


def _id_states(artifact, lib, env, episodes, seed, states):
    from uaq_monitor.errors import CalibrationError

    if (env is None) == (states is None):
        raise CalibrationError("give exactly one of --env (roll out the policy) or --states FILE")
    if states is not None:
        return lib.load_states(states), {"states_file": str(states)}
    return lib.rollout_states(artifact, env, episodes, seed)


def _ood_states(lib, ood, scenario, seed, artifact=None, env: str | None = None):
    from uaq_monitor.envs.ood_states import draw_ood_states
    from uaq_monitor.errors import CalibrationError

    if ood is not None and scenario is not None:
        raise CalibrationError("give at most one of --ood FILE or --ood-scenario NAME")
    if ood is not None:
        return lib.load_states(ood), str(ood)
    if scenario is None:
        return None, ""
    try:
        states = draw_ood_states(scenario, 10_000, seed)
    except ValueError as exc:
        raise CalibrationError(str(exc)) from exc
    target = env or (artifact.metadata.get("env_id") if artifact is not None else None)
    meant = [e for e, name in DEFAULT_TEST_OOD.items() if name == scenario]
    if target is not None and meant and target not in meant:
        raise CalibrationError(f"--ood-scenario {scenario} is the test OOD set of "
                               f"{', '.join(meant)}, not of {target}; give --ood FILE with "
                               "OOD states of this env")  # fmt: skip
    if artifact is not None and states.shape[1:] != tuple(artifact.obs_shape):
        raise CalibrationError(f"--ood-scenario {scenario} has states of shape "
                               f"{list(states.shape[1:])}; {artifact.name} takes "
                               f"{list(artifact.obs_shape)}")  # fmt: skip
    return states, scenario


@app.command()
def evaluate(
    model: Annotated[str, typer.Argument(help="ONNX file or bundled model name")],
    calibration: Annotated[Path, typer.Option(help="calibration JSON of this model")],
    id_states: Annotated[Path | None, typer.Option(help="ID states, .npy or .npz")] = None,
    env: Annotated[str | None, typer.Option(help="roll out the greedy policy in this env")] = None,
    episodes: Annotated[int, typer.Option(help="episodes to roll out")] = 10,
    seed: Annotated[int, typer.Option(help="first episode seed")] = 1000,
    ood_states: Annotated[Path | None, typer.Option(help="OOD states, .npy or .npz")] = None,
    ood_scenario: Annotated[str | None, typer.Option(help=OOD_SCENARIO_HELP)] = None,
    ood_seed: Annotated[int, typer.Option(help="seed of the named OOD set")] = 20_000,
    intervals: Annotated[
        bool,
        typer.Option(help="95% bootstrap intervals over the rolled-out episodes (with --env)"),
    ] = False,
    resamples: Annotated[int, typer.Option(help="bootstrap resamples of --intervals")] = 1000,
    as_json: Annotated[bool, typer.Option("--json", help="print JSON")] = False,
) -> None:
    """FPR95, AUROC, AUPR, and the TPR / FPR at the calibrated threshold, on a named or given
    OOD set and on the generic sensor faults (vector observations). With --intervals, FPR95,
    AUROC and the TPR / FPR at the threshold get 95% bootstrap intervals: whole episodes
    resampled (--resamples times; seconds to a minute).

    Example: `uaq evaluate model.onnx --calibration calibration.json --env CartPole-v1
    --ood-scenario cartpole-diagonal`
    """
    from uaq_monitor.artifact import load_artifact
    from uaq_monitor.errors import CalibrationError, UAQError
    from uaq_monitor.evaluation import calibrate as lib
    from uaq_monitor.runtime.calibration import Calibration

    try:
        cal = Calibration.load(calibration)
        artifact = load_artifact(model, score=cal.score_output)
        cal.check_model(artifact.sha256, artifact.name)  # in every mode, before any work
        ids, source = _id_states(artifact, lib, env, episodes, seed, id_states)
        oods, _ = _ood_states(lib, ood_states, ood_scenario, ood_seed, artifact, env)
        faults = _sensor_faults(artifact, ids, seed, cal.threshold)
        if oods is None and not faults:
            raise CalibrationError("give --ood-states FILE or --ood-scenario NAME")
        if intervals and (oods is None or env is None):
            raise CalibrationError("--intervals needs --env (episodes) and an OOD set")
        if resamples < 1:
            raise CalibrationError(f"--resamples must be at least 1, got {resamples}")
        lengths = source["lengths"] if intervals else None
        res = (lib.evaluate_model(artifact, cal, ids, oods, episode_lengths=lengths,
                                  reps=resamples) if oods is not None else {})  # fmt: skip
        res["sensor_faults"] = faults
    except UAQError as exc:
        raise _fail(exc) from exc
    if as_json:
        typer.echo(json.dumps(res, indent=2))
        return
    if oods is not None:
        keys = ("fpr95", "auroc", "aupr_in", "aupr_out", "tpr_at_threshold", "fpr_at_threshold")
        for key in keys:
            ci = res.get("interval", {}).get(key)
            typer.echo(f"{key:17s} {res[key]:.4f}" + ("" if ci is None else
                       f"  [{ci[0]:.4f}, {ci[1]:.4f}]"))  # fmt: skip
        typer.echo(
            f"{'threshold':17s} {res['threshold']:.4f}  (n_id {res['n_id']}, n_ood {res['n_ood']})"
        )
    _print_detection(faults, len(ids))


@app.command()
def demo(
    model: Annotated[str, typer.Option(help="CartPole model: file or bundled name")] = (
        "cartpole-energy-dqn"
    ),
    episodes: Annotated[int, typer.Option(help="episodes per scenario")] = 10,
    onset: Annotated[int, typer.Option(help="step at which the shift starts")] = 100,
    seed: Annotated[int, typer.Option(help="first episode seed")] = 0,
    png: Annotated[Path, typer.Option(help="energy-over-time plot")] = Path("uaq-demo.png"),
    progress: Annotated[bool, typer.Option(help="show a progress bar")] = True,
    calibration: Annotated[
        Path | None, typer.Option(help="calibration JSON (a bundled model brings its own)")
    ] = None,
) -> None:
    """The bundled CartPole agent under the Guard, with shifts injected partway through
    episodes: detection rate, delay, false alarms and return, per scenario.

    Example: `uaq demo --episodes 10 --png uaq-demo.png`
    """
    from uaq_monitor.errors import DependencyNotInstalled, UAQError

    try:
        from uaq_monitor.evaluation.demo import run_demo

        _, table = run_demo(model, episodes=episodes, onset=onset, seed=seed, out_png=png,
                            progress=progress, calibration=calibration)  # fmt: skip
    except (UAQError, ValueError) as exc:
        raise _fail(exc) from exc
    except ImportError as exc:
        raise _fail(DependencyNotInstalled(exc.name or "gymnasium", "train")) from exc
    typer.echo(table)
    typer.echo(f"wrote {png}")


@app.command()
def serve(
    model: Annotated[str | None, typer.Option(help="ONNX file or bundled model name")] = None,
    calibration: Annotated[Path | None, typer.Option(help="calibration JSON")] = None,
    host: Annotated[str | None, typer.Option(help="bind address")] = None,
    port: Annotated[int | None, typer.Option(help="port")] = None,
    workers: Annotated[int | None, typer.Option(help="worker processes")] = None,
    on_ood: Annotated[
        str | None,
        typer.Option(
            help="abstain (the default: the server knows no safe action) | fallback "
            "| report (shadow mode: the policy's action, everything reported)"
        ),
    ] = None,
    on_alarm: Annotated[
        str | None,
        typer.Option(
            help="once a stream's shift alarm fired: report (default) | fallback | abstain"
        ),
    ] = None,
    fallback_action: Annotated[int | None, typer.Option(help="action on OOD states")] = None,
    access_log: Annotated[
        bool | None, typer.Option("--access-log/--no-access-log", help="one line per request")
    ] = None,
) -> None:
    """Serve the guarded model over HTTP; on an OOD state it abstains (action null) unless
    --on-ood fallback with a --fallback-action, or --on-ood report (shadow mode).

    Default model: the bundled cartpole-energy-dqn. Settings come from UAQ_* environment
    variables; flags override them.

    Example: `uaq serve --model model.onnx --calibration calibration.json --port 8000`
    """
    from uaq_monitor.errors import DependencyNotInstalled, UAQError

    try:
        from pydantic import ValidationError

        from uaq_monitor.serve.run import run_server
        from uaq_monitor.serve.settings import Settings
    except (ImportError, DependencyNotInstalled) as exc:
        raise _fail(DependencyNotInstalled("fastapi/uvicorn", "serve")) from exc
    flags = dict(model=model, calibration=calibration, host=host, port=port, workers=workers,
                 on_ood=on_ood, on_alarm=on_alarm, fallback_action=fallback_action,
                 access_log=access_log)  # fmt: skip
    try:
        settings = Settings(**{k: v for k, v in flags.items() if v is not None})
        run_server(settings, announce=lambda line: typer.echo(line, err=True))
    except ValidationError as exc:
        errors = "; ".join(f"{'.'.join(map(str, e['loc']))}: {e['msg']}" for e in exc.errors())
        raise _fail(UAQError(f"invalid setting: {errors}")) from exc
    except (UAQError, OSError) as exc:  # a missing model, a mismatched pair, a busy port
        raise _fail(exc) from exc


def main() -> None:
    app()


def __getattr__(name: str):
    # ``uaq_monitor.cli.click_command``: the click command behind the typer app, built on
    # first use (docs/gen_reference.py writes the CLI reference page from it).
    if name == "click_command":
        return typer.main.get_command(app)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


if __name__ == "__main__":
    main()

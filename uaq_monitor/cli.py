"""The ``uaq`` command line. Each subcommand parses into a config and calls one library function."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Any

import typer

app = typer.Typer(
    help="uaq-monitor: energy-based OOD monitoring for deep Q-learning agents.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)


@app.callback()
def _root() -> None:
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
) -> None:
    """Train an agent (default: energy-regularised DQN on the chain world, seconds), save a
    checkpoint, and report its return and OOD detection on the env's test OOD states."""
    from uaq_monitor.errors import ConfigError, DependencyNotInstalled

    try:
        from uaq_monitor.evaluation.detection import evaluate_detection
        from uaq_monitor.train import train as run_training
        from uaq_monitor.train.config import preset
    except DependencyNotInstalled as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2) from exc

    overrides = _parse_overrides(set_ or [])
    for key, value in (("total_steps", steps), ("reg_weight", reg_weight), ("e_out", e_out)):
        if value is not None:
            overrides[key] = value
    try:
        config = preset(algo, env, seed=seed, **overrides)
    except (ConfigError, TypeError) as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2) from exc
    out_dir = out or Path("runs") / f"{algo}-{env.replace('/', '_')}-s{seed}"
    result = run_training(config, out_dir, progress=progress)
    typer.echo(f"checkpoint: {out_dir}")
    typer.echo(
        f"return over {config.eval_episodes} greedy episodes: "
        f"{result.eval_return:.2f} ± {result.evaluation.std_return:.2f}"
    )
    typer.echo(f"training: {result.steps_per_second:.0f} env steps/s")
    try:
        row = evaluate_detection(result)
    except ValueError:
        return  # no test OOD set known for this env
    typer.echo(
        f"OOD detection on {row['ood_set']} ({row['n_ood']} states) vs {row['n_id']} ID states: "
        f"FPR95 {row['fpr95']:.4f}  AUROC {row['auroc']:.4f}  AUPR-In {row['aupr_in']:.4f}"
    )


def main() -> None:
    app()


if __name__ == "__main__":
    main()

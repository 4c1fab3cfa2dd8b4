"""Rebuild the bundled models in models/ from named seeds.

    python scripts/build_models.py            # all of them
    python scripts/build_models.py --only chain-energy-dqn
    python scripts/build_models.py --only pong-energy-dqn   # extra atari; about an hour on CPU
    python scripts/build_models.py --calibrate-only  # keep models/NAME/model.onnx, recalibrate

For each model: train (checkpoint under runs/bundled/NAME), export to models/NAME/model.onnx,
calibrate at 95% TPR with 95% confidence on the states of greedy episodes with seeds
0..EPISODES-1 (20% held out to report the realised TPR), evaluate FPR95 / AUROC on the states
of 10 further episodes (seeds 1000..1009) against the paper's test OOD states, calibrate the
shift alarm as the default guard runs (``on_ood='report'``; its dynamics model beside the
calibration), measure the price of guarding and the alarm's false alarms on fresh nominal
episodes (seeds 2000000..), and write calibration.json and card.md. With --calibrate-only the
shipped model.onnx is kept (no checkpoint needed) and everything after the export is redone.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

#: alarm_episodes None: as many nominal episodes as the alarm's rate needs (as `uaq calibrate`).
MODELS = {
    "cartpole-energy-dqn": dict(algo="energy-dqn", env="CartPole-v1", seed=0, steps=100_000,
                                episodes=20, ood="cartpole-diagonal", alarm_episodes=None,
                                price_episodes=300, fallback="cartpole_balance"),
    "cartpole-dqn": dict(algo="dqn", env="CartPole-v1", seed=0, steps=100_000,
                         episodes=20, ood="cartpole-diagonal", alarm_episodes=None,
                         price_episodes=300, fallback="cartpole_balance"),
    "chain-energy-dqn": dict(algo="energy-dqn", env="uaq/Chain-v0", seed=0, steps=10_000,
                             episodes=100, ood="chain-outside", alarm_episodes=100,
                             price_episodes=100, fallback=None),
    # The run of benchmarks/atari.py (its checkpoint in the cache is reused when it is there).
    "pong-energy-dqn": dict(algo="energy-dqn", env="PongNoFrameskip-v4", seed=0,
                            steps=1_000_000, learning_starts=20_000, episodes=10, atari=True,
                            alarm_episodes=None, price_episodes=10, fallback=None,
                            weights="float16"),
}  # fmt: skip
#: The shift alarm's asked false-alarm rate (per 1,000 nominal steps) on every bundled model.
ALARM_RATE = 0.1
#: Fresh nominal episodes of the price of guarding start at this seed.
PRICE_SEED = 2_000_000
#: The largest ONNX file bundled in the package (Pong: float16 weights to stay under it).
MAX_BUNDLED_BYTES = 5 * 1024 * 1024

CARD = """# {name}

{what} on `{env}`, trained by uaq-monitor {version}.

| | |
|---|---|
| algorithm | `{algo}` (lambda = {reg_weight}, E_out = {e_out}) |
| seed | {seed} |
| training steps | {steps:,} |
| evaluation return (10 greedy episodes, seeds 1000000..) | {ret:.1f} ± {ret_std:.1f} |
| threshold (95% TPR, 95% confidence) | {threshold:.4f} ({rule}) |
| held-out TPR | {heldout_tpr:.4f} on {heldout_n} states |
| FPR95 on `{ood}` [95% CI] | {fpr95:.4f} {fpr95_ci} |
| AUROC on `{ood}` [95% CI] | {auroc:.4f} {auroc_ci} |
| TPR at the threshold [95% CI] | {tpr_at:.4f} {tpr_at_ci} |
| FPR at the threshold [95% CI] | {fpr_at:.4f} {fpr_at_ci} |
| model SHA-256 | `{sha}` |
{alarm_rows}

Intervals: this model's, 95% percentile bootstrap over the 10 evaluation episodes (resampled
whole) and the test OOD states. They say how well these numbers are measured, not how another
seed of the same recipe would do.{across}

Rebuild: `python scripts/build_models.py --only {name}`, the library equivalent of

```
uaq train --algo {algo} --env {env} --seed {seed} --steps {steps} --out runs/bundled/{name}
uaq export runs/bundled/{name} -o models/{name}/model.onnx
uaq calibrate models/{name}/model.onnx --env {env} --episodes {episodes} --seed 0 \\
    --ood-scenario {ood} -o models/{name}/calibration.json
uaq evaluate models/{name}/model.onnx --calibration models/{name}/calibration.json \\
    --env {env} --seed 1000 --ood-scenario {ood}
```

Score direction: higher energy = in-distribution. Calibration ID states: greedy episodes with
seeds 0..{last_seed}. Evaluation ID states: 10 greedy episodes with seeds 1000..1009. Test OOD
states: 10,000 of `{ood}` with seed 20000.
"""


def rule(cal, unit: str = "episodes") -> str:
    """How the card's threshold was set."""
    if cal.method == "episode":
        return f"episode-level, {cal.n_episodes} {unit}"
    return f"rank {cal.rank} of {cal.n} calibration states"


def fallback_of(spec: dict):
    """The bundled model's recommended fallback policy (None: none is known to be safe)."""
    if spec.get("fallback") is None:
        return None
    from uaq_monitor.envs import fallbacks

    return getattr(fallbacks, spec["fallback"])


def add_alarm(art, cal, spec: dict, out: Path) -> tuple[str, dict]:
    """Calibrate the shift alarm into ``cal`` (saved to out/calibration.json, its dynamics
    model beside it) as the default guard runs, then measure on fresh nominal episodes the
    price of guarding and the realised false alarms. Returns the card's rows and a summary."""
    from uaq_monitor import Guard
    from uaq_monitor.envs import make_env
    from uaq_monitor.evaluation import calibrate as lib
    from uaq_monitor.evaluation.guard_price import price_of_guarding

    fallback = fallback_of(spec)
    path = out / "calibration.json"
    cal.alarm, notes = lib.calibrate_alarm(
        art, spec["env"], episodes=spec["alarm_episodes"], seed=0, rate_per_1000=ALARM_RATE,
        out=path, calibration=cal, on_ood="report", fallback_policy=fallback,
    )  # fmt: skip
    for note in notes:
        print(note)
    cal.save(path)
    if fallback is None:
        guard = Guard.load(out / "model.onnx", path, on_ood="abstain")
    else:
        guard = Guard.load(out / "model.onnx", path, fallback_policy=fallback)
    seeds = list(range(PRICE_SEED, PRICE_SEED + spec["price_episodes"]))
    price = price_of_guarding(guard, lambda: make_env(spec["env"]), seeds)
    parts = " + ".join(k for k, v in cal.alarm["settings"].items() if v)
    alone, guarded = price["alone"], price["guarded"]
    how = (
        f"default `GuardedEnv`, fallback `{spec['fallback']}` once the alarm fires"
        if fallback is not None
        else "no safe fallback known: the default reports only"
    )
    rows = "\n".join([
        f"| shift alarm | CUSUM on {parts}; {ALARM_RATE} false alarms per 1,000 steps asked; "
        f"calibrated on {cal.alarm['episodes']} nominal episodes as the default guard runs |",
        f"| false alarms on {len(seeds)} fresh nominal episodes (seeds {seeds[0]}..) | "
        f"{alone['false_alarms_per_1000']:.3f} per 1,000 steps alone, "
        f"{guarded['false_alarms_per_1000']:.3f} guarded ({guarded['alarms']} of {len(seeds)} "
        f"episodes, {guarded['steps']:,} steps) |",
        f"| price of guarding ({how}) | return {guarded['mean_return']:.1f} guarded vs "
        f"{alone['mean_return']:.1f} alone ({price['return_ratio']:.1%}) |",
    ])  # fmt: skip
    summary = {k: price[k] for k in ("return_ratio", "on_ood", "on_alarm")}
    keys = ("mean_return", "false_alarms_per_1000", "alarms", "steps")
    summary.update({f"{k}_{m}": price[m][k] for m in ("alone", "guarded") for k in keys})
    return rows, summary


def build(name: str, spec: dict, root: Path, calibrate_only: bool = False) -> dict:
    from uaq_monitor import __version__
    from uaq_monitor.artifact import load_artifact
    from uaq_monitor.envs.ood_states import draw_ood_states
    from uaq_monitor.evaluation import calibrate as lib
    from uaq_monitor.train import train
    from uaq_monitor.train.checkpoint import load_checkpoint
    from uaq_monitor.train.config import TrainConfig, preset
    from uaq_monitor.train.export import export_onnx

    ck = root / "runs" / "bundled" / name
    out = root / "models" / name
    out.mkdir(parents=True, exist_ok=True)
    cfg = preset(spec["algo"], spec["env"], seed=spec["seed"], total_steps=spec["steps"])
    if calibrate_only:
        from uaq_monitor.envs.rollouts import EVAL_SEED_OFFSET, rollout
        from uaq_monitor.runtime.scoring import greedy_policy

        art = load_artifact(out / "model.onnx")
        # the checkpoint's evaluation episodes, played by the exported model
        r = rollout(greedy_policy(art), spec["env"], 10, EVAL_SEED_OFFSET + spec["seed"])
        returns = np.asarray(r.returns, float)
    else:
        # a finished checkpoint of the same config is reused (training is seeded: same weights)
        meta = load_checkpoint(ck)[2] if (ck / "config.json").is_file() else None
        if meta is None or TrainConfig.from_dict(meta["config"]) != cfg:
            train(cfg, ck, progress=True)
            meta = load_checkpoint(ck)[2]
        returns = np.asarray(meta["eval_returns"], float)
        export_onnx(ck, out / "model.onnx")
        art = load_artifact(out / "model.onnx")
    id_states, source = lib.rollout_states(art, spec["env"], spec["episodes"], 0)
    ood = draw_ood_states(spec["ood"], 10_000, 20_000)
    cal = lib.calibrate_model(
        art,
        id_states,
        source=source,
        heldout_fraction=0.2,
        seed=0,
        ood_states=ood,
        ood_label=spec["ood"],
    )
    alarm_rows, alarm_summary = add_alarm(art, cal, spec, out)
    eval_states, eval_source = lib.rollout_states(art, spec["env"], 10, 1000)
    ev = lib.evaluate_model(art, cal, eval_states, ood, episode_lengths=eval_source["lengths"])
    ci = {f"{k}_ci": "[{:.4f}, {:.4f}]".format(*ev["interval"][k]) for k in lib.INTERVAL_KEYS}
    seeds_doc = f"docs/results/table11-{spec['env']}-20seeds.md"
    across = (f"\nThe recipe across 20 seeds, against vanilla DQN, with intervals over seeds:\n"
              f"`{seeds_doc}` (`python benchmarks/table11.py`)."
              if (root / seeds_doc).is_file() else "")  # fmt: skip
    what = "Energy-regularised DQN (ours)" if cfg.reg_weight > 0 else "Vanilla DQN (baseline)"
    (out / "card.md").write_text(CARD.format(
        name=name, what=what, env=spec["env"], version=__version__, algo=spec["algo"],
        reg_weight=cfg.reg_weight, e_out=cfg.e_out, seed=spec["seed"], steps=spec["steps"],
        ret=returns.mean(), ret_std=returns.std(), threshold=cal.threshold, rule=rule(cal),
        heldout_tpr=cal.heldout["realised_tpr"],
        heldout_n=cal.heldout["n"], ood=spec["ood"], fpr95=ev["fpr95"], auroc=ev["auroc"],
        tpr_at=ev["tpr_at_threshold"], fpr_at=ev["fpr_at_threshold"], sha=art.sha256,
        fpr95_ci=ci["fpr95_ci"], auroc_ci=ci["auroc_ci"], tpr_at_ci=ci["tpr_at_threshold_ci"],
        fpr_at_ci=ci["fpr_at_threshold_ci"], across=across,
        episodes=spec["episodes"], last_seed=spec["episodes"] - 1, alarm_rows=alarm_rows,
    ))  # fmt: skip
    summary = {"name": name, "eval_return": float(returns.mean()), **ev, **alarm_summary}
    print(json.dumps(summary, indent=2))
    return summary


ATARI_CARD = """# {name}

Energy-regularised DQN (ours) on `{env}`, trained by uaq-monitor {version} at a reduced
budget: {steps:,} env steps ({frac:.0%} of the paper's 10M), learning_starts {ls:,}
(paper: 100,000), seed {seed}; otherwise the paper's Table 3 Atari settings. Its numbers
below describe an agent at {frac:.0%} of the paper's budget (the paper's agents, at 10M
steps, score about 20).

| | |
|---|---|
| algorithm | `{algo}` (lambda = {reg_weight}, E_out = {e_out}) |
| evaluation return (10 greedy whole games, seeds 1000..1009) | {ret:.1f} ± {ret_std:.1f} |
| threshold (95% TPR, 95% confidence) | {threshold:.4f} ({rule}) |
| held-out TPR | {heldout_tpr:.4f} on {heldout_n} states |
| model SHA-256 | `{sha}` |
| weights | {weights} |
{alarm_rows}

Cross-game OOD detection (the paper's Table 1 protocol): ID states of the 10 evaluation games
(at most 5,000) against 2,000 frame stacks of random play of each other game (seed 424242).

| OOD game | FPR95 | AUROC | FPR at the threshold | paper, 10M steps (FPR95 / AUROC) |
|---|---|---|---|---|
{rows}

Input: float32 `[B, 4, 84, 84]`, the env's uint8 frames as numbers 0..255 (the graph divides
by 255); the preprocessing of `uaq_monitor/envs/atari.py`. Rebuild:
`python scripts/build_models.py --only {name}` (reuses the checkpoint of
`python benchmarks/atari.py` in the cache when it is there). Calibration ID states: greedy
games with seeds 0..{last_seed}.
"""


def weights_cell(meta: dict) -> str:
    """The card's weights row: float32, or float16 with its measured difference."""
    w = meta.get("weights")
    if w is None:
        return "float32"
    errs = ", ".join(f"{k} {v:.2g}" for k, v in w["max_abs_error_vs_float32"].items())
    states = ", ".join(f"{n} {k}" for k, n in w["checked_on"].items())
    same = ", ".join(f"{v:.2%} {k}" for k, v in w.get("same_action", {}).items())
    return (f"float16 (the arithmetic float32; largest difference from the float32 graph: "
            f"{errs}, on {states} states; the same greedy action on {same}: where two "
            "actions' values nearly tie they may swap, and one swap changes a whole game, so "
            "the returns above are this file's own)")  # fmt: skip


def build_atari(name: str, spec: dict, root: Path, calibrate_only: bool = False) -> dict:

    from uaq_monitor import __version__
    from uaq_monitor.artifact import load_artifact
    from uaq_monitor.envs.atari import GAMES, game_name
    from uaq_monitor.envs.rollouts import rollout
    from uaq_monitor.evaluation import atari
    from uaq_monitor.evaluation import calibrate as lib
    from uaq_monitor.runtime.scoring import greedy_policy
    from uaq_monitor.train import train
    from uaq_monitor.train.checkpoint import load_checkpoint
    from uaq_monitor.train.export import export_onnx

    game = game_name(spec["env"])
    budget = dict(steps=spec["steps"], learning_starts=spec["learning_starts"])
    out = root / "models" / name
    out.mkdir(parents=True, exist_ok=True)
    if calibrate_only:
        from types import SimpleNamespace

        meta = load_artifact(out / "model.onnx").metadata
        cfg = SimpleNamespace(reg_weight=meta["reg_weight"], e_out=meta["e_out"])
        if spec.get("weights") == "float16":  # a shipped float32 file: halve it in place
            from uaq_monitor.train.export import halve_weights, parity_inputs

            art = load_artifact(out / "model.onnx")
            probe = rollout(greedy_policy(art), spec["env"], 1, 0).states
            halve_weights(out / "model.onnx", parity_inputs(probe, art.obs_shape, True, 0))
    else:
        ck = atari.run_dir(game, spec["algo"], spec["seed"], **budget)
        if not (ck / "config.json").is_file():
            train(atari.run_config(game, spec["algo"], spec["seed"], **budget), ck,
                  progress=True, resume=True)  # fmt: skip
        cfg, _, _ = load_checkpoint(ck)
        export_onnx(ck, out / "model.onnx", weights=spec.get("weights", "float32"))
    size = (out / "model.onnx").stat().st_size
    if size > MAX_BUNDLED_BYTES:
        raise SystemExit(f"{name}: model.onnx is {size:,} bytes, over {MAX_BUNDLED_BYTES:,}")
    art = load_artifact(out / "model.onnx")
    id_states, source = lib.rollout_states(art, spec["env"], spec["episodes"], 0)
    cal = lib.calibrate_model(art, id_states, source=source, heldout_fraction=0.2, seed=0)
    alarm_rows, alarm_summary = add_alarm(art, cal, spec, out)
    r = rollout(greedy_policy(art), spec["env"], 10, 1000)
    states = atari.id_subsample(r.states, 5000, 0)
    rows, summary = [], {"name": name, "eval_return": r.mean_return, "size_bytes": size}
    for other in GAMES:
        if other == game:
            continue
        ev = lib.evaluate_model(art, cal, states, atari.ood_set(other, 2000))
        paper = atari.paper_pair(game, spec["algo"], other)
        ref = "-" if paper is None else f"{paper[0] / 100:.4f} / {paper[1] / 100:.4f}"
        rows.append(f"| {other} | {ev['fpr95']:.4f} | {ev['auroc']:.4f} | "
                    f"{ev['fpr_at_threshold']:.4f} | {ref} |")  # fmt: skip
        summary[other] = {k: ev[k] for k in ("fpr95", "auroc", "fpr_at_threshold")}
    (out / "card.md").write_text(ATARI_CARD.format(
        name=name, env=spec["env"], version=__version__, steps=spec["steps"],
        frac=spec["steps"] / 10_000_000, ls=spec["learning_starts"], seed=spec["seed"],
        algo=spec["algo"], reg_weight=cfg.reg_weight, e_out=cfg.e_out, ret=r.mean_return,
        ret_std=r.std_return, threshold=cal.threshold, rule=rule(cal, "games"),
        heldout_tpr=cal.heldout["realised_tpr"], heldout_n=cal.heldout["n"], sha=art.sha256,
        rows="\n".join(rows), last_seed=spec["episodes"] - 1, alarm_rows=alarm_rows,
        weights=weights_cell(art.metadata),
    ))  # fmt: skip
    summary.update(alarm_summary)
    print(json.dumps(summary, indent=2))
    return summary


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", nargs="+", choices=sorted(MODELS), default=sorted(MODELS))
    ap.add_argument(
        "--calibrate-only",
        action="store_true",
        help="keep the shipped model.onnx; redo calibration, alarm and card",
    )
    a = ap.parse_args()
    root = Path(__file__).resolve().parents[1]
    for name in a.only:
        build_fn = build_atari if MODELS[name].get("atari") else build
        build_fn(name, MODELS[name], root, calibrate_only=a.calibrate_only)


if __name__ == "__main__":
    main()

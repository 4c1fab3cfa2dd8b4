"""Rebuild the bundled models in models/ from named seeds.

    python scripts/build_models.py            # all of them
    python scripts/build_models.py --only chain-energy-dqn

For each model: train (checkpoint under runs/bundled/NAME), export to models/NAME/model.onnx,
calibrate at 95% TPR with 95% confidence on the states of greedy episodes with seeds
0..EPISODES-1 (20% held out to report the realised TPR), evaluate FPR95 / AUROC on the states
of 10 further episodes (seeds 1000..1009) against the paper's test OOD states, and write
calibration.json and card.md.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

MODELS = {
    "cartpole-energy-dqn": dict(algo="energy-dqn", env="CartPole-v1", seed=0, steps=100_000,
                                episodes=20, ood="cartpole-diagonal"),
    "cartpole-dqn": dict(algo="dqn", env="CartPole-v1", seed=0, steps=100_000,
                         episodes=20, ood="cartpole-diagonal"),
    "chain-energy-dqn": dict(algo="energy-dqn", env="uaq/Chain-v0", seed=0, steps=10_000,
                             episodes=100, ood="chain-outside"),
}  # fmt: skip

CARD = """# {name}

{what} on `{env}`, trained by uaq-monitor {version}.

| | |
|---|---|
| algorithm | `{algo}` (lambda = {reg_weight}, E_out = {e_out}) |
| seed | {seed} |
| training steps | {steps:,} |
| evaluation return (10 greedy episodes, seeds 1000000..) | {ret:.1f} ± {ret_std:.1f} |
| threshold (95% TPR, 95% confidence) | {threshold:.4f} (rank {rank} of {n} calibration states) |
| held-out TPR | {heldout_tpr:.4f} on {heldout_n} states |
| FPR95 / AUROC on `{ood}` | {fpr95:.4f} / {auroc:.4f} |
| TPR / FPR at the threshold | {tpr_at:.4f} / {fpr_at:.4f} |
| model SHA-256 | `{sha}` |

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


def build(name: str, spec: dict, root: Path) -> dict:
    from uaq_monitor import __version__
    from uaq_monitor.artifact import load_artifact
    from uaq_monitor.envs.ood_states import draw_ood_states
    from uaq_monitor.evaluation import calibrate as lib
    from uaq_monitor.train import train
    from uaq_monitor.train.config import preset
    from uaq_monitor.train.export import export_onnx

    ck = root / "runs" / "bundled" / name
    out = root / "models" / name
    out.mkdir(parents=True, exist_ok=True)
    result = train(
        preset(spec["algo"], spec["env"], seed=spec["seed"], total_steps=spec["steps"]),
        ck,
        progress=True,
    )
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
    cal.save(out / "calibration.json")
    eval_states, _ = lib.rollout_states(art, spec["env"], 10, 1000)
    ev = lib.evaluate_model(art, cal, eval_states, ood)
    cfg = result.config
    what = "Energy-regularised DQN (ours)" if cfg.reg_weight > 0 else "Vanilla DQN (baseline)"
    (out / "card.md").write_text(CARD.format(
        name=name, what=what, env=spec["env"], version=__version__, algo=spec["algo"],
        reg_weight=cfg.reg_weight, e_out=cfg.e_out, seed=spec["seed"], steps=spec["steps"],
        ret=result.eval_return, ret_std=result.evaluation.std_return,
        threshold=cal.threshold, rank=cal.rank, n=cal.n, heldout_tpr=cal.heldout["realised_tpr"],
        heldout_n=cal.heldout["n"], ood=spec["ood"], fpr95=ev["fpr95"], auroc=ev["auroc"],
        tpr_at=ev["tpr_at_threshold"], fpr_at=ev["fpr_at_threshold"], sha=art.sha256,
        episodes=spec["episodes"], last_seed=spec["episodes"] - 1,
    ))  # fmt: skip
    summary = {"name": name, "eval_return": result.eval_return, **ev}
    print(json.dumps(summary, indent=2))
    return summary


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", nargs="+", choices=sorted(MODELS), default=sorted(MODELS))
    a = ap.parse_args()
    root = Path(__file__).resolve().parents[1]
    for name in a.only:
        build(name, MODELS[name], root)


if __name__ == "__main__":
    main()

"""Reproduce the paper's Table 11 (CartPole): FPR95 / AUROC / return per method over seeds.

    python benchmarks/table11.py --env CartPole-v0 --seeds 0 1 2 3 4 --jobs 2

Each (method, seed) run trains the paper's configuration for --steps env steps, evaluates 10
greedy episodes (their visited states are the ID states) and scores 10,000 test OOD states
(c ~ U[-5, 5] in all four dimensions, seed 20000 + run seed). Runs are cached as JSON under
--runs-dir, so an interrupted benchmark resumes. Prints a markdown table (mean +- std over
seeds) beside the paper's numbers and writes it to docs/results/.
"""

from __future__ import annotations

import argparse
import json
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

METHODS = ["dqn", "energy-dqn", "qrdqn", "energy-qrdqn", "ensemble"]
LABELS = {
    "dqn": "DQN",
    "energy-dqn": "Ours (DQN)",
    "qrdqn": "QR-DQN",
    "energy-qrdqn": "Ours (QR-DQN)",
    "ensemble": "Ensemble",
}
#: The paper's Table 11 (CartPole-v0): FPR95, AUROC, evaluation return.
PAPER = {
    "dqn": (0.1128, 0.9655, 200),
    "energy-dqn": (0.0312, 0.9801, 200),
    "qrdqn": (0.3141, 0.8912, 200),
    "energy-qrdqn": (0.0708, 0.9691, 200),
    "ensemble": (0.1583, 0.9140, 200),
}


def run_one(args: tuple[str, str, int, int, str]) -> dict:
    algo, env_id, seed, steps, cache = args
    path = Path(cache)
    if path.is_file():
        return json.loads(path.read_text())
    from uaq_monitor.evaluation.detection import evaluate_detection
    from uaq_monitor.train import train
    from uaq_monitor.train.config import preset

    result = train(preset(algo, env_id, seed=seed, total_steps=steps))
    row = evaluate_detection(result)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(row, indent=2))
    print(
        f"  {algo:13s} seed {seed}: FPR95 {row['fpr95']:.4f} AUROC {row['auroc']:.4f} "
        f"return {row['eval_return']:.1f} ({row['steps_per_second']:.0f} steps/s)",
        flush=True,
    )
    return row


def ms(values) -> str:
    a = np.asarray(values, dtype=float)
    return f"{a.mean():.4f} ± {a.std():.4f}"


def table(rows: list[dict], env_id: str, steps: int, seeds: list[int]) -> str:
    lines = [
        f"# Table 11 reproduction: {env_id}, {steps:,} steps, seeds {seeds}",
        "",
        "Produced by `python benchmarks/table11.py --env "
        f"{env_id} --steps {steps} --seeds {' '.join(map(str, seeds))}`.",
        "ID states: states visited by the greedy policy in 10 evaluation episodes (seeds "
        "1000000 + run seed). Test OOD: 10,000 states c ~ U[-5, 5] repeated in all four "
        "dimensions (seed 20000 + run seed). Score: energy logsumexp_a Q(s, a) "
        "(ensemble: -Var_k Q_k(s, a_max)); higher = in-distribution. Mean ± std over seeds.",
        "",
        "| Method | FPR95 ↓ | AUROC ↑ | AUPR-In ↑ | Return "
        "| Paper (CartPole-v0) FPR95 / AUROC / return | steps/s |",
        "|---|---|---|---|---|---|---|",
    ]
    for algo in METHODS:
        sel = [r for r in rows if r["algo"] == algo]
        if not sel:
            continue
        p = PAPER[algo]
        lines.append(
            f"| {LABELS[algo]} | {ms([r['fpr95'] for r in sel])} | "
            f"{ms([r['auroc'] for r in sel])} | {ms([r['aupr_in'] for r in sel])} | "
            f"{np.mean([r['eval_return'] for r in sel]):.1f} ± "
            f"{np.std([r['eval_return'] for r in sel]):.1f} | "
            f"{p[0]:.4f} / {p[1]:.4f} / {p[2]} | "
            f"{np.median([r['steps_per_second'] for r in sel]):.0f} |"
        )
    lines += [
        "",
        "Per run:",
        "",
        "| Method | seed | FPR95 | AUROC | return |",
        "|---|---|---|---|---|",
    ]
    for r in sorted(rows, key=lambda r: (METHODS.index(r["algo"]), r["seed"])):
        lines.append(
            f"| {LABELS[r['algo']]} | {r['seed']} | {r['fpr95']:.4f} | "
            f"{r['auroc']:.4f} | {r['eval_return']:.1f} |"
        )
    return "\n".join(lines) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--env", default="CartPole-v0")
    ap.add_argument("--steps", type=int, default=100_000)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    ap.add_argument("--methods", nargs="+", default=METHODS, choices=METHODS)
    ap.add_argument("--jobs", type=int, default=2, help="parallel runs (one torch thread each)")
    ap.add_argument("--runs-dir", default="runs/table11")
    ap.add_argument("--out", default=None, help="markdown output (default docs/results/...)")
    a = ap.parse_args()

    jobs = [
        (
            algo,
            a.env,
            seed,
            a.steps,
            str(Path(a.runs_dir) / a.env.replace("/", "_") / f"{algo}-s{seed}-{a.steps}.json"),
        )
        for algo in a.methods
        for seed in a.seeds
    ]
    # Longest runs first, so the pool stays busy to the end.
    jobs.sort(key=lambda j: j[0] != "ensemble")
    t0 = time.perf_counter()
    with ProcessPoolExecutor(max_workers=a.jobs) as pool:
        rows = list(pool.map(run_one, jobs))
    md = table(rows, a.env, a.steps, a.seeds)
    out = Path(a.out or f"docs/results/table11-{a.env.replace('/', '_')}.md")
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(md)
    print(md)
    print(f"wrote {out} in {time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()

"""Reproduce the paper's Table 11 (CartPole): FPR95 / AUROC / return per method over seeds.

    python benchmarks/table11.py --env CartPole-v0 --seeds 0 1 2 3 4 --jobs 2

A2C and PPO (``--methods a2c ppo``) are Stable-Baselines3 agents with the RL Zoo's CartPole
settings and budgets (``sb3_zoo.py``; --steps does not apply to them), imported with
``uaq import sb3`` and scored with V(s) (the paper's Table 11 rows) and with the negative
policy entropy (its Table 12 layout).

Each (method, seed) run trains the paper's configuration for --steps env steps, evaluates 10
greedy episodes (their visited states are the ID states) and scores 10,000 test OOD states
(c ~ U[-5, 5] in all four dimensions, seed 20000 + run seed). Runs are cached as JSON under
--runs-dir, so an interrupted benchmark resumes. Prints a markdown table (mean +- std over
seeds) beside the paper's numbers and writes it to docs/results/.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

METHODS = ["a2c", "ppo", "dqn", "energy-dqn", "qrdqn", "energy-qrdqn", "ensemble"]
ACTOR_CRITIC = ("a2c", "ppo")
LABELS = {
    "a2c": "A2C",
    "ppo": "PPO",
    "dqn": "DQN",
    "energy-dqn": "Ours (DQN)",
    "qrdqn": "QR-DQN",
    "energy-qrdqn": "Ours (QR-DQN)",
    "ensemble": "Ensemble",
}
#: The paper's Table 11 (CartPole-v0): FPR95, AUROC, evaluation return.
PAPER = {
    "a2c": (0.5063, 0.5108, 200),
    "ppo": (0.5544, 0.8448, 200),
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
    if algo in ACTOR_CRITIC:
        row = run_actor_critic(algo, env_id, seed, path)
    else:
        from uaq_monitor.envs.ood_states import draw_ood_states
        from uaq_monitor.evaluation.detection import evaluate_detection
        from uaq_monitor.train import train
        from uaq_monitor.train.config import preset

        result = train(preset(algo, env_id, seed=seed, total_steps=steps))
        row = evaluate_detection(result)
        row["ood_inside_id_box"] = inside_box(
            draw_ood_states(row["ood_set"], row["n_ood"], row["ood_seed"]),
            result.evaluation.states,
        )
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(row, indent=2))
    print(
        f"  {algo:13s} seed {seed}: FPR95 {row['fpr95']:.4f} AUROC {row['auroc']:.4f} "
        f"return {row['eval_return']:.1f} ({row['steps_per_second']:.0f} steps/s)",
        flush=True,
    )
    return row


def run_actor_critic(algo: str, env_id: str, seed: int, cache: Path) -> dict:
    """An SB3 agent (Zoo settings) imported to ONNX; ID / OOD states as for the Q-methods."""
    from sb3_zoo import ZOO, train_sb3

    from uaq_monitor.artifact import load_artifact
    from uaq_monitor.envs.ood_states import DEFAULT_TEST_OOD, draw_ood_states
    from uaq_monitor.envs.rollouts import EVAL_SEED_OFFSET, rollout
    from uaq_monitor.evaluation.detection import N_TEST_OOD, OOD_SEED_OFFSET
    from uaq_monitor.runtime.metrics import detection_metrics
    from uaq_monitor.runtime.scoring import greedy_policy, score_states
    from uaq_monitor.train.sb3 import import_sb3

    zip_path = cache.with_suffix(".zip")
    seconds = train_sb3(algo, env_id, seed, zip_path)
    onnx_path = cache.with_suffix(".onnx")
    import_sb3(zip_path, onnx_path, env_id=env_id, seed=seed)
    r = rollout(greedy_policy(load_artifact(onnx_path)), env_id, 10, EVAL_SEED_OFFSET + seed)
    ood_set = DEFAULT_TEST_OOD[env_id]
    ood = draw_ood_states(ood_set, N_TEST_OOD, OOD_SEED_OFFSET + seed)
    scores = {}
    for score in ("value", "neg_entropy"):
        art = load_artifact(onnx_path, score=score)
        scores[score] = detection_metrics(score_states(art, r.states), score_states(art, ood))
    steps = ZOO[algo][2]
    return {
        "algo": algo,
        "env_id": env_id,
        "seed": seed,
        "total_steps": steps,
        "ood_set": ood_set,
        "ood_seed": OOD_SEED_OFFSET + seed,
        **scores["value"].to_dict(),
        "entropy": scores["neg_entropy"].to_dict(),
        "eval_return": r.mean_return,
        "eval_return_std": r.std_return,
        "steps_per_second": steps / seconds if seconds else float("nan"),
        "train_time_s": seconds,
    }


def inside_box(ood: np.ndarray, ids: np.ndarray) -> float:
    """Share of the OOD states inside the per-dimension [min, max] box of the ID states: such
    states can score like ID states, so this share bounds how low FPR95 can go."""
    lo, hi = ids.min(axis=0), ids.max(axis=0)
    return float(np.mean(np.all((ood >= lo) & (ood <= hi), axis=1)))


def bootstrap_ci(values, reps: int = 10_000, seed: int = 0) -> tuple[float, float]:
    """95% percentile-bootstrap interval of the mean over seeds."""
    a = np.asarray(values, dtype=float)
    means = np.random.default_rng(seed).choice(a, (reps, a.size)).mean(axis=1)
    return float(np.quantile(means, 0.025)), float(np.quantile(means, 0.975))


#: Ours vs its vanilla counterpart, for the paired comparison.
PAIRS = (("energy-dqn", "dqn"), ("energy-qrdqn", "qrdqn"))


def uncertainty_lines(rows: list[dict]) -> list[str]:
    from scipy.stats import wilcoxon

    lines = ["", "Uncertainty over seeds (FPR95): mean with a 95% bootstrap interval, median; "
             "then Ours against its vanilla counterpart seed by seed (lower FPR95 wins).", "",
             "| Method | seeds | mean FPR95 [95% CI] | median | mean AUROC [95% CI] "
             "| test states inside the ID box (mean) |", "|---|---|---|---|---|---|"]  # fmt: skip
    for algo in METHODS:
        sel = [r for r in rows if r["algo"] == algo]
        if not sel:
            continue
        f95 = [r["fpr95"] for r in sel]
        au = [r["auroc"] for r in sel]
        box = [r["ood_inside_id_box"] for r in sel if "ood_inside_id_box" in r]
        lo, hi = bootstrap_ci(f95)
        alo, ahi = bootstrap_ci(au)
        lines.append(
            f"| {LABELS[algo]} | {len(sel)} | {np.mean(f95):.4f} [{lo:.4f}, {hi:.4f}] | "
            f"{np.median(f95):.4f} | {np.mean(au):.4f} [{alo:.4f}, {ahi:.4f}] | "
            + (f"{np.mean(box):.4f} |" if box else "- |")
        )
    paired = []
    for ours, vanilla in PAIRS:
        a = {r["seed"]: r["fpr95"] for r in rows if r["algo"] == ours}
        b = {r["seed"]: r["fpr95"] for r in rows if r["algo"] == vanilla}
        common = sorted(set(a) & set(b))
        if len(common) < 2:
            continue
        d = np.array([a[k] - b[k] for k in common])  # < 0: ours better
        lo, hi = bootstrap_ci(d)
        p = wilcoxon(d).pvalue if np.any(d != 0) else 1.0
        paired.append(
            f"| {LABELS[ours]} vs {LABELS[vanilla]} | {len(common)} | "
            f"{int((d < 0).sum())} / {int((d > 0).sum())} | {d.mean():+.4f} [{lo:+.4f}, "
            f"{hi:+.4f}] | {np.median(d):+.4f} | {p:.3g} |"
        )
    if paired:
        lines += ["", "| Paired | seeds | wins / losses | mean difference [95% CI] | median "
                  "| Wilcoxon p |", "|---|---|---|---|---|---|", *paired]  # fmt: skip
    return lines


def ms(values) -> str:
    a = np.asarray(values, dtype=float)
    return f"{a.mean():.4f} ± {a.std():.4f}"


def table(rows: list[dict], env_id: str, steps: int, seeds: list[int], command: str) -> str:
    lines = [
        f"# Table 11 reproduction: {env_id}, {steps:,} steps, seeds {seeds}",
        "",
        f"Produced by `{command}`.",
        "ID states: states visited by the greedy policy in 10 evaluation episodes (seeds "
        "1000000 + run seed). Test OOD: 10,000 states c ~ U[-5, 5] repeated in all four "
        "dimensions (seed 20000 + run seed). Score: energy logsumexp_a Q(s, a) "
        "(ensemble: -Var_k Q_k(s, a_max); A2C / PPO: V(s)); higher = in-distribution. "
        "Mean ± std over seeds.",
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
    lines += uncertainty_lines([r for r in rows if r["algo"] not in ACTOR_CRITIC])
    timed = [r for r in rows if r.get("train_time_s")]
    if timed:
        per = {LABELS[a]: sum(r["train_time_s"] for r in timed if r["algo"] == a) / 60
               for a in METHODS if any(r["algo"] == a for r in timed)}  # fmt: skip
        total = sum(per.values())
        lines += [
            "",
            f"Training time of these {len(timed)} runs (their own `train_time_s`, each on one "
            f"torch thread, mostly beside another run): {total:.0f} min in all ("
            + ", ".join(f"{k} {v:.0f}" for k, v in per.items())
            + f"), so about {total / 2:.0f} min of wall time at two runs at a time, "
            "evaluation not counted.",
        ]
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
    ac = [r for r in rows if r["algo"] in ACTOR_CRITIC]
    present = [a for a in ACTOR_CRITIC if any(r["algo"] == a for r in ac)]
    if ac:
        lines += [
            "",
            "A2C / PPO: Stable-Baselines3 with the RL Zoo's CartPole settings and budgets "
            f"({', '.join(f'{LABELS[a]} {r_steps(ac, a):,} steps' for a in present)}), "
            "imported with `uaq import sb3`; their score above is V(s).",
            "",
            "Entropy score (the paper's Table 12 layout): -H(pi(.|s)), higher = "
            "in-distribution. Mean ± std over seeds.",
            "",
            "| Method | FPR95 ↓ | AUROC ↑ |",
            "|---|---|---|",
        ]
        for algo in present:
            sel = [r["entropy"] for r in ac if r["algo"] == algo]
            lines.append(
                f"| {LABELS[algo]} | {ms([e['fpr95'] for e in sel])} | "
                f"{ms([e['auroc'] for e in sel])} |"
            )
    return "\n".join(lines) + "\n"


def r_steps(rows: list[dict], algo: str) -> int:
    return next((r["total_steps"] for r in rows if r["algo"] == algo), 0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--env", default="CartPole-v0")
    ap.add_argument("--steps", type=int, default=100_000)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    ap.add_argument("--methods", nargs="+", default=METHODS, choices=METHODS)
    ap.add_argument("--jobs", type=int, default=2, help="parallel runs (one torch thread each)")
    ap.add_argument("--runs-dir", default=str(Path.home() / ".cache/uaq-monitor/table11"))
    ap.add_argument("--out", default=None, help="markdown output (default docs/results/...)")
    a = ap.parse_args()

    def cache(algo: str, seed: int) -> str:
        budget = "zoo" if algo in ACTOR_CRITIC else a.steps
        return str(Path(a.runs_dir) / a.env.replace("/", "_") / f"{algo}-s{seed}-{budget}.json")

    jobs = [
        (algo, a.env, seed, a.steps, cache(algo, seed)) for algo in a.methods for seed in a.seeds
    ]
    # Longest runs first, so the pool stays busy to the end.
    jobs.sort(key=lambda j: j[0] not in ("ensemble", "a2c"))
    t0 = time.perf_counter()
    with ProcessPoolExecutor(max_workers=a.jobs) as pool:
        rows = list(pool.map(run_one, jobs))
    command = "python benchmarks/table11.py " + " ".join(sys.argv[1:])
    md = table(rows, a.env, a.steps, a.seeds, command)
    out = Path(a.out or f"docs/results/table11-{a.env.replace('/', '_')}.md")
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(md)
    print(md)
    print(f"wrote {out} in {time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()

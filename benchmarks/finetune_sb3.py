"""Retrofit: an SB3 DQN trained elsewhere, before and after `uaq finetune` (eq. 7).

    python benchmarks/finetune_sb3.py --env CartPole-v1 --seeds 0 1 2 3 4 --steps 20000

Per seed: SB3's DQN with the RL Zoo's CartPole settings (`sb3_zoo.py`, 50k steps) is saved as
a zip (cached under --runs-dir), imported with `uaq import sb3` (before), then finetuned for
--steps env steps three ways from the same weights: with eq. 7 at the paper's lambda 0.01,
E_out 0 (after), and with lambda 0 (control: the same extra training without the
regulariser, so that "after" is not credited for training longer). Each model is scored on
the states its own greedy policy visits in 10 episodes (seeds 1000000 + seed) against the
paper's test OOD states (10,000, c ~ U[-5, 5] in all four dimensions, seed 20000 + seed),
the same rule as Table 11. Target: FPR95 lower after than before on every seed, return
within 5% of before.
"""

from __future__ import annotations

import argparse
import json
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np
from report import emit
from sb3_zoo import train_sb3


def evaluate(onnx_path: Path, env_id: str, seed: int) -> dict:
    from uaq_monitor.artifact import load_artifact
    from uaq_monitor.envs.ood_states import draw_ood_states
    from uaq_monitor.envs.rollouts import EVAL_SEED_OFFSET, rollout
    from uaq_monitor.evaluation.detection import N_TEST_OOD, OOD_SEED_OFFSET
    from uaq_monitor.runtime.metrics import detection_metrics
    from uaq_monitor.runtime.scoring import greedy_policy, score_states

    art = load_artifact(onnx_path)
    r = rollout(greedy_policy(art), env_id, 10, EVAL_SEED_OFFSET + seed)
    ood = draw_ood_states("cartpole-diagonal", N_TEST_OOD, OOD_SEED_OFFSET + seed)
    m = detection_metrics(score_states(art, r.states), score_states(art, ood))
    return {**m.to_dict(), "eval_return": r.mean_return}


def run_seed(args: tuple[str, int, int, str]) -> dict:
    env_id, seed, steps, runs = args
    cache = Path(runs) / env_id / f"seed{seed}"
    done = cache / f"result-{steps}.json"
    if done.is_file():
        return json.loads(done.read_text())
    import torch

    from uaq_monitor.train.finetune import finetune_sb3
    from uaq_monitor.train.sb3 import import_sb3

    torch.set_num_threads(1)
    zip_path = cache / "sb3-dqn.zip"
    sb3_seconds = train_sb3("dqn", env_id, seed, zip_path)
    import_sb3(zip_path, cache / "before.onnx", env_id=env_id, seed=seed)
    row = {"seed": seed, "steps": steps, "sb3_train_s": sb3_seconds,
           "before": evaluate(cache / "before.onnx", env_id, seed)}  # fmt: skip
    for label, lam in (("after", None), ("control", 0.0)):
        out = cache / f"{label}-{steps}.onnx"
        finetune_sb3(zip_path, env_id, steps, out, checkpoint=cache / f"{label}-{steps}",
                     seed=seed, reg_weight=lam)  # fmt: skip
        row[label] = evaluate(out, env_id, seed)
    done.write_text(json.dumps(row, indent=2))
    b, a, c = row["before"], row["after"], row["control"]
    print(f"  seed {seed}: FPR95 {b['fpr95']:.4f} -> {a['fpr95']:.4f} (control {c['fpr95']:.4f})"
          f"  return {b['eval_return']:.1f} -> {a['eval_return']:.1f} "
          f"(control {c['eval_return']:.1f})", flush=True)  # fmt: skip
    return row


def table(rows: list[dict], env_id: str, steps: int, seeds: list[int]) -> str:
    lines = [
        f"# Retrofit: SB3 DQN before / after `uaq finetune`, {env_id}, {steps:,} steps, "
        f"seeds {seeds}",
        "",
        f"Produced by `python benchmarks/finetune_sb3.py --env {env_id} --steps {steps} "
        f"--seeds {' '.join(map(str, seeds))}`. Before: SB3 DQN, RL Zoo CartPole settings, "
        "50,000 steps, imported with `uaq import sb3`. After: finetuned with eq. 7 (lambda "
        "0.01, E_out 0). Control: finetuned the same way with lambda 0. ID states: 10 greedy "
        "episodes of each model (seeds 1000000 + seed); OOD: the paper's 10,000 test states "
        "(seed 20000 + seed). Score: energy, higher = in-distribution.",
        "",
        "| seed | FPR95 before | after | control | AUROC before | after | control "
        "| return before | after | control |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in sorted(rows, key=lambda r: r["seed"]):
        b, a, c = r["before"], r["after"], r["control"]
        lines.append(
            f"| {r['seed']} | {b['fpr95']:.4f} | {a['fpr95']:.4f} | {c['fpr95']:.4f} | "
            f"{b['auroc']:.4f} | {a['auroc']:.4f} | {c['auroc']:.4f} | "
            f"{b['eval_return']:.1f} | {a['eval_return']:.1f} | {c['eval_return']:.1f} |"
        )

    def col(stage: str, key: str) -> np.ndarray:
        return np.array([r[stage][key] for r in rows], dtype=float)

    lower = int((col("after", "fpr95") < col("before", "fpr95")).sum())
    lower_c = int((col("after", "fpr95") < col("control", "fpr95")).sum())
    ret_ok = int((col("after", "eval_return") >= 0.95 * col("before", "eval_return")).sum())
    lines += [
        "",
        f"Medians: FPR95 {np.median(col('before', 'fpr95')):.4f} before, "
        f"{np.median(col('after', 'fpr95')):.4f} after, "
        f"{np.median(col('control', 'fpr95')):.4f} control; return "
        f"{np.median(col('before', 'eval_return')):.1f} / "
        f"{np.median(col('after', 'eval_return')):.1f} / "
        f"{np.median(col('control', 'eval_return')):.1f}.",
        "",
        f"FPR95 lower after than before: {lower} of {len(rows)} seeds; lower after than "
        f"control: {lower_c} of {len(rows)}. Return after within 5% of before (or higher): "
        f"{ret_ok} of {len(rows)}.",
    ]
    return "\n".join(lines) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--env", default="CartPole-v1")
    ap.add_argument("--steps", type=int, default=20_000, help="finetuning env steps")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--runs-dir", default=str(Path.home() / ".cache/uaq-monitor/finetune"))
    ap.add_argument("--out", default=None)
    a = ap.parse_args()
    jobs = [(a.env, s, a.steps, a.runs_dir) for s in a.seeds]
    with ProcessPoolExecutor(max_workers=a.jobs) as pool:
        rows = list(pool.map(run_seed, jobs))
    emit(table(rows, a.env, a.steps, a.seeds),
         a.out or f"docs/results/finetune-sb3-{a.env}.md")  # fmt: skip


if __name__ == "__main__":
    main()

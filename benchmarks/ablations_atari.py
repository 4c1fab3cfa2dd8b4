"""The paper's crop-width and crop-location ablations (Tables 6, 7) on Pong, at a small budget.

    python benchmarks/ablations_atari.py --steps 10000 --jobs 2

The paper trains every setting from scratch for 10M env steps. Here every setting starts from
the vanilla DQN of `benchmarks/atari.py` (Pong, 200k steps, learning_starts 20k, seed 0;
trained first if it is not in the cache) and is fine-tuned with eq. 7 (lambda 0.01, E_out 0)
for --steps env steps: the replay buffer starts empty and is filled by --learning-starts steps
of random actions (the trainer's rule), then exploration stays at the preset's final epsilon
0.01. A control run fine-tunes the same way without the regulariser, so that what the
extra training alone does is not credited to the regulariser. Settings: the noise square's
side drawn from [alpha * W, W] for alpha in {1/8, ..., 7/8} at a random place (Table 6), and at
alpha 1/4 against each corner or in the middle (Table 7). Evaluation as `atari.py`: ID states
from 10 greedy whole games (at most 5,000), OOD states 2,000 frame stacks of random play of
each other game; FPR95 / AUROC per OOD game and the return. Runs are cached under the Atari
cache with checkpoints every 10k steps; a rerun reuses finished runs and resumes cut-off ones.
"""

from __future__ import annotations

import argparse
import shlex
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from fractions import Fraction

import numpy as np
from report import emit

from uaq_monitor.evaluation.atari import CACHE, run_dir, run_one
from uaq_monitor.train.config import ATARI_PRESET

GAME = "Pong"
OOD_GAMES = ("Breakout", "Seaquest", "Qbert", "RoadRunner")
#: The vanilla run every setting starts from (benchmarks/atari.py's Pong DQN).
BASE = dict(algo="dqn", seed=0, steps=200_000, learning_starts=20_000)
FINAL_EPS = ATARI_PRESET["exploration_final_eps"]

#: (table, label, algo, overrides, the paper's FPR95 % on OOD_GAMES and ID reward at 10M steps)
SETTINGS = [
    ("control", "no regulariser", "dqn", {}, None),
    *[("crop width (Table 6)", f"alpha = {Fraction(k, 8)}", "energy-dqn", {"noise_alpha": k / 8},
       paper) for k, paper in zip(range(1, 8), (
           (0.00, 0.00, 0.00, 0.00, 19.6), (0.00, 0.14, 0.00, 0.00, 20.6),
           (0.10, 0.00, 0.00, 0.00, 20.7), (4.19, 0.45, 0.00, 0.28, 20.0),
           (1.04, 2.85, 0.00, 0.21, 20.2), (0.03, 5.91, 0.00, 0.17, 20.5),
           (0.00, 0.30, 0.00, 0.13, 20.2)), strict=True)],
    *[("crop location (Table 7)", loc, "energy-dqn", {"noise_location": loc}, paper)
      for loc, paper in (
          ("lower-left", (1.80, 0.67, 0.00, 0.51, 20.6)),
          ("lower-right", (0.15, 0.30, 0.00, 63.10, 20.5)),
          ("middle", (6.42, 3.12, 0.00, 0.79, 18.9)),
          ("upper-left", (0.15, 25.60, 0.01, 65.99, 20.6)),
          ("upper-right", (16.50, 1.76, 0.00, 46.22, 20.0)))],
]  # fmt: skip


def tag(label: str) -> str:
    return "ft-" + label.replace(" ", "").replace("/", "of").replace("=", "")


def run(args: tuple) -> dict:
    label, algo, overrides, a = args
    base_dir = run_dir(GAME, BASE["algo"], BASE["seed"], BASE["steps"], BASE["learning_starts"],
                       a.cache)  # fmt: skip
    finetune = {
        "init_weights": str(base_dir / "weights.safetensors"),
        "exploration_initial_eps": FINAL_EPS,
        **overrides,
    }
    return run_one(GAME, algo, a.seed, steps=a.steps, learning_starts=a.learning_starts,
                   checkpoint_every=10_000, eval_episodes=a.eval_episodes, n_id=a.n_id,
                   n_ood=a.n_ood, games=[GAME, *OOD_GAMES], cache=a.cache, overrides=finetune,
                   tag=tag(label))  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=10_000, help="fine-tuning env steps per run")
    ap.add_argument("--learning-starts", type=int, default=2_000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--eval-episodes", type=int, default=10)
    ap.add_argument("--n-id", type=int, default=5000)
    ap.add_argument("--n-ood", type=int, default=2000)
    ap.add_argument("--jobs", type=int, default=2, help="parallel runs (one torch thread each)")
    ap.add_argument("--only", nargs="+", default=None, choices=[s[1] for s in SETTINGS],
                    help="these settings (the control always runs)")  # fmt: skip
    ap.add_argument("--cache", default=str(CACHE))
    ap.add_argument("--out", default="docs/results/ablations-atari-Pong.md")
    a = ap.parse_args()
    t0 = time.perf_counter()
    base = run_one(GAME, BASE["algo"], BASE["seed"], steps=BASE["steps"],
                   learning_starts=BASE["learning_starts"], checkpoint_every=25_000,
                   eval_episodes=10, n_id=a.n_id, n_ood=a.n_ood, games=[GAME, *OOD_GAMES],
                   cache=a.cache)  # fmt: skip
    chosen = [s for s in SETTINGS if a.only is None or s[1] in a.only or s[0] == "control"]
    with ProcessPoolExecutor(max_workers=a.jobs) as pool:
        rows = list(pool.map(run, [(s[1], s[2], s[3], a) for s in chosen]))

    def cells(r: dict) -> str:
        f = [r["pairs"][g]["fpr95"] * 100 for g in OOD_GAMES]
        au = [r["pairs"][g]["auroc"] * 100 for g in OOD_GAMES]
        per = " | ".join(f"{x:.2f} / {y:.2f}" for x, y in zip(f, au, strict=True))
        return f"{per} | {np.mean(f):.2f} | {np.mean(r['returns']):.1f}"

    lines = [
        f"# Crop-width and crop-location ablations (Tables 6, 7) on {GAME}: "
        f"{a.steps:,}-step fine-tunes of the {BASE['steps']:,}-step vanilla DQN",
        "",
        f"Produced by `python benchmarks/ablations_atari.py {shlex.join(sys.argv[1:])}` in "
        f"{time.perf_counter() - t0:.0f} s (cached runs reused). Every row starts from the "
        f"vanilla DQN of `benchmarks/atari.py` (seed {BASE['seed']}, {BASE['steps']:,} steps) "
        f"and is fine-tuned for {a.steps:,} env steps (learning_starts {a.learning_starts:,}, "
        f"epsilon {FINAL_EPS}, seed {a.seed}); the paper trains each setting from scratch for "
        "10M steps, so its numbers (right) are a reference for the direction, not a target. "
        "Cells: FPR95 % / AUROC %, ID = greedy games of the fine-tuned agent, OOD = random "
        "play of each other game. One seed per setting: differences of a few points are "
        "within what another seed could change.",
        "",
        "| table | setting | " + " | ".join(OOD_GAMES) + " | mean FPR95 | return | "
        "paper FPR95 (" + ", ".join(OOD_GAMES) + ") | paper reward |",
        "|---" * (len(OOD_GAMES) + 6) + "|",
        f"| start | vanilla DQN, {BASE['steps']:,} steps | {cells(base)} | - | - |",
    ]
    for (table, label, _, _, paper), r in zip(chosen, rows, strict=True):
        ref = ("-", "-") if paper is None else (
            ", ".join(f"{x:.2f}" for x in paper[:4]), f"{paper[4]:.1f}")  # fmt: skip
        lines.append(f"| {table} | {label} | {cells(r)} | {ref[0]} | {ref[1]} |")
    train_min = sum(r.get("train_time_s") or 0.0 for r in rows) / 60
    lines += [
        "",
        "The paper's random-location row at alpha 1/4 is the crop-width table's alpha = 1/4 "
        f"row here (the default setting). Training time of the {len(rows)} fine-tunes (their "
        f"own `train_time_s`, one torch thread each): {train_min:.0f} min, evaluation not "
        "counted.",
    ]
    emit("\n".join(lines) + "\n", a.out)


if __name__ == "__main__":
    main()

"""OOD training states beyond the paper: do ID-anchored states help Ours (DQN) on CartPole?

    python benchmarks/ood_sources.py --env CartPole-v0 --seeds 0 1 2 3 4 --jobs 2

Ours (DQN) with three sources of the OOD training states of eq. 7, everything else the
preset's: 'gaussian' (the paper's independent Gaussians, the default), 'anchored' (replay
states with a random subset of dimensions replaced by that noise or scaled x2..x5:
``uaq_monitor.train.ood.AnchoredStates``) and 'mixed' (half each). Per run: FPR95 / AUROC on
the paper's test states c * (1, 1, 1, 1) (as table11.py), the greedy return, and the
per-state AUROC on the shift scenarios of ``uaq_monitor.envs.shifts`` (the demo's seven):
10 episodes per scenario (seeds SHIFT_SEED..), shift from step 100, the post-onset states
positive, lower energy = more OOD (sign-aware). Per source: means with a 95% bootstrap
interval over seeds, and against 'gaussian' seed by seed.
"""

from __future__ import annotations

import json
import sys
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np
from report import emit, runs_parser
from table11 import bootstrap_ci

SOURCES = ("gaussian", "anchored", "mixed")
SHIFT_SEED, ONSET, EPISODES = 30_000, 100, 10


def shift_aurocs(result) -> dict[str, float]:
    """Per scenario: P(energy of a post-onset state < energy of a pre-onset state)."""
    import gymnasium as gym
    import torch
    from sklearn.metrics import roc_auc_score

    from uaq_monitor.envs.shifts import SCENARIOS, ShiftedCartPole

    env_id = result.config.env_id
    out = {}
    for sc in SCENARIOS:
        pre, post = [], []
        for i in range(EPISODES):
            env = ShiftedCartPole(gym.make(env_id), sc, ONSET, seed=SHIFT_SEED + i)
            obs, _ = env.reset(seed=SHIFT_SEED + i)
            states, done = [], False
            while not done:
                states.append(np.asarray(obs, np.float32))
                with torch.no_grad():
                    q = result.q_net(torch.from_numpy(states[-1][None]))
                a = int(q.mean(dim=1).argmax(dim=-1)) if q.dim() == 3 else int(q.argmax(dim=-1))
                obs, _, term, trunc, _ = env.step(a)
                done = term or trunc
            e = result.scores(np.stack(states))
            pre.append(e[:ONSET])
            post.append(e[ONSET:])
        neg, pos = np.concatenate(pre), np.concatenate(post)
        if not pos.size:
            out[sc] = float("nan")
            continue
        y = np.r_[np.ones(pos.size), np.zeros(neg.size)]
        out[sc] = float(roc_auc_score(y, -np.r_[pos, neg]))
    return out


def run_one(args: tuple) -> dict:
    source, env_id, seed, steps, cache = args
    path = Path(cache) / env_id / f"{source}-s{seed}-{steps}.json"
    if path.is_file():
        return json.loads(path.read_text())
    from uaq_monitor.evaluation.detection import evaluate_detection
    from uaq_monitor.train import train
    from uaq_monitor.train.config import preset

    result = train(preset("energy-dqn", env_id, seed=seed, total_steps=steps, ood_source=source))
    row = {**evaluate_detection(result), "source": source, "shifts": shift_aurocs(result)}
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(row, indent=2))
    print(f"  {source:9s} seed {seed}: FPR95 {row['fpr95']:.4f} return {row['eval_return']:.1f} "
          f"shifts {np.nanmean(list(row['shifts'].values())):.3f}", flush=True)  # fmt: skip
    return row


def main() -> None:
    ap = runs_parser(__doc__, "ood-sources")
    a = ap.parse_args()
    jobs = [(src, a.env, s, a.steps, a.runs_dir) for src in SOURCES for s in a.seeds]
    with ProcessPoolExecutor(max_workers=a.jobs) as pool:
        rows = list(pool.map(run_one, jobs))
    by = {src: {r["seed"]: r for r in rows if r["source"] == src} for src in SOURCES}
    scenarios = list(rows[0]["shifts"])

    def ci(values) -> str:
        lo, hi = bootstrap_ci(values)
        return f"{np.mean(values):.4f} [{lo:.4f}, {hi:.4f}]"

    def shift_mean(r) -> float:
        return float(np.nanmean(list(r["shifts"].values())))

    lines = [
        f"# OOD training states beyond the paper: Ours (DQN) on {a.env}, {a.steps:,} steps, "
        f"seeds {a.seeds}",
        "",
        f"Produced by `python benchmarks/ood_sources.py {' '.join(sys.argv[1:])}`. Test states: "
        "the paper's c * (1, 1, 1, 1) (as table11.py). Shifts: per-state AUROC on the demo's "
        f"seven scenarios, {EPISODES} episodes each (seeds {SHIFT_SEED}..), shift from step "
        f"{ONSET}, post-onset states positive, lower energy = OOD. Means with a 95% bootstrap "
        "interval over seeds; against 'gaussian' (the paper's source) seed by seed: lower "
        "FPR95 / higher shift AUROC wins.",
        "",
        "| source | FPR95 [95% CI] | AUROC | return | shift AUROC (mean of 7) [95% CI] | vs "
        "gaussian: FPR95 wins / losses | shift AUROC wins / losses |",
        "|---|---|---|---|---|---|---|",
    ]
    for src in SOURCES:
        sel = [by[src][s] for s in a.seeds]
        base = [by["gaussian"][s] for s in a.seeds]
        if src == "gaussian":
            vs_f = vs_s = "-"
        else:
            df = np.array([r["fpr95"] - b["fpr95"] for r, b in zip(sel, base, strict=True)])
            ds = np.array([shift_mean(r) - shift_mean(b) for r, b in zip(sel, base, strict=True)])
            vs_f = f"{int((df < 0).sum())} / {int((df > 0).sum())}"
            vs_s = f"{int((ds > 0).sum())} / {int((ds < 0).sum())}"
        lines.append(
            f"| {src} | {ci([r['fpr95'] for r in sel])} | "
            f"{np.mean([r['auroc'] for r in sel]):.4f} | "
            f"{np.mean([r['eval_return'] for r in sel]):.1f} | "
            f"{ci([shift_mean(r) for r in sel])} | {vs_f} | {vs_s} |"
        )
    lines += ["", "Per scenario (mean shift AUROC over seeds):", "",
              "| source | " + " | ".join(scenarios) + " |",
              "|---" * (len(scenarios) + 1) + "|"]  # fmt: skip
    for src in SOURCES:
        cells = [f"{np.nanmean([by[src][s]['shifts'][sc] for s in a.seeds]):.3f}"
                 for sc in scenarios]  # fmt: skip
        lines.append(f"| {src} | " + " | ".join(cells) + " |")
    emit("\n".join(lines) + "\n", a.out or f"docs/results/ood-sources-{a.env}.md")


if __name__ == "__main__":
    main()

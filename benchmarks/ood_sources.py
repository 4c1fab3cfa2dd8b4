"""Settings of Ours (DQN) beyond the paper, on the paper's test states and on realistic shifts.

    python benchmarks/ood_sources.py --env CartPole-v0 --seeds 0 1 2 3 4 --jobs 2
    python benchmarks/ood_sources.py --env CartPole-v1 --only "lambda 0.5"

Ours (DQN) with three sources of the OOD training states of eq. 7, everything else the
preset's: 'gaussian' (the paper's independent Gaussians, the default), 'anchored' (replay
states with a random subset of dimensions replaced by that noise or scaled x2..x5:
``uaq_monitor.train.ood.AnchoredStates``) and 'mixed' (half each); and 'lambda 0.5' (the
paper's source with the regulariser's weight that `ablations_cartpole.py` found best on the
test states), to see whether it holds on the shifts. Per run: FPR95 / AUROC on
the paper's test states c * (1, 1, 1, 1) (as table11.py), the greedy return, and the
per-state AUROC on the shift scenarios of ``uaq_monitor.envs.shifts`` (the demo's seven):
10 episodes per scenario (seeds SHIFT_SEED..), shift from step 100, the post-onset states
positive, lower energy = more OOD (sign-aware). Per source: means with a 95% bootstrap
interval over seeds, and against 'gaussian' seed by seed. --only runs the named settings
beside 'gaussian'.
"""

from __future__ import annotations

import json
import shlex
import sys
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np
from report import emit, runs_parser
from table11 import bootstrap_ci

#: label -> (run cache name, overrides of Ours (DQN)); the first is the baseline.
SETTINGS = {
    "gaussian": ("gaussian", {}),
    "anchored": ("anchored", {"ood_source": "anchored"}),
    "mixed": ("mixed", {"ood_source": "mixed"}),
    "lambda 0.5": ("reg_weight=0.5", {"reg_weight": 0.5}),
}
BASELINE = next(iter(SETTINGS))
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
    label, env_id, seed, steps, cache = args
    name, overrides = SETTINGS[label]
    path = Path(cache) / env_id / f"{name}-s{seed}-{steps}.json"
    if path.is_file():
        return {**json.loads(path.read_text()), "setting": label}
    from uaq_monitor.evaluation.detection import evaluate_detection
    from uaq_monitor.train import train
    from uaq_monitor.train.config import preset

    result = train(preset("energy-dqn", env_id, seed=seed, total_steps=steps, **overrides))
    row = {**evaluate_detection(result), "shifts": shift_aurocs(result)}
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(row, indent=2))
    row["setting"] = label
    print(f"  {label:10s} seed {seed}: FPR95 {row['fpr95']:.4f} return {row['eval_return']:.1f} "
          f"shifts {np.nanmean(list(row['shifts'].values())):.3f}", flush=True)  # fmt: skip
    return row


def main() -> None:
    ap = runs_parser(__doc__, "ood-sources")
    ap.add_argument("--only", nargs="+", default=None, choices=list(SETTINGS)[1:],
                    help="these settings beside the baseline")  # fmt: skip
    a = ap.parse_args()
    labels = [BASELINE, *a.only] if a.only else list(SETTINGS)
    jobs = [(label, a.env, s, a.steps, a.runs_dir) for label in labels for s in a.seeds]
    with ProcessPoolExecutor(max_workers=a.jobs) as pool:
        rows = list(pool.map(run_one, jobs))
    by = {label: {r["seed"]: r for r in rows if r["setting"] == label} for label in labels}
    scenarios = list(rows[0]["shifts"])

    def ci(values) -> str:
        lo, hi = bootstrap_ci(values)
        return f"{np.mean(values):.4f} [{lo:.4f}, {hi:.4f}]"

    def shift_mean(r) -> float:
        return float(np.nanmean(list(r["shifts"].values())))

    lines = [
        f"# Settings of Ours (DQN) beyond the paper on {a.env}, {a.steps:,} steps, seeds {a.seeds}",
        "",
        f"Produced by `python benchmarks/ood_sources.py {shlex.join(sys.argv[1:])}`. Test states: "
        "the paper's c * (1, 1, 1, 1) (as table11.py). Shifts: per-state AUROC on the demo's "
        f"seven scenarios, {EPISODES} episodes each (seeds {SHIFT_SEED}..), shift from step "
        f"{ONSET}, post-onset states positive, lower energy = OOD. Means with a 95% bootstrap "
        f"interval over seeds; against '{BASELINE}' (the paper's source and lambda) seed by "
        "seed: lower FPR95 / higher shift AUROC wins; paired differences (setting minus "
        "baseline) with a 95% bootstrap interval.",
        "",
        "| setting | FPR95 [95% CI] | AUROC | return | shift AUROC (mean of 7) [95% CI] | "
        "FPR95 wins / losses, paired diff | shift AUROC wins / losses, paired diff |",
        "|---|---|---|---|---|---|---|",
    ]
    for label in labels:
        sel = [by[label][s] for s in a.seeds]
        base = [by[BASELINE][s] for s in a.seeds]
        if label == BASELINE:
            vs_f = vs_s = "-"
        else:
            df = np.array([r["fpr95"] - b["fpr95"] for r, b in zip(sel, base, strict=True)])
            ds = np.array([shift_mean(r) - shift_mean(b) for r, b in zip(sel, base, strict=True)])
            vs_f = f"{int((df < 0).sum())} / {int((df > 0).sum())}, {ci(df)}"
            vs_s = f"{int((ds > 0).sum())} / {int((ds < 0).sum())}, {ci(ds)}"
        lines.append(
            f"| {label} | {ci([r['fpr95'] for r in sel])} | "
            f"{np.mean([r['auroc'] for r in sel]):.4f} | "
            f"{np.mean([r['eval_return'] for r in sel]):.1f} | "
            f"{ci([shift_mean(r) for r in sel])} | {vs_f} | {vs_s} |"
        )
    lines += ["", "Per scenario (mean shift AUROC over seeds):", "",
              "| setting | " + " | ".join(scenarios) + " |",
              "|---" * (len(scenarios) + 1) + "|"]  # fmt: skip
    for label in labels:
        cells = [f"{np.nanmean([by[label][s]['shifts'][sc] for s in a.seeds]):.3f}"
                 for sc in scenarios]  # fmt: skip
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    emit("\n".join(lines) + "\n", a.out or f"docs/results/ood-sources-{a.env}.md")


if __name__ == "__main__":
    main()

"""The paper's Figure 1 on the chain world: Q(s, 0), Q(s, 1) and the energy over positions.

    python benchmarks/figure1_chain.py --seed 0 --steps 100000

Trains vanilla DQN, the bootstrapped ensemble and ours (energy-regularised DQN) with the same
seed and budget, plots their Q-values and energies over positions -10..16 with the
in-distribution range 0..6 shaded, and prints the largest |Q_ours - Q_dqn| over the
in-distribution states 1..5, both against Q*, and the largest energy of ours on the OOD
integer positions (-10..-1, 7..16) against E_out.
"""

from __future__ import annotations

import argparse
import json
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

METHODS = {"dqn": "DQN", "ensemble": "Ensemble (10 NNs)", "energy-dqn": "Ours"}
GRID = np.round(np.arange(-10.0, 16.0001, 0.1), 4)


def run(args: tuple[str, int, int]) -> dict:
    algo, seed, steps = args
    import torch

    from uaq_monitor.train import train
    from uaq_monitor.train.config import preset
    from uaq_monitor.train.networks import EnsembleQNetwork

    r = train(preset(algo, "uaq/Chain-v0", seed=seed, total_steps=steps))
    x = torch.tensor(GRID, dtype=torch.float32).view(-1, 1)
    with torch.no_grad():
        raw = r.q_net(x)
        members = raw if isinstance(r.q_net, EnsembleQNetwork) else raw.unsqueeze(1)
        q = members.mean(dim=1)
    return {
        "algo": algo,
        "q": q.numpy().tolist(),
        "q_std": members.std(dim=1, unbiased=False).numpy().tolist(),
        "energy": torch.logsumexp(q, dim=1).numpy().tolist(),
        "eval_return": r.eval_return,
        "gamma": r.config.gamma,
        "e_out": r.config.e_out,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--steps", type=int, default=100_000)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--out", default="docs/results/figure1-chain.png")
    a = ap.parse_args()

    with ProcessPoolExecutor(max_workers=a.jobs) as pool:
        res = {r["algo"]: r for r in pool.map(run, [(m, a.seed, a.steps) for m in METHODS])}

    from uaq_monitor.envs.chain import optimal_q

    id_pos = np.arange(1, 6)
    at = np.searchsorted(GRID, id_pos)
    q_star = optimal_q(id_pos, res["dqn"]["gamma"])
    q = {m: np.asarray(r["q"]) for m, r in res.items()}
    ood_pos = np.concatenate([np.arange(-10, 0), np.arange(7, 17)])
    ood_at = np.searchsorted(GRID, ood_pos)
    e_ours = np.asarray(res["energy-dqn"]["energy"])
    summary = {
        "seed": a.seed,
        "steps": a.steps,
        "max_abs_q_ours_minus_dqn_id": float(np.abs(q["energy-dqn"][at] - q["dqn"][at]).max()),
        "max_abs_q_dqn_minus_qstar_id": float(np.abs(q["dqn"][at] - q_star).max()),
        "max_abs_q_ours_minus_qstar_id": float(np.abs(q["energy-dqn"][at] - q_star).max()),
        "max_ood_energy_ours": float(e_ours[ood_at].max()),
        "max_ood_energy_dqn": float(np.asarray(res["dqn"]["energy"])[ood_at].max()),
        "min_id_energy_ours": float(e_ours[at].min()),
        "e_out": res["energy-dqn"]["e_out"],
        "eval_return": {m: r["eval_return"] for m, r in res.items()},
    }

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(15, 4.2))
    panels = [("Q(s, 0): left", 0), ("Q(s, 1): right", 1), ("energy logsumexp_a Q(s, a)", None)]
    for ax, (title, a_idx) in zip(axes, panels, strict=True):
        for m, label in METHODS.items():
            y = np.asarray(res[m]["energy"]) if a_idx is None else q[m][:, a_idx]
            (line,) = ax.plot(GRID, y, label=label)
            if m == "ensemble" and a_idx is not None:
                s = np.asarray(res[m]["q_std"])[:, a_idx]
                ax.fill_between(GRID, y - s, y + s, color=line.get_color(), alpha=0.2)
        if a_idx is not None:
            ax.plot(id_pos, q_star[:, a_idx], "k.", label="Q*")
        else:
            ax.axhline(summary["e_out"], color="k", ls=":", label="E_out")
        ax.axvspan(0, 6, color="grey", alpha=0.15, label="in-distribution 0..6")
        ax.set_title(title)
        ax.set_xlabel("position s")
    axes[0].legend(fontsize=8)
    axes[2].legend(fontsize=8)
    fig.suptitle(f"Chain world, {a.steps:,} steps, seed {a.seed}")
    fig.tight_layout()
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    out.with_suffix(".json").write_text(json.dumps(summary, indent=2))
    print(json.dumps(summary, indent=2))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()

"""The paper's ablations (Tables 4, 5, 8) on CartPole, and the OOD batch size, for Ours (DQN).

    python benchmarks/ablations_cartpole.py --env CartPole-v0 --seeds 0 1 2 3 4 --jobs 2

Each setting changes one thing of Ours (DQN) (lambda 0.01, E_out 0, Gaussian OOD states as
large as the replay batch): E_out in {-10, -5, 0, 5, 10} (Table 4), lambda in {0.001, 0.01,
0.1, 0.5} (Table 5), the OOD batch as a fraction of the replay batch in {1/4, 1/2, 1} (not in
the paper: it sets the regulariser's cost), Gaussian vs uniform OOD noise with the same std
(Table 8). Same training budget, seeds, ID and test states as `table11.py`; the default
setting's runs are shared with it (same cache). Reports mean FPR95 with a 95% bootstrap
interval over seeds, AUROC, return, and each setting against the default seed by seed.
"""

from __future__ import annotations

import json
import shlex
import sys
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np
from report import emit, runs_parser
from table11 import bootstrap_ci, inside_box

DEFAULT = {}
#: (table, label, overrides of Ours (DQN))
SETTINGS = [
    *[("E_out (Table 4)", f"E_out = {e}", {"e_out": float(e)}) for e in (-10, -5, 0, 5, 10)],
    *[("lambda (Table 5)", f"lambda = {w}", {"reg_weight": w}) for w in (0.001, 0.01, 0.1, 0.5)],
    *[("OOD batch / replay batch", f"{f}", {"ood_fraction": f}) for f in (0.25, 0.5, 1.0)],
    *[("OOD noise (Table 8)", n, {"ood_source": n}) for n in ("gaussian", "uniform")],
]
#: The defaults of Ours (DQN): a setting equal to them is the default run.
OURS = {"e_out": 0.0, "reg_weight": 0.01, "ood_fraction": 1.0, "ood_source": "gaussian"}


def key(overrides: dict) -> str:
    changed = {k: v for k, v in overrides.items() if OURS.get(k) != v}
    return "-".join(f"{k}={v}" for k, v in sorted(changed.items())) or "default"


def run_one(args: tuple) -> dict:
    overrides, env_id, seed, steps, cache = args
    k = key(overrides)
    # the default setting is table11.py's Ours (DQN) run: one cache for both
    path = (Path(cache).parent / "table11" / env_id / f"energy-dqn-s{seed}-{steps}.json"
            if k == "default" else Path(cache) / env_id / f"{k}-s{seed}-{steps}.json")  # fmt: skip
    if path.is_file():
        return {**json.loads(path.read_text()), "setting": k}
    from uaq_monitor.envs.ood_states import draw_ood_states
    from uaq_monitor.evaluation.detection import evaluate_detection
    from uaq_monitor.train import train
    from uaq_monitor.train.config import preset

    changed = {k2: v for k2, v in overrides.items() if OURS.get(k2) != v}
    result = train(preset("energy-dqn", env_id, seed=seed, total_steps=steps, **changed))
    row = evaluate_detection(result)
    row["ood_inside_id_box"] = inside_box(
        draw_ood_states(row["ood_set"], row["n_ood"], row["ood_seed"]), result.evaluation.states
    )
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(row, indent=2))
    print(f"  {k:24s} seed {seed}: FPR95 {row['fpr95']:.4f} AUROC {row['auroc']:.4f} "
          f"return {row['eval_return']:.1f}", flush=True)  # fmt: skip
    return {**row, "setting": k}


def main() -> None:
    ap = runs_parser(__doc__, "ablations")
    tables = sorted({t for t, _, _ in SETTINGS})
    ap.add_argument("--tables", nargs="+", default=None, choices=tables,
                    help="only these ablations (default: all)")  # fmt: skip
    ap.add_argument("--only", nargs="+", default=None, choices=[label for _, label, _ in SETTINGS],
                    help="only these settings (with the default beside them)")  # fmt: skip
    a = ap.parse_args()
    settings = [x for x in SETTINGS if a.tables is None or x[0] in a.tables]
    if a.only is not None:  # those settings, and the default in their tables
        tables_of = {t for t, label, _ in settings if label in a.only}
        settings = [x for x in settings if x[1] in a.only
                    or (x[0] in tables_of and key(x[2]) == "default")]  # fmt: skip
    unique = {key(o): o for _, _, o in settings}
    unique.setdefault("default", {})
    jobs = [(o, a.env, s, a.steps, a.runs_dir) for o in unique.values() for s in a.seeds]
    with ProcessPoolExecutor(max_workers=a.jobs) as pool:
        rows = list(pool.map(run_one, jobs))
    by = {}
    for r in rows:
        by.setdefault(r["setting"], {})[r["seed"]] = r
    base = by["default"]
    lines = [
        f"# Ablations of Ours (DQN) on {a.env}, {a.steps:,} steps, seeds {a.seeds}",
        "",
        f"Produced by `python benchmarks/ablations_cartpole.py {shlex.join(sys.argv[1:])}`. "
        "ID and test states as in table11.py (the paper's test states c * (1, 1, 1, 1)). "
        "The default (lambda 0.01, E_out 0, Gaussian OOD states, as many as the replay "
        "batch) is marked *. Against the default: seeds where the setting's FPR95 is lower / "
        "higher, and the mean paired difference with a 95% bootstrap interval.",
    ]
    current = None
    for table, label, overrides in settings:
        if table != current:
            lines += ["", f"## {table}", "", "| setting | mean FPR95 [95% CI] | mean AUROC "
                      "| return | vs default: lower / higher | mean difference [95% CI] |",
                      "|---|---|---|---|---|---|"]  # fmt: skip
            current = table
        k = key(overrides)
        sel = by[k]
        f95 = [sel[s]["fpr95"] for s in a.seeds]
        lo, hi = bootstrap_ci(f95)
        mark = " *" if k == "default" else ""
        if k == "default":
            vs = "-"
            diff = "-"
        else:
            d = np.array([sel[s]["fpr95"] - base[s]["fpr95"] for s in a.seeds])
            dlo, dhi = bootstrap_ci(d)
            vs = f"{int((d < 0).sum())} / {int((d > 0).sum())}"
            diff = f"{d.mean():+.4f} [{dlo:+.4f}, {dhi:+.4f}]"
        lines.append(
            f"| {label}{mark} | {np.mean(f95):.4f} [{lo:.4f}, {hi:.4f}] | "
            f"{np.mean([sel[s]['auroc'] for s in a.seeds]):.4f} | "
            f"{np.mean([sel[s]['eval_return'] for s in a.seeds]):.1f} | {vs} | {diff} |"
        )
    emit("\n".join(lines) + "\n", a.out or f"docs/results/ablations-{a.env}.md")


if __name__ == "__main__":
    main()

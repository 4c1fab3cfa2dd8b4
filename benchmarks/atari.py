"""Atari: the paper's Table 1 (cross-game OOD detection) and Table 2 (returns) at a stated budget.

    python benchmarks/atari.py --games Pong Breakout --methods dqn energy-dqn \\
        --steps 200000 --learning-starts 20000 --seeds 0 --resume
    python benchmarks/atari.py --ood-sets-only          # (re)build the cross-game OOD sets
    python benchmarks/atari.py ... --ray local          # each run a Ray task (or --ray ADDRESS)

Each (game, method, seed) run trains with the paper's Table 3 Atari settings (``preset``), only
``total_steps`` and ``learning_starts`` set here, and saves its whole state every
``--checkpoint-every`` env steps under ``CACHE/runs/``; ``--resume`` continues a run cut off
there, and a finished run (its ``result.json``) is reused. Methods: dqn, energy-dqn (Ours),
qrdqn, energy-qrdqn, ensemble; the score is the energy ``logsumexp_a Q`` (the ensemble:
``-Var_k Q_k(s, a_max)``).

In-distribution states: the states of ``--eval-episodes`` greedy evaluation episodes
(whole games, raw score, :func:`uaq_monitor.envs.atari.make_eval_env`), at most ``--n-id`` of
them (a seeded subsample). OOD states for ID game g: for each other game, ``--n-ood`` frame
stacks of uniformly random play (every 4th state, seed ``OOD_SEED``), saved as compressed uint8
``.npz`` under ``CACHE/ood/`` and rebuilt from the seed when missing. Writes
``docs/results/atari-table1.md`` (FPR95 / AUROC per (ID, OOD) pair, the paper's numbers beside)
and ``docs/results/atari-table2.md`` (returns).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from report import emit

from uaq_monitor.evaluation.atari import CACHE, LABEL, ood_set, run_on_ray, run_one, tables


def main() -> None:
    from uaq_monitor.envs.atari import GAMES

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--games", nargs="+", default=["Pong", "Breakout"], choices=GAMES)
    ap.add_argument(
        "--ood-games",
        nargs="+",
        default=list(GAMES),
        choices=GAMES,
        help="games whose states are the OOD sets (default: all five)",
    )
    ap.add_argument("--methods", nargs="+", default=["dqn", "energy-dqn"], choices=list(LABEL))
    ap.add_argument("--steps", type=int, default=200_000)
    ap.add_argument("--learning-starts", type=int, default=20_000)
    ap.add_argument("--seeds", nargs="+", type=int, default=[0])
    ap.add_argument("--checkpoint-every", type=int, default=25_000)
    ap.add_argument("--eval-episodes", type=int, default=10)
    ap.add_argument("--n-id", type=int, default=5000)
    ap.add_argument("--n-ood", type=int, default=2000)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--resume", action="store_true", help="continue runs cut off in the cache")
    ap.add_argument("--ray", default=None, help="'local' or a Ray cluster address")
    ap.add_argument("--cache", default=str(CACHE))
    ap.add_argument("--ood-sets-only", action="store_true", help="only (re)build the OOD sets")
    ap.add_argument("--out-dir", default="docs/results")
    args = ap.parse_args()

    cache = Path(args.cache)
    if args.ood_sets_only:
        for g in args.ood_games:
            t = time.perf_counter()
            s = ood_set(g, args.n_ood, cache=cache)
            print(f"{g}: {s.shape} in {time.perf_counter() - t:.1f} s")
        return
    jobs = [(g, a, s) for g in args.games for a in args.methods for s in args.seeds]
    kwargs = dict(
        steps=args.steps,
        learning_starts=args.learning_starts,
        checkpoint_every=args.checkpoint_every,
        eval_episodes=args.eval_episodes,
        n_id=args.n_id,
        n_ood=args.n_ood,
        games=args.ood_games,
        device=args.device,
        resume=args.resume,
        cache=str(cache),
    )
    if args.ray:
        rows = run_on_ray(args.ray, jobs, kwargs, gpu=args.device.startswith("cuda"))
    else:
        rows = [run_one(g, a, s, **kwargs) for g, a, s in jobs]
    command = "python benchmarks/atari.py " + " ".join(
        [f"--games {' '.join(args.games)}", f"--methods {' '.join(args.methods)}",
         f"--steps {args.steps}", f"--learning-starts {args.learning_starts}",
         f"--seeds {' '.join(map(str, args.seeds))}"]
    )  # fmt: skip
    t1, t2 = tables(rows, args.games, args.ood_games, args.methods, args.steps,
                    args.learning_starts, args.seeds, command)  # fmt: skip
    emit(t1, str(Path(args.out_dir) / "atari-table1.md"))
    emit(t2, str(Path(args.out_dir) / "atari-table2.md"))


if __name__ == "__main__":
    main()

"""The Atari benchmark's runs and tables (the paper's Tables 1, 2, 9 and 10); the command line is
``benchmarks/atari.py``.

A run is one (game, method, seed): :func:`run_one` trains it with the paper's Table 3 Atari
settings (``preset``; only ``total_steps``, ``learning_starts`` and the device set here), saving
its whole state every ``checkpoint_every`` env steps under ``CACHE/runs/`` so that a run cut off
resumes, then evaluates it: in-distribution states are those of greedy evaluation episodes
(whole games, :func:`uaq_monitor.envs.atari.make_eval_env`), OOD states are random play of the
other games (:func:`ood_set`, cached as compressed uint8 ``.npz``). A finished run's
``result.json`` is reused. :func:`run_on_ray` runs the same function as Ray tasks.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable
from functools import partial
from pathlib import Path

import numpy as np

CACHE = Path(os.environ.get("UAQ_CACHE", Path.home() / ".cache" / "uaq-monitor")) / "atari"
OOD_SEED = 424_242
PAPER_STEPS = 10_000_000
LABEL = {
    "dqn": "DQN",
    "energy-dqn": "Ours (DQN)",
    "qrdqn": "QR-DQN",
    "energy-qrdqn": "Ours (QR-DQN)",
    "ensemble": "Ensemble (10 heads)",
}

# The paper's Table 1 (FPR95 %, AUROC %) per ID game, in the order of the other games.
_T1 = {
    "Pong": {
        "dqn": [(97.57, 30.29), (56.50, 81.50), (49.21, 92.26), (99.57, 3.72)],
        "energy-dqn": [(0.00, 100.00), (0.14, 99.92), (0.00, 100.00), (0.00, 100.00)],
        "ensemble": [(0.00, 99.94), (0.03, 99.89), (0.00, 100.00), (0.00, 100.00)],
    },
    "Breakout": {
        "dqn": [(100.00, 24.85), (99.85, 30.84), (100.00, 27.19), (100.00, 34.98)],
        "energy-dqn": [(0.15, 99.99), (0.15, 99.99), (0.00, 100.00), (2.91, 98.28)],
        "ensemble": [(99.76, 74.04), (23.68, 96.09), (30.20, 94.87), (59.54, 91.85)],
    },
    "Seaquest": {
        "dqn": [(100.00, 94.79), (77.31, 93.42), (95.94, 82.89), (99.81, 54.21)],
        "energy-dqn": [(0.00, 100.00)] * 4,
        "ensemble": [(0.00, 99.82), (0.00, 99.85), (0.03, 99.68), (0.00, 99.85)],
    },
    "Qbert": {
        "dqn": [(92.62, 89.43), (94.53, 37.09), (99.85, 25.76), (99.90, 0.71)],
        "energy-dqn": [(0.00, 100.00)] * 4,
        "ensemble": [(99.97, 50.30), (72.30, 70.76), (94.91, 56.80), (90.28, 66.58)],
    },
    "RoadRunner": {
        "dqn": [(100.00, 88.90), (99.99, 88.59), (100.00, 87.54), (100.00, 88.69)],
        "energy-dqn": [(0.00, 100.00)] * 4,
        "ensemble": [(23.08, 95.98), (0.08, 99.92), (14.18, 96.85), (0.35, 99.72)],
    },
}
# The paper's Tables 2 and 10: final return, mean +- std over 10 evaluations.
PAPER_RETURNS = {
    "dqn": {"Pong": "20.8 ± 0.4", "Breakout": "350.0 ± 51.0", "Seaquest": "2056.0 ± 601.0",
            "Qbert": "9950.0 ± 4807.5", "RoadRunner": "37070.0 ± 5256.8"},
    "energy-dqn": {"Pong": "20.7 ± 0.8", "Breakout": "377.8 ± 20.1",
                   "Seaquest": "2816.0 ± 621.8", "Qbert": "9496.0 ± 5061.3",
                   "RoadRunner": "40600.0 ± 8881.8"},
    "qrdqn": {"Pong": "20.2 ± 1.2", "Breakout": "412.4 ± 159.4", "Seaquest": "2580.0 ± 26.9",
              "Qbert": "14682.0 ± 479.2", "RoadRunner": "43150.0 ± 7636.1"},
    "energy-qrdqn": {"Pong": "20.4 ± 0.9", "Breakout": "406.5 ± 32.3",
                     "Seaquest": "5060.0 ± 392.9", "Qbert": "14965.0 ± 53.6",
                     "RoadRunner": "47930.0 ± 7870.0"},
}  # fmt: skip


def paper_pair(id_game: str, algo: str, ood_game: str) -> tuple[float, float] | None:
    from uaq_monitor.envs.atari import GAMES

    rows = _T1.get(id_game, {}).get(algo)
    if rows is None or ood_game not in GAMES or id_game not in GAMES:
        return None
    others = [g for g in GAMES if g != id_game]
    return rows[others.index(ood_game)]


def ood_set(game: str, n: int, seed: int = OOD_SEED, cache: Path = CACHE) -> np.ndarray:
    """The cached random-play states of ``game`` (built and saved when missing)."""
    from uaq_monitor.envs.atari import game_env_id, random_policy_states

    path = cache / "ood" / f"{game}-n{n}-seed{seed}.npz"
    if path.is_file():
        with np.load(path, allow_pickle=False) as f:
            return f["states"]
    states = random_policy_states(game_env_id(game), n, seed)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp.npz")
    np.savez_compressed(tmp, states=states)
    tmp.replace(path)
    return states


def cross_game_report(
    score: Callable[[np.ndarray], np.ndarray],
    id_states: np.ndarray,
    game: str,
    *,
    games: list[str] | tuple[str, ...] | None = None,
    n_ood: int = 2000,
    cache: Path = CACHE,
) -> list[dict]:
    """Detection of ``game``'s ID states against random play of each other game (the paper's
    Table 1 protocol): one row per OOD game with FPR95, AUROC and AUPR-In. ``score`` maps
    frame stacks [n, 4, 84, 84] to scores, higher = in-distribution."""
    from uaq_monitor.envs.atari import GAMES
    from uaq_monitor.runtime.metrics import detection_metrics

    id_scores = score(id_states)
    rows = []
    for other in games or GAMES:
        if other == game:
            continue
        m = detection_metrics(id_scores, score(ood_set(other, n_ood, cache=cache)))
        rows.append({"ood_game": other, "ood_set": f"{other} (random play)", "n_ood": n_ood,
                     **m.to_dict()})  # fmt: skip
    return rows


def run_key(
    game: str, algo: str, seed: int, steps: int, learning_starts: int, tag: str = ""
) -> str:
    return f"{game}-{algo}-s{seed}-{steps}-ls{learning_starts}" + (f"-{tag}" if tag else "")


def run_config(
    game: str,
    algo: str,
    seed: int,
    *,
    steps: int,
    learning_starts: int,
    checkpoint_every: int = 25_000,
    eval_episodes: int = 10,
    device: str = "cpu",
    overrides: dict | None = None,
):
    """The TrainConfig of one run: the paper's Table 3 Atari preset with only the budget, the
    checkpoint interval and the device set here (the one home of a run's settings: the
    benchmark and ``scripts/build_models.py`` resume each other's runs with it), and
    ``overrides`` (an ablation's settings) last."""
    from uaq_monitor.envs.atari import game_env_id
    from uaq_monitor.train.config import preset

    return preset(algo, game_env_id(game), seed=seed, total_steps=steps,
                  learning_starts=learning_starts, eval_episodes=eval_episodes,
                  checkpoint_every=checkpoint_every, log_interval=5000,
                  device=device, **(overrides or {}))  # fmt: skip


def run_dir(game: str, algo: str, seed: int, steps: int, learning_starts: int,
            cache: Path = CACHE, tag: str = "") -> Path:  # fmt: skip
    """A run's folder; ``tag`` names an ablation's setting (its overrides)."""
    return Path(cache) / "runs" / run_key(game, algo, seed, steps, learning_starts, tag)


def id_subsample(states: np.ndarray, n: int, seed: int) -> np.ndarray:
    """At most ``n`` of the ID states, a seeded subsample in visit order."""
    if len(states) <= n:
        return states
    return states[np.sort(np.random.default_rng(seed).choice(len(states), n, replace=False))]


def run_one(
    game: str,
    algo: str,
    seed: int,
    *,
    steps: int,
    learning_starts: int,
    checkpoint_every: int,
    eval_episodes: int,
    n_id: int,
    n_ood: int,
    games: list[str],
    device: str = "cpu",
    resume: bool = True,
    cache: str = str(CACHE),
    overrides: dict | None = None,
    tag: str = "",
) -> dict:
    """Train (or resume, or reuse) one run and evaluate it; returns its result row.
    ``overrides`` / ``tag``: an ablation's settings and the name its runs are cached under."""
    import torch

    from uaq_monitor.envs.rollouts import EVAL_SEED_OFFSET, rollout
    from uaq_monitor.train import train
    from uaq_monitor.train.checkpoint import load_checkpoint
    from uaq_monitor.train.networks import greedy_policy, ood_score

    cache_dir = Path(cache)
    out = run_dir(game, algo, seed, steps, learning_starts, cache_dir, tag)
    done = out / "result.json"
    if done.is_file():
        return json.loads(done.read_text())
    torch.set_num_threads(1)
    config = run_config(game, algo, seed, steps=steps, learning_starts=learning_starts,
                        checkpoint_every=checkpoint_every, eval_episodes=eval_episodes,
                        device=device, overrides=overrides)  # fmt: skip
    if (out / "config.json").is_file():  # trained, not yet evaluated
        _, q_net, meta = load_checkpoint(out)
        evaluation = rollout(greedy_policy(q_net), config.env_id, eval_episodes,
                             seed=EVAL_SEED_OFFSET + seed)  # fmt: skip
        train_time = meta.get("train_time_s")
    else:
        result = train(config, out, progress=True, resume=resume)
        q_net, evaluation, train_time = result.q_net, result.evaluation, result.train_time_s
    states = id_subsample(evaluation.states, n_id, seed)
    score = partial(ood_score, q_net, batch_size=256)
    report = cross_game_report(score, states, game, games=games, n_ood=n_ood, cache=cache_dir)
    pairs = {r["ood_game"]: {"fpr95": r["fpr95"], "auroc": r["auroc"]} for r in report}
    row = {
        "game": game,
        "algo": algo,
        "seed": seed,
        "steps": steps,
        "learning_starts": learning_starts,
        "returns": evaluation.returns,
        "eval_seeds": evaluation.seeds,
        "n_id": int(len(states)),
        "n_ood": n_ood,
        "pairs": pairs,
        "train_time_s": train_time,
        **({"tag": tag, "overrides": overrides} if tag else {}),
    }
    done.write_text(json.dumps(row, indent=2))
    return row


def tables(rows: list[dict], games: list[str], ood_games: list[str], methods: list[str],
           steps: int, learning_starts: int, seeds: list[int],
           command: str) -> tuple[str, str]:  # fmt: skip
    frac = steps / PAPER_STEPS
    title = (
        f"{steps:,} env steps per run ({frac:.1%} of the paper's 10M), learning_starts "
        f"{learning_starts:,} (paper: 100,000), seeds {', '.join(map(str, seeds))}"
    )
    t1 = [
        f"# Atari cross-game OOD detection (Table 1) at {title}",
        "",
        f"Produced by `{command}`. ID states: greedy evaluation episodes (whole games); OOD "
        "states: random play of each other game (`benchmarks/atari.py`'s docstring). Cells: "
        "FPR95 % / AUROC % (mean over seeds); *paper*: the paper's Table 1 at 10M steps.",
        "",
    ]
    by = {(r["game"], r["algo"]): [] for r in rows}
    for r in rows:
        by[(r["game"], r["algo"])].append(r)
    for game in games:
        others = [g for g in ood_games if g != game]
        t1 += [f"## ID: {game}", "", "| method | " + " | ".join(others) + " |",
               "|---" * (len(others) + 1) + "|"]  # fmt: skip
        for algo in methods:
            runs = by.get((game, algo), [])
            if runs:
                cells = []
                for o in others:
                    f = np.mean([100 * r["pairs"][o]["fpr95"] for r in runs])
                    a = np.mean([100 * r["pairs"][o]["auroc"] for r in runs])
                    cells.append(f"{f:.2f} / {a:.2f}")
                t1.append(f"| {LABEL[algo]} | " + " | ".join(cells) + " |")
            paper = [paper_pair(game, algo, o) for o in others]
            if all(p is not None for p in paper):
                cells = [f"{p[0]:.2f} / {p[1]:.2f}" for p in paper]
                t1.append(f"| *paper {LABEL[algo]}* | " + " | ".join(cells) + " |")
        t1.append("")
    t2 = [
        f"# Atari returns (Tables 2 and 10) at {title}",
        "",
        f"Produced by `{command}`. Raw game score of greedy evaluation episodes (whole games, "
        "at most 27,000 agent steps): mean ± std over episodes, pooled over seeds; "
        "*paper*: 10M steps, 10 evaluations.",
        "",
        "| method | " + " | ".join(games) + " |",
        "|---" * (len(games) + 1) + "|",
    ]
    for algo in methods:
        cells = []
        for game in games:
            rets = [x for r in by.get((game, algo), []) for x in r["returns"]]
            cells.append(f"{np.mean(rets):.1f} ± {np.std(rets):.1f}" if rets else "-")
        t2.append(f"| {LABEL[algo]} | " + " | ".join(cells) + " |")
        if algo in PAPER_RETURNS:
            cells = [PAPER_RETURNS[algo].get(g, "-") for g in games]
            t2.append(f"| *paper {LABEL[algo]}* | " + " | ".join(cells) + " |")
    hours = sum(r["train_time_s"] or 0 for r in rows) / 3600
    t2 += ["", f"Training time, all runs: {hours:.1f} h (one torch thread per run)."]
    return "\n".join(t1) + "\n", "\n".join(t2) + "\n"


def run_on_ray(address: str, jobs: list[tuple], kwargs: dict, *, gpu: bool) -> list[dict]:
    """Each (game, method, seed) run as a Ray task (one CPU, and one GPU with ``gpu``)."""
    from uaq_monitor.errors import require

    ray = require("ray", "cluster")
    if address == "local":
        ray.init(include_dashboard=False)
    else:
        ray.init(address=address)
    task = ray.remote(num_cpus=1, num_gpus=1 if gpu else 0)(run_one)
    try:
        return ray.get([task.remote(g, a, s, **kwargs) for g, a, s in jobs])
    finally:
        ray.shutdown()

"""Where an unfinished Atari run stands: its online network at the last resume state, read
without touching the run, played and scored with the paper's Table 1 protocol.

    python benchmarks/atari_progress.py --game Pong --method energy-dqn --steps 1000000

Reads ``<cache>/runs/<game>-<method>-s<seed>-<steps>-ls<learning_starts>/resume`` (what
``benchmarks/atari.py --resume --checkpoint-every N`` writes; the run may go on training
meanwhile), plays --episodes greedy whole games (seeds 1000.., as the benchmark's
evaluation), and scores at most 5,000 of their states against 2,000 frame stacks of random
play of each other game (the cached OOD sets of ``benchmarks/atari.py``). Prints the step the
state was saved at, the return, and FPR95 / AUROC per OOD game.
"""

from __future__ import annotations

import argparse
import json
from functools import partial
from pathlib import Path

import numpy as np
from report import emit


def main() -> None:
    from safetensors.torch import load_file

    from uaq_monitor.envs.atari import GAMES, game_env_id
    from uaq_monitor.envs.rollouts import EVAL_SEED_OFFSET, rollout
    from uaq_monitor.evaluation.atari import CACHE, cross_game_report, id_subsample, run_dir
    from uaq_monitor.train.config import TrainConfig
    from uaq_monitor.train.networks import build_q_network, greedy_policy, ood_score

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--game", default="Pong")
    ap.add_argument("--method", default="energy-dqn")
    ap.add_argument("--steps", type=int, default=1_000_000, help="the run's budget")
    ap.add_argument("--learning-starts", type=int, default=20_000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--episodes", type=int, default=3)
    ap.add_argument("--n-id", type=int, default=5000)
    ap.add_argument("--n-ood", type=int, default=2000)
    ap.add_argument("--cache", default=str(CACHE))
    ap.add_argument("--out", default=None, help="default: print only")
    a = ap.parse_args()
    import torch

    torch.set_num_threads(1)
    out = run_dir(a.game, a.method, a.seed, a.steps, a.learning_starts, Path(a.cache))
    state = json.loads((out / "resume" / "state.json").read_text())
    config = TrainConfig.from_dict(state["config"])
    env_id = game_env_id(a.game)
    q_net = build_q_network(config, (4, 84, 84), np.dtype(np.uint8), _n_actions(env_id))
    tensors = load_file(str(out / "resume" / "state.safetensors"))
    q_net.load_state_dict({k[len("online."):]: v for k, v in tensors.items()
                           if k.startswith("online.")}, strict=True)  # fmt: skip
    q_net.eval()
    step = state["counters"]["step"]
    evaluation = rollout(greedy_policy(q_net), env_id, a.episodes,
                         seed=EVAL_SEED_OFFSET + a.seed)  # fmt: skip
    states = id_subsample(evaluation.states, a.n_id, a.seed)
    score = partial(ood_score, q_net, batch_size=256)
    rows = cross_game_report(score, states, a.game, games=GAMES, n_ood=a.n_ood,
                             cache=Path(a.cache))  # fmt: skip
    returns = np.asarray(evaluation.returns, float)
    lines = [
        f"# {a.method} on {a.game}: the resume state at {step:,} env steps of {a.steps:,}",
        "",
        f"Produced by `python benchmarks/atari_progress.py --game {a.game} --method {a.method} "
        f"--steps {a.steps} --learning-starts {a.learning_starts} --seed {a.seed} --episodes "
        f"{a.episodes}`. Return over {a.episodes} greedy games (seeds "
        f"{EVAL_SEED_OFFSET + a.seed}..): {returns.mean():.1f} ± {returns.std():.1f} "
        f"({', '.join(f'{r:g}' for r in returns)}); {len(states)} ID states.",
        "",
        "| OOD game (random play) | FPR95 | AUROC |",
        "|---|---|---|",
        *[f"| {r['ood_game']} | {r['fpr95']:.4f} | {r['auroc']:.4f} |" for r in rows],
    ]
    text = "\n".join(lines) + "\n"
    if a.out:
        emit(text, a.out)
    else:
        print(text)


def _n_actions(env_id: str) -> int:
    from uaq_monitor.envs import make_env

    env = make_env(env_id)
    try:
        return int(env.action_space.n)
    finally:
        env.close()


if __name__ == "__main__":
    main()

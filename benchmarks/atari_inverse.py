"""The inverse-dynamics score on an Atari game's in-game shifts, step by step and over windows:
does it see sticky actions, which the energy and the frames' change score barely see?

    python benchmarks/atari_inverse.py --agent pong-energy-dqn --game PongNoFrameskip-v4

The monitor's inverse-dynamics model (``uaq_monitor.train.inverse``: which of the game's
actions was executed, from two consecutive frame stacks) fit on ``--transitions`` steps of
the agent playing with ``--random`` of its actions drawn uniformly (seeds from
``DATA_SEED``; games of at most 3,000 steps). The alarm reads ``log p``; here, as the
probe this script was first, the score of a step is ``-log p(requested action | frames)``:
high where the frames say another
action was executed than the one the agent asked for (sticky actions repeat the previous
one). Then the agent plays greedily, ``--games`` nominal games and as many of each shift of
``uaq_monitor.envs.atari_shifts`` (seeds from ``TEST_SEED``, at most ``--steps`` steps a game,
frame faults from step ``--onset``): per-step AUROC of the score (the shifted steps against the
nominal games' steps; one-sided, high = shifted), the same over ``--window``-step means, and
the per-game means of the score. Writes ``docs/results/atari-inverse-<game>.md``.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch
from report import emit

from uaq_monitor.evaluation.calibrate import FRAME_FIT_EPSILON, FRAME_FIT_TRANSITIONS
from uaq_monitor.train.inverse import EPOCHS, last_frames

DATA_SEED, TEST_SEED = 0, 90_000


def play(guard, env, seed: int, steps: int, random_share: float, rng):
    """(the kept frames of s_t and of s_t+1 [n, 2, 84, 84] uint8; the actions asked)."""
    obs, _ = env.reset(seed=seed)
    frames, nexts, actions = [], [], []
    for _ in range(steps):
        a = int(guard.decide(obs).requested_action)
        if random_share and rng.random() < random_share:
            a = int(rng.integers(env.action_space.n))
        nxt, _, term, trunc, _ = env.step(a)
        frames.append(last_frames(obs))
        nexts.append(last_frames(nxt))
        actions.append(a)
        obs = nxt
        if term or trunc:
            break
    return np.array(frames), np.array(actions, np.int64), np.array(nexts)


def scores(model, frames: np.ndarray, actions: np.ndarray, nexts: np.ndarray) -> np.ndarray:
    """``-log p(action | frames)`` of each transition."""
    with torch.no_grad():
        logp = torch.log_softmax(model.logits(torch.from_numpy(frames),
                                              torch.from_numpy(nexts)), 1).numpy()  # fmt: skip
    return -logp[np.arange(len(actions)), actions]


def main() -> None:
    from sklearn.metrics import roc_auc_score

    from uaq_monitor.envs import make_env
    from uaq_monitor.envs.atari import game_name
    from uaq_monitor.envs.atari_shifts import atari_scenarios, make_atari_shifted, whole_game
    from uaq_monitor.runtime.guard import Guard
    from uaq_monitor.train.inverse import fit_inverse

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--agent", default="pong-energy-dqn", help="ONNX file or bundled name")
    ap.add_argument("--game", default="PongNoFrameskip-v4")
    ap.add_argument("--transitions", type=int, default=FRAME_FIT_TRANSITIONS)
    ap.add_argument(
        "--random", type=float, default=FRAME_FIT_EPSILON, help="share of random actions"
    )
    ap.add_argument("--epochs", type=int, default=EPOCHS)
    ap.add_argument("--games", type=int, default=6, help="games per row")
    ap.add_argument("--steps", type=int, default=1500, help="at most this many steps a game")
    ap.add_argument("--onset", type=int, default=100)
    ap.add_argument("--window", type=int, default=100)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", default=None, help="default docs/results/atari-inverse-<game>.md")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    t_start = time.perf_counter()
    game = game_name(args.game)
    guard = Guard.load(args.agent, threshold=-1e9, fallback_action=0)
    rng = np.random.default_rng(DATA_SEED)

    env = make_env(args.game)
    runs, seed = [], DATA_SEED
    while sum(len(r[1]) for r in runs) < args.transitions:
        runs.append(play(guard, env, seed, 3000, args.random, rng))
        seed += 1
    env.close()
    n_actions = int(env.action_space.n)
    data = [np.concatenate(v) for v in zip(*runs, strict=True)]
    model, record = fit_inverse(data[0], data[1], data[2], guard.artifact.obs_shape, n_actions,
                                seed=DATA_SEED, epochs=args.epochs)  # fmt: skip
    n_data = len(data[1])

    def row(name: str) -> list[np.ndarray]:
        out = []
        for i in range(args.games):
            env = (
                make_env(args.game)
                if name == "none"
                else make_atari_shifted(
                    args.game, name, 0 if whole_game(name) else args.onset, seed=TEST_SEED + i
                )
            )
            frames, actions, nexts = play(guard, env, TEST_SEED + i, args.steps, 0.0, rng)
            env.close()
            s = scores(model, frames, actions, nexts)
            out.append(s if name == "none" or whole_game(name) else s[args.onset :])
        return out

    def windows(s: np.ndarray) -> np.ndarray:
        return np.convolve(s, np.ones(args.window) / args.window, "valid")

    def auroc(neg: list[np.ndarray], pos: list[np.ndarray]) -> float:
        a, b = np.concatenate(neg), np.concatenate(pos)
        return float(roc_auc_score(np.r_[np.zeros(len(a)), np.ones(len(b))], np.r_[a, b]))

    nominal = row("none")
    lines_rows = []
    for name in atari_scenarios(args.game):
        shifted = [s for s in row(name) if len(s) > args.window]
        means = ", ".join(f"{s.mean():.2f}" for s in shifted)
        lines_rows.append(
            f"| {name} | {len(shifted)} | {auroc(nominal, shifted):.3f} | "
            f"{auroc([windows(s) for s in nominal], [windows(s) for s in shifted]):.3f} | "
            f"{means} |"
        )
    wall = time.perf_counter() - t_start
    nominal_means = ", ".join(f"{s.mean():.2f}" for s in nominal)
    lines = [
        f"# Inverse-dynamics score on {args.game}'s in-game shifts: the agent `{args.agent}`",
        "",
        f"Produced by `python benchmarks/atari_inverse.py --agent {args.agent} --game "
        f"{args.game} --transitions {args.transitions} --random {args.random} --epochs "
        f"{args.epochs} --games {args.games} --steps {args.steps} --onset {args.onset} "
        f"--window {args.window}` ({wall / 60:.1f} min). The monitor's inverse-dynamics model "
        f"(`uaq_monitor.train.inverse`) learned on {n_data} transitions with "
        f"{args.random:.0%} random actions (seeds {DATA_SEED}..; held-out accuracy "
        f"{record['heldout_accuracy']:.2f} over {n_actions} actions, log p "
        f"{record['heldout_loglik']:.2f} against a uniform guess's "
        f"{record['uniform_loglik']:.2f}); score `-log p(requested action "
        f"| frames)`. Greedy play, {args.games} games a row of at most {args.steps} steps "
        f"(seeds {TEST_SEED}..); game settings and sticky actions from the reset, frame faults "
        f"from step {args.onset} (their steps after it). AUROC one-sided (high = shifted) "
        f"against the nominal games' steps; per-game means of the score, nominal: "
        f"{nominal_means}.",
        "",
        f"| shift | games | per-step AUROC | {args.window}-step window AUROC | per-game means |",
        "|---|---|---|---|---|",
        *lines_rows,
    ]
    out = args.out or f"docs/results/atari-inverse-{game}.md"
    emit("\n".join(lines) + "\n", out)


if __name__ == "__main__":
    main()

"""Probe: does a frame-level inverse-dynamics score see Pong's in-game shifts, sticky actions
above all, which the energy and the frames' change score barely see?

    python benchmarks/atari_inverse.py --agent pong-energy-dqn --game PongNoFrameskip-v4

Not part of the monitor yet: a measurement of the part it would add. A small CNN learns which
of the game's actions was executed from two consecutive frame stacks (the last two frames of
each and their differences: 6 channels); its data are ``--transitions`` steps of the agent
playing with ``--random`` of its actions drawn uniformly (seeds from ``DATA_SEED``). The
score of a step is ``-log p(requested action | frames)``: high where the frames say another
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

DATA_SEED, TEST_SEED = 0, 90_000


def features(x):
    """The classifier's input from ``[n, 4, 84, 84]`` uint8: frames t-1, t of the first
    stack and of the next one, and the two frame differences."""
    x = x.float() / 255
    return torch.cat([x, x[:, 2:4] - x[:, 0:2]], 1)


def play(guard, env, seed: int, steps: int, random_share: float, rng):
    """(inputs [n, 4, 84, 84] uint8: the last two frames of s_t and s_t+1; actions asked)."""
    obs, _ = env.reset(seed=seed)
    xs, actions = [], []
    for _ in range(steps):
        a = int(guard.decide(obs).requested_action)
        if random_share and rng.random() < random_share:
            a = int(rng.integers(env.action_space.n))
        nxt, _, term, trunc, _ = env.step(a)
        xs.append(np.concatenate([obs[-2:], nxt[-2:]], 0))
        actions.append(a)
        obs = nxt
        if term or trunc:
            break
    return np.array(xs, np.uint8), np.array(actions, np.int64)


def fit(x: np.ndarray, y: np.ndarray, n_actions: int, epochs: int, seed: int):
    from torch import nn

    torch.manual_seed(seed)
    net = nn.Sequential(
        nn.Conv2d(6, 16, 8, 4), nn.ReLU(), nn.Conv2d(16, 32, 4, 2), nn.ReLU(),
        nn.Conv2d(32, 32, 3, 1), nn.ReLU(), nn.Flatten(), nn.Linear(32 * 7 * 7, 128), nn.ReLU(),
        nn.Linear(128, n_actions),
    )  # fmt: skip
    opt = torch.optim.Adam(net.parameters(), 3e-4)
    xt, yt = torch.from_numpy(x), torch.from_numpy(y)
    accuracy = 0.0
    for _ in range(epochs):
        hits = 0
        for idx in torch.randperm(len(x)).split(128):
            out = net(features(xt[idx]))
            loss = nn.functional.cross_entropy(out, yt[idx])
            opt.zero_grad()
            loss.backward()
            opt.step()
            hits += int((out.argmax(1) == yt[idx]).sum())
        accuracy = hits / len(x)
    return net.eval(), accuracy


def scores(net, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    with torch.no_grad():
        logp = torch.log_softmax(net(features(torch.from_numpy(x))), 1).numpy()
    return -logp[np.arange(len(y)), y]


def main() -> None:
    from sklearn.metrics import roc_auc_score

    from uaq_monitor.envs import make_env
    from uaq_monitor.envs.atari import game_name
    from uaq_monitor.envs.atari_shifts import atari_scenarios, make_atari_shifted, whole_game
    from uaq_monitor.runtime.guard import Guard

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--agent", default="pong-energy-dqn", help="ONNX file or bundled name")
    ap.add_argument("--game", default="PongNoFrameskip-v4")
    ap.add_argument("--transitions", type=int, default=40_000)
    ap.add_argument("--random", type=float, default=0.5, help="share of random actions")
    ap.add_argument("--epochs", type=int, default=8)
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
    xs, ys, seed = [], [], DATA_SEED
    while sum(len(y) for y in ys) < args.transitions:
        x, y = play(guard, env, seed, 3000, args.random, rng)
        xs.append(x)
        ys.append(y)
        seed += 1
    env.close()
    n_actions = int(env.action_space.n)
    net, accuracy = fit(np.concatenate(xs), np.concatenate(ys), n_actions, args.epochs, DATA_SEED)
    n_data = sum(len(y) for y in ys)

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
            x, y = play(guard, env, TEST_SEED + i, args.steps, 0.0, rng)
            env.close()
            s = scores(net, x, y)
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
        f"--window {args.window}` ({wall / 60:.1f} min). A probe, not a part of the monitor: "
        f"the classifier of the executed action (the script's docstring) learned on {n_data} "
        f"transitions with {args.random:.0%} random actions (seeds {DATA_SEED}..; train "
        f"accuracy {accuracy:.2f} over {n_actions} actions); score `-log p(requested action "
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

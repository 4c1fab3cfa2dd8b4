"""Atari training speed: our DQN vs Stable-Baselines3's DQN, and the regulariser's cost on the CNN.

    python benchmarks/atari_speed.py --game Pong --steps 8000 --learning-starts 2000 --threads 1

All runs use the paper's Table 3 Atari settings (Nature CNN, replay 10,000, batch 32, Adam 1e-4,
train every 4 steps, target copy every 1,000) on the same game, in this one process, with the
same torch thread count, one after another per repeat. SB3 gets its own Atari pipeline
(``make_atari_env`` + ``VecFrameStack(4)``), ours :func:`uaq_monitor.envs.make_env`; both do
the same emulator work per step. Steps/s is env steps over the wall time of the training loop
(model construction and the final evaluation excluded). Prints medians and the ratios
ours / SB3 (target >= 1.5x) and energy-regularised / vanilla wall time.
"""

from __future__ import annotations

import argparse
import statistics
import time

from report import emit

from uaq_monitor.envs.atari import game_env_id, register_atari


def settings(steps: int, learning_starts: int) -> dict:
    return dict(
        buffer_size=10_000,
        learning_rate=1e-4,
        batch_size=32,
        learning_starts=learning_starts,
        target_update_interval=1000,
        train_freq=4,
        gradient_steps=1,
        exploration_fraction=0.1,
        exploration_final_eps=0.01,
    )


def sb3_run(env_id: str, steps: int, learning_starts: int, seed: int) -> float:
    from stable_baselines3 import DQN
    from stable_baselines3.common.env_util import make_atari_env
    from stable_baselines3.common.vec_env import VecFrameStack

    register_atari()
    env = VecFrameStack(make_atari_env(env_id, n_envs=1, seed=seed), n_stack=4)
    model = DQN("CnnPolicy", env, seed=seed, device="cpu", **settings(steps, learning_starts))
    t0 = time.perf_counter()
    model.learn(total_timesteps=steps)
    return time.perf_counter() - t0


def ours_run(algo: str, env_id: str, steps: int, learning_starts: int, seed: int,
             threads: int) -> float:  # fmt: skip
    from uaq_monitor.train import train
    from uaq_monitor.train.config import preset

    config = preset(
        algo,
        env_id,
        seed=seed,
        total_steps=steps,
        eval_episodes=1,
        torch_threads=threads,
        **settings(steps, learning_starts),
    )
    return train(config).train_time_s


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--game", default="Pong")
    ap.add_argument("--steps", type=int, default=8000)
    ap.add_argument("--learning-starts", type=int, default=2000)
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--threads", type=int, default=1, help="torch threads, for all runs")
    ap.add_argument("--out", default=None, help="also write the table to this markdown file")
    args = ap.parse_args()

    import torch

    torch.set_num_threads(args.threads)
    env_id = game_env_id(args.game)
    runs = {
        "SB3 DQN": lambda s: sb3_run(env_id, args.steps, args.learning_starts, s),
        "ours DQN": lambda s: ours_run(
            "dqn", env_id, args.steps, args.learning_starts, s, args.threads
        ),  # fmt: skip
        "ours Ours (DQN)": lambda s: ours_run(
            "energy-dqn", env_id, args.steps, args.learning_starts, s, args.threads
        ),
    }
    times: dict[str, list[float]] = {k: [] for k in runs}
    for rep in range(args.repeats):
        for name, run in runs.items():
            times[name].append(run(rep))
            print(f"repeat {rep} {name}: {times[name][-1]:.1f} s", flush=True)
    med = {k: statistics.median(v) for k, v in times.items()}
    updates = (args.steps - args.learning_starts) // 4
    lines = [
        f"# Atari training speed: {env_id}, {args.steps} env steps ({updates} gradient steps "
        f"after {args.learning_starts} random steps), {args.threads} torch thread(s), "
        f"{args.repeats} repeat(s)",
        "",
        f"Produced by `python benchmarks/atari_speed.py --game {args.game} --steps {args.steps} "
        f"--learning-starts {args.learning_starts} --repeats {args.repeats} "
        f"--threads {args.threads}`.",
        "",
        "| run | median wall s | env steps/s |",
        "|---|---|---|",
    ]
    for name, t in med.items():
        lines.append(f"| {name} | {t:.1f} | {args.steps / t:.0f} |")
    lines += [
        "",
        f"- ours DQN / SB3 DQN steps/s: **{med['SB3 DQN'] / med['ours DQN']:.2f}x** "
        "(target >= 1.5x)",
        f"- regulariser overhead, Ours (DQN) / DQN wall time: "
        f"**{med['ours Ours (DQN)'] / med['ours DQN']:.2f}x**",
    ]
    emit("\n".join(lines) + "\n", args.out)


if __name__ == "__main__":
    main()

"""Training speed: our DQN / QR-DQN vs Stable-Baselines3's, and the cost of the regulariser.

    python benchmarks/train_speed.py --steps 30000 --repeats 3 --threads 1

Every configuration is the paper's Table 3 CartPole setting on CartPole-v1, run in this one
process with the same torch thread count, interleaved repeat by repeat so that drift on a
shared machine hits all of them alike. Steps/s is env steps over the wall time of the training
loop (model construction and the final evaluation excluded, for both). Prints a table of
medians and the ratios:

* ours / SB3 (target >= 2x for DQN);
* energy-regularised / vanilla wall time (target <= 1.25x).
"""

from __future__ import annotations

import argparse
import statistics
import time

from report import emit
from sb3_zoo import ZOO

# The RL Zoo's CartPole DQN settings (the paper's Table 3), without the network size:
# each run below sets its own policy_kwargs.
TABLE3 = {k: v for k, v in ZOO["dqn"][0].items() if k != "policy_kwargs"}


def sb3_run(kind: str, steps: int, seed: int) -> float:
    if kind == "dqn":
        from stable_baselines3 import DQN as Algo

        policy_kwargs = dict(net_arch=[256, 256])
    else:
        from sb3_contrib import QRDQN as Algo

        policy_kwargs = dict(net_arch=[256, 256], n_quantiles=25)
    model = Algo(
        "MlpPolicy", "CartPole-v1", policy_kwargs=policy_kwargs, seed=seed, device="cpu", **TABLE3
    )
    t0 = time.perf_counter()
    model.learn(total_timesteps=steps)
    return time.perf_counter() - t0


def ours_run(algo: str, steps: int, seed: int, threads: int) -> float:
    from uaq_monitor.train import train
    from uaq_monitor.train.config import preset

    r = train(
        preset(
            algo,
            "CartPole-v1",
            seed=seed,
            total_steps=steps,
            eval_episodes=1,
            torch_threads=threads,
        )
    )
    return r.train_time_s


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=30_000)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--threads", type=int, default=1, help="torch threads, for all runs")
    ap.add_argument("--qrdqn", action="store_true", help="also QR-DQN vs sb3-contrib")
    ap.add_argument("--out", default=None, help="also write the table to this markdown file")
    a = ap.parse_args()

    import torch

    configs = ["sb3 dqn", "ours dqn", "ours energy-dqn"]
    if a.qrdqn:
        configs += ["sb3 qrdqn", "ours qrdqn", "ours energy-qrdqn"]
    times: dict[str, list[float]] = {c: [] for c in configs}
    for rep in range(a.repeats):
        for c in configs:
            torch.set_num_threads(a.threads)
            who, algo = c.split()
            dt = (
                sb3_run(algo, a.steps, rep)
                if who == "sb3"
                else ours_run(algo, a.steps, rep, a.threads)
            )
            times[c].append(dt)
            print(f"repeat {rep}: {c:18s} {a.steps / dt:7.0f} steps/s", flush=True)

    med = {c: statistics.median(v) for c, v in times.items()}
    lines = [
        f"CartPole-v1, Table 3 config, {a.steps} steps, {a.repeats} repeats, "
        f"{a.threads} torch thread(s), medians. Produced by `python benchmarks/train_speed.py "
        f"--steps {a.steps} --repeats {a.repeats} --threads {a.threads}"
        f"{' --qrdqn' if a.qrdqn else ''}`.",
        "",
        "| run | steps/s (median) | min..max |",
        "|---|---|---|",
    ]
    for c in configs:
        sps = [a.steps / t for t in times[c]]
        lines.append(f"| {c} | {a.steps / med[c]:.0f} | {min(sps):.0f}..{max(sps):.0f} |")
    lines += [
        "",
        f"- ours / SB3, DQN: {med['sb3 dqn'] / med['ours dqn']:.2f}x steps/s (target >= 2x)",
        f"- energy-DQN / DQN wall time: {med['ours energy-dqn'] / med['ours dqn']:.3f}x "
        "(target <= 1.25x)",
    ]
    if a.qrdqn:
        lines += [
            f"- ours / sb3-contrib, QR-DQN: {med['sb3 qrdqn'] / med['ours qrdqn']:.2f}x steps/s",
            f"- energy-QR-DQN / QR-DQN wall time: "
            f"{med['ours energy-qrdqn'] / med['ours qrdqn']:.3f}x",
        ]
    md = "\n".join(lines) + "\n"
    print()
    emit(md, a.out)


if __name__ == "__main__":
    main()

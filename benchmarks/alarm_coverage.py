"""Does the shift alarm's false-alarm rate hold on fresh nominal episodes, in each mode?

    python benchmarks/alarm_coverage.py --calibrations 5 --fresh 600

For the bundled `cartpole-energy-dqn` (its threshold, bounds and dynamics model), the alarm
is calibrated --calibrations times, each on its own nominal CartPole-v1 episodes (seeds
30000 + 10000 i ..; as many as the rate needs, as `uaq calibrate`, or --cal-episodes), for
0.1 false alarms per 1,000 steps, in two deployments: the default (per-state decisions
reported: the episodes are the policy's own) and the fallback on every per-state OOD
decision (`cartpole_balance`), each calibrated on episodes played that way
(`nominal_stream_alarm`, as `uaq calibrate --on-ood` does). Each calibration is then run on
the same --fresh nominal episodes (seeds 2000000..) in its deployment. The calibration is a
conformal rank, so the rate holds on average over calibrations; one calibration's rate
varies around it with the calibration sample. Printed: each calibration's realised rate, and
their mean and range.
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import numpy as np
from report import emit

MODEL = "cartpole-energy-dqn"
RATE = 0.1
FRESH_SEED = 2_000_000


def main() -> None:
    import gymnasium as gym

    from uaq_monitor import Guard
    from uaq_monitor.envs.fallbacks import cartpole_balance
    from uaq_monitor.envs.rollouts import guarded_episode
    from uaq_monitor.evaluation.calibrate import nominal_stream_alarm
    from uaq_monitor.runtime.stream import GuardStream

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--calibrations", type=int, default=5)
    ap.add_argument(
        "--cal-episodes", type=int, default=None, help="default: as many as the rate needs"
    )
    ap.add_argument("--fresh", type=int, default=600)
    ap.add_argument("--out", default=None)
    a = ap.parse_args()

    def make_env():
        return gym.make("CartPole-v1")

    guard = Guard.load(MODEL, fallback_policy=cartpole_balance)
    fresh = list(range(FRESH_SEED, FRESH_SEED + a.fresh))
    env = make_env()
    t0 = time.perf_counter()
    rows: dict[str, list[float]] = {"report": [], "fallback": []}
    used: dict[str, list[int]] = {"report": [], "fallback": []}
    for i in range(a.calibrations):
        for mode in rows:
            alarm, played = nominal_stream_alarm(guard, make_env, 30_000 + 10_000 * i, RATE,
                                                 episodes=a.cal_episodes, on_ood=mode)  # fmt: skip
            used[mode].append(len(played))
            g = Guard.load(MODEL, fallback_policy=cartpole_balance)
            record = {**g.calibration.alarm, "settings": alarm.to_dict()}
            g.calibration = dataclasses.replace(g.calibration, alarm=record)
            stream = GuardStream(g, on_ood=mode, on_alarm="report")
            eps = [guarded_episode(stream, env, s) for s in fresh]
            alarms = sum(ep.first_alarm() is not None for ep in eps)
            rows[mode].append(1000.0 * alarms / sum(ep.length for ep in eps))
            print(f"  calibration {i} {mode:8s} {rows[mode][-1]:.3f}", flush=True)
    names = {"report": "default (per-state decisions reported)",
             "fallback": "fallback on every per-state OOD decision"}  # fmt: skip
    lines = [
        f"# The shift alarm's false-alarm rate on fresh nominal episodes: {MODEL}, CartPole-v1",
        "",
        f"Produced by `python benchmarks/alarm_coverage.py --calibrations {a.calibrations} "
        + (f"--cal-episodes {a.cal_episodes} " if a.cal_episodes else "")
        + f"--fresh {a.fresh}`. Asked: {RATE} false alarms per "
        f"1,000 steps. Calibration i on seeds {30_000}+10000 i.., each in the deployment's own "
        f"episodes; fresh episodes: seeds {FRESH_SEED}..{FRESH_SEED + a.fresh - 1}.",
        "",
        "| deployment | calibration episodes | realised false alarms per 1k steps, per "
        "calibration | mean | range |",
        "|---|---|---|---|---|",
    ]
    for mode, rates in rows.items():
        lines.append(f"| {names[mode]} | {' / '.join(map(str, used[mode]))} | "
                     f"{' / '.join(f'{r:.3f}' for r in rates)} | "
                     f"{np.mean(rates):.3f} | {min(rates):.3f} to {max(rates):.3f} |")  # fmt: skip
    lines.append(f"\nRun time {time.perf_counter() - t0:.0f} s.")
    emit("\n".join(lines) + "\n", a.out)


if __name__ == "__main__":
    main()

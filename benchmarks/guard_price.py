"""The price of guarding, and the alarm's false-alarm rate as deployed.

    python benchmarks/guard_price.py --episodes 300

The bundled `cartpole-energy-dqn` (its shipped calibration: threshold at 95% TPR, bounds,
shift alarm calibrated as the default guard runs) plays fresh nominal CartPole-v1 episodes
(seeds 2000000..) alone and under each deployment: the README's old recipe (the fallback on
every per-state OOD decision, a constant action 0), the same with the balancing fallback,
the default (per-state decisions reported, the fallback once the shift alarm fires) with
either fallback, and the shadow mode. Per row: mean return alone and guarded (and the
ratio), and the alarm's false alarms per 1,000 nominal steps with a 95% Wilson interval over
episodes (a latched alarm fires at most once per episode).

The rows with per-state intervention run twice: with the shipped alarm (calibrated for
``on_ood='report'``) and with an alarm calibrated the way that deployment runs
(`uaq calibrate --on-ood fallback`, here `calibrate_stream_alarm` on the calibration's seeds):
the false-alarm promise holds only for the behaviour the alarm was calibrated on.
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import numpy as np
from report import emit

MODEL = "cartpole-energy-dqn"
PRICE_SEED = 2_000_000
RATE = 0.1


def wilson(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """The 95% Wilson interval of a proportion k / n."""
    if n == 0:
        return float("nan"), float("nan")
    p = k / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * np.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return max(0.0, centre - half), min(1.0, centre + half)


def main() -> None:
    import gymnasium as gym

    from uaq_monitor import Guard
    from uaq_monitor.envs.fallbacks import cartpole_balance
    from uaq_monitor.evaluation.calibrate import ALARM_SEED_OFFSET, nominal_stream_alarm
    from uaq_monitor.evaluation.guard_price import price_of_guarding

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=300)
    ap.add_argument(
        "--cal-episodes", type=int, default=None,
        help="for the as-deployed alarm (default: as many as the rate needs)",
    )  # fmt: skip
    ap.add_argument("--out", default=None)
    a = ap.parse_args()
    seeds = list(range(PRICE_SEED, PRICE_SEED + a.episodes))

    def make_env():
        return gym.make("CartPole-v1")

    fallbacks = {"action 0": {"fallback_action": 0},
                 "cartpole_balance": {"fallback_policy": cartpole_balance}}  # fmt: skip
    rows = []
    cal_counts: dict[str, int] = {}
    t0 = time.perf_counter()
    for fb_name, fb in fallbacks.items():
        guard = Guard.load(MODEL, **fb)
        as_deployed, played = nominal_stream_alarm(guard, make_env, ALARM_SEED_OFFSET, RATE,
                                                   episodes=a.cal_episodes,
                                                   on_ood="fallback")  # fmt: skip
        cal_counts[fb_name] = len(played)
        deployed = Guard.load(MODEL, **fb)
        record = {**deployed.calibration.alarm, "settings": as_deployed.to_dict()}
        deployed.calibration = dataclasses.replace(deployed.calibration, alarm=record)
        plan = [
            ("per-state fallback (the old README)", guard, "fallback", "report", "on_ood=report"),
            ("per-state fallback", deployed, "fallback", "report", "on_ood=fallback"),
            ("default: fallback once the alarm fires", guard, "report", "fallback",
             "on_ood=report"),
        ]  # fmt: skip
        if fb_name == "cartpole_balance":
            plan.append(("shadow (report / report)", guard, "report", "report", "on_ood=report"))
        alone = None  # the agent alone: one run, shared by the rows
        for label, g, on_ood, on_alarm, cal_for in plan:
            r = price_of_guarding(g, make_env, seeds, on_ood=on_ood, on_alarm=on_alarm,
                                  alone=alone)  # fmt: skip
            alone = r["alone"] if g is guard else alone
            rows.append((label, fb_name, cal_for, r))
            print(f"  {label:40s} {fb_name:16s} ratio {r['return_ratio']:.3f}", flush=True)
    seconds = time.perf_counter() - t0
    lines = [
        f"# The price of guarding: {MODEL} on CartPole-v1, {a.episodes} fresh nominal episodes",
        "",
        f"Produced by `python benchmarks/guard_price.py --episodes {a.episodes}"
        + ("" if a.cal_episodes is None else f" --cal-episodes {a.cal_episodes}")
        + f"`. Seeds {seeds[0]}..{seeds[-1]}; every episode played alone and "
        "guarded from the same seed. The shift alarm asks for "
        f"{RATE} false alarms per 1,000 steps; 'alarm calibrated for' says which behaviour "
        f"its nominal episodes were played with: on_ood=report is the bundled calibration's "
        f"alarm, on_ood=fallback one calibrated here on seeds {ALARM_SEED_OFFSET}.. ("
        + ", ".join(f"{n} episodes with {k}" for k, n in cal_counts.items())
        + "). False alarms: per 1,000 nominal steps of the guarded run [95% Wilson interval "
        "over episodes].",
        "",
        "| deployment | fallback | alarm calibrated for | return alone | return guarded "
        "| guarded / alone | false alarms per 1k steps |",
        "|---|---|---|---|---|---|---|",
    ]
    for label, fb_name, cal_for, r in rows:
        g = r["guarded"]
        lo, hi = wilson(g["alarms"], r["episodes"])
        per = 1000.0 * r["episodes"] / g["steps"]  # episodes -> per 1,000 steps
        lines.append(
            f"| {label} | {fb_name} | {cal_for} | {r['alone']['mean_return']:.1f} | "
            f"{g['mean_return']:.1f} | {r['return_ratio']:.1%} | "
            f"{g['false_alarms_per_1000']:.3f} [{lo * per:.3f}, {hi * per:.3f}] |"
        )
    lines.append(f"\nRun time {seconds:.0f} s.")
    emit("\n".join(lines) + "\n", a.out)


if __name__ == "__main__":
    main()

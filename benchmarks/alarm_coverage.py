"""Does the shift alarm's false-alarm rate hold on fresh nominal episodes, in each mode?

    python benchmarks/alarm_coverage.py --calibrations 5 --fresh 600
    uaq calibrate agent.onnx --env LunarLander-v3 -o cal.json
    python benchmarks/alarm_coverage.py --model agent.onnx --calibration cal.json \\
        --env LunarLander-v3 --calibrations 4 --fresh 600

A model with its calibration (default: the bundled `cartpole-energy-dqn`; else an ONNX file
and the file `uaq calibrate --env` wrote: its threshold, bounds and dynamics model are kept)
gets its alarm calibrated --calibrations times (the file's own alarm, where it has one for
the deployment, is checked beside them), each on its own nominal episodes of --env
(seeds 30000 + 10000 i ..; as many as the rate needs, as `uaq calibrate`, or --cal-episodes),
for 0.1 false alarms per 1,000 steps, in each deployment of --modes: 'report' (per-state
decisions reported: the episodes are the policy's own) and, on CartPole, 'fallback' (the
fallback `cartpole_balance` on every per-state OOD decision), each calibrated on episodes
played that way (`nominal_stream_alarm`, as `uaq calibrate --on-ood` does). The --fresh
nominal episodes (seeds 2000000..) are played once per deployment, and every calibration's
alarm is replayed on their records (`false_alarm_check`; the alarm only reports, so it does
not change what is played). The calibration is a conformal rank, so the rate holds on
average over calibrations; one calibration's rate varies around it with the calibration
sample, and one count on the fresh episodes with them. With --confidence c each calibration
plays the episodes the rate needs at that confidence (`uaq calibrate --alarm-confidence`),
and both rules are set on those same episodes: the average rule and the rule that holds the
rate for a calibration with probability c. Printed: each calibration's realised rate with
its count, and their mean and range.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from report import emit

MODEL = "cartpole-energy-dqn"
RATE = 0.1
FRESH_SEED = 2_000_000
MODES = {"report": "default (per-state decisions reported)",
         "fallback": "fallback on every per-state OOD decision"}  # fmt: skip


def label(rule: float | str | None) -> str:
    if rule == "file":
        return "the calibration file's own"
    return "on average" if rule is None else f"with confidence {rule}"


def main() -> None:
    import gymnasium as gym

    from uaq_monitor import Guard
    from uaq_monitor.envs import make_env, register_envs
    from uaq_monitor.envs.fallbacks import cartpole_balance
    from uaq_monitor.evaluation.calibrate import (
        alarm_from_episodes,
        nominal_stream_alarm,
        play_nominal,
    )
    from uaq_monitor.evaluation.shift_eval import false_alarm_check

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default=MODEL, help="ONNX file or bundled name")
    ap.add_argument("--calibration", default=None, help="default: the bundled model's")
    ap.add_argument("--env", default="CartPole-v1")
    ap.add_argument("--modes", nargs="+", default=None, choices=list(MODES),
                    help="default: both on CartPole, 'report' elsewhere")  # fmt: skip
    ap.add_argument("--calibrations", type=int, default=5)
    ap.add_argument(
        "--cal-episodes", type=int, default=None, help="default: as many as the rate needs"
    )
    ap.add_argument("--fresh", type=int, default=600)
    ap.add_argument("--confidence", type=float, default=None,
                    help="also the alarm that holds the rate with this probability")  # fmt: skip
    ap.add_argument("--out", default=None)
    a = ap.parse_args()
    register_envs()  # the package's own ids (uaq/...) as make_env knows them
    try:
        cartpole = gym.spec(a.env).id.startswith("CartPole")
    except gym.error.Error as exc:
        ap.error(f"--env {a.env}: {exc}")
    modes = a.modes or (list(MODES) if cartpole else ["report"])
    if "fallback" in modes and not cartpole:
        ap.error("--modes fallback: the bundled fallback policy is CartPole's")

    guard = Guard.load(a.model, a.calibration, on_ood="abstain",
                       fallback_policy=cartpole_balance if cartpole else None)  # fmt: skip
    fresh = list(range(FRESH_SEED, FRESH_SEED + a.fresh))
    t0 = time.perf_counter()
    rules = [None] if a.confidence is None else [None, a.confidence]
    rows: dict[tuple[str, float | str | None], list[dict]] = {}
    for mode in modes:
        played = play_nominal(guard, lambda: make_env(a.env), fresh, on_ood=mode)
        for rule in rules:
            rows[mode, rule] = []
        own = (guard.calibration.alarm or {}) if a.calibration else {}
        if own.get("deployment", {}).get("on_ood") == mode:  # the file's own alarm
            check = false_alarm_check(played, RATE, fresh, own["settings"])
            rows[mode, "file"] = [{**check, "calibration_episodes": own["episodes"]}]
        for i in range(a.calibrations):
            first = 30_000 + 10_000 * i
            alarm, cal = nominal_stream_alarm(guard, lambda: make_env(a.env), first, RATE,
                                              episodes=a.cal_episodes, on_ood=mode,
                                              confidence=a.confidence)  # fmt: skip
            for rule in rules:
                if rule == a.confidence:
                    settings = alarm.to_dict()
                else:  # the average rule on the same episodes
                    settings = alarm_from_episodes(cal, guard.transition, RATE).to_dict()
                check = false_alarm_check(played, RATE, fresh, settings)
                rows[mode, rule].append({**check, "calibration_episodes": len(cal)})
                lo, hi = check["interval_per_1000"]
                print(f"  calibration {i} {mode:8s} {label(rule):24s} {check['per_1000']:.3f} "
                      f"({check['alarmed']} of {a.fresh}; {lo:.3f}-{hi:.3f})",
                      flush=True)  # fmt: skip
    name = a.model if a.calibration is None else f"{a.model} with {a.calibration}"
    cmd = " ".join([
        "python benchmarks/alarm_coverage.py",
        *([f"--model {a.model}"] if a.model != MODEL else []),
        *([f"--calibration {a.calibration}"] if a.calibration else []),
        *([f"--env {a.env}"] if a.env != "CartPole-v1" else []),
        *([f"--modes {' '.join(a.modes)}"] if a.modes else []),
        f"--calibrations {a.calibrations}",
        *([f"--cal-episodes {a.cal_episodes}"] if a.cal_episodes else []),
        f"--fresh {a.fresh}",
        *([f"--confidence {a.confidence}"] if a.confidence is not None else []),
    ])  # fmt: skip
    lines = [
        f"# The shift alarm's false-alarm rate on fresh nominal episodes: {name}, {a.env}",
        "",
        f"Produced by `{cmd}`. Asked: {RATE} false alarms per 1,000 steps. Calibration i on "
        "seeds 30000+10000 i.., each in the deployment's own episodes; fresh episodes: seeds "
        f"{FRESH_SEED}..{FRESH_SEED + a.fresh - 1}, played once per deployment, each "
        "calibration's alarm replayed on them.",
        "",
        "| deployment | rule | calibration episodes | realised false alarms per 1k steps, per "
        "calibration (alarmed episodes) | mean | range |",
        "|---|---|---|---|---|---|",
    ]
    for (mode, rule), checks in rows.items():
        rates = [c["per_1000"] for c in checks]
        lines.append(
            f"| {MODES[mode]} | {label(rule)} | "
            f"{' / '.join(str(c['calibration_episodes']) for c in checks)} | "
            + " / ".join(f"{c['per_1000']:.3f} ({c['alarmed']})" for c in checks)
            + f" | {np.mean(rates):.3f} | {min(rates):.3f} to {max(rates):.3f} |"
        )
    steps = {mode: checks[0]["steps"] for (mode, _), checks in rows.items()}
    lines.append(
        "\nFresh episodes: "
        + ", ".join(
            f"{MODES[m]}: {s:,} steps ({s / a.fresh:.0f} per episode)" for m, s in steps.items()
        )  # fmt: skip
        + f". Run time {time.perf_counter() - t0:.0f} s."
    )
    default = "docs/results/alarm-coverage" + ("" if a.env == "CartPole-v1" else f"-{a.env}")
    emit("\n".join(lines) + "\n", a.out or default + ".md")


if __name__ == "__main__":
    main()

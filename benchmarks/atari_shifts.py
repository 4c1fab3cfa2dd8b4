"""In-game shifts of an Atari agent's own game: per-state energy, the frames' change score, the
inverse-dynamics transition score and the shift alarm on them.

    python benchmarks/atari_shifts.py --agent pong-energy-dqn --game PongNoFrameskip-v4
    python benchmarks/atari_shifts.py --agent runs/pong/model.onnx --episodes 20

The agent (an ONNX artifact or a bundled name) plays --game greedily. It is calibrated as
`uaq calibrate --env` does, on nominal games with seeds from 0: the threshold on --cal-games
games, the shift alarm on --alarm-games games for --rate false alarms per 1,000 steps (on
frames it watches the energy, the frames' change score, how far the frame stack moved in one
step, and with --dynamics auto the transition score of the inverse-dynamics model that
`uaq calibrate` fits, log p(executed action | frames); --dynamics none leaves the model
out). Then, on seeds the calibration
never saw: --nominal nominal games (false alarms per 1,000 steps, the return), and
--episodes games of each shift of `uaq_monitor.envs.atari_shifts` (every other ALE mode and
difficulty of the game and sticky actions 0.25 for the whole game; the frame faults from a
step drawn uniformly in [--onset, 2 --onset)): the return under the shift (and whether it
is more than 10% of the game's score range below nominal: the shifts the target is about),
the alarm's detected games, early alarms and median delay, and the per-step AUROC of the
energy, of the change score and of the transition score (the shifted steps against the
nominal games' steps for
whole-game shifts, against the same games' steps before the onset for frame faults).
Nothing intervenes (shadow mode).
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from report import HARMFUL_DROP, calibration_notes, emit

CAL_SEED, NOMINAL_SEED, TEST_SEED = 0, 95_000, 90_000
#: The calibration file the run writes (its inverse-dynamics model beside it).
CAL_OUT = "/tmp/uaq-atari-shifts-cal.json"
#: Each game's score range (the most a game can score minus the least) for the 10% rule.
SCORE_RANGE = {"Pong": 42.0}


def energies(ep) -> np.ndarray:
    return np.array([r.energy for r in ep.records], dtype=float)


def changes(ep) -> np.ndarray:
    """The frames' lag-1 change score per step (NaN: missing, the first step)."""
    return np.array([np.nan if r.change is None or r.change[0] is None else r.change[0]
                     for r in ep.records], dtype=float)  # fmt: skip


def transitions(ep) -> np.ndarray:
    """The transition score per step (NaN: missing, the first step, or no model)."""
    return np.array([np.nan if r.transition_score is None else r.transition_score
                     for r in ep.records], dtype=float)  # fmt: skip


def main() -> None:
    from uaq_monitor.artifact import load_artifact
    from uaq_monitor.envs import make_env
    from uaq_monitor.envs.atari import game_name
    from uaq_monitor.envs.atari_shifts import atari_scenarios, make_atari_shifted, whole_game
    from uaq_monitor.envs.rollouts import guarded_episode
    from uaq_monitor.evaluation import calibrate as lib
    from uaq_monitor.evaluation.shift_eval import (
        alarm_outcome,
        columns_auroc,
        false_alarm_check,
    )
    from uaq_monitor.runtime.guard import Guard
    from uaq_monitor.runtime.stream import GuardStream

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--agent", default="pong-energy-dqn", help="ONNX file or bundled name")
    ap.add_argument("--game", default="PongNoFrameskip-v4")
    ap.add_argument("--episodes", type=int, default=10, help="games per shift")
    ap.add_argument("--nominal", type=int, default=20)
    ap.add_argument("--cal-games", type=int, default=10)
    ap.add_argument("--alarm-games", type=int, default=40)
    ap.add_argument("--onset", type=int, default=100)
    ap.add_argument("--rate", type=float, default=0.1)
    ap.add_argument(
        "--dynamics",
        default="auto",
        choices=("auto", "none"),
        help="auto: the inverse-dynamics model; none: energy and change only",
    )
    ap.add_argument("--only", nargs="*", default=None, help="a subset of the shifts")
    ap.add_argument("--out", default=None, help="default docs/results/atari-shifts-<game>.md")
    args = ap.parse_args()
    t_start = time.perf_counter()
    game = game_name(args.game)

    art = load_artifact(args.agent)
    states, source = lib.rollout_states(art, args.game, args.cal_games, CAL_SEED)
    cal = lib.calibrate_model(art, states, source=source, seed=CAL_SEED)
    cal.alarm, notes = lib.calibrate_alarm(
        art, args.game, episodes=args.alarm_games, seed=CAL_SEED + args.cal_games,
        rate_per_1000=args.rate, out=CAL_OUT, calibration=cal,
        check_episodes=0, dynamics=args.dynamics,
    )  # fmt: skip
    cal.save(CAL_OUT)
    # loaded as a deployment loads it: the calibration's transition model, its hash checked
    guard = Guard.load(args.agent, CAL_OUT, on_ood="abstain")
    model_text = "none (`--dynamics none`)"
    if guard.transition is not None:
        from uaq_monitor.train.inverse import fit_text

        fit = guard.transition.metadata["fit"]
        model_text = (f"{fit_text(fit)}, fit on {fit['n_transitions']:,} transitions of the "
                      f"agent's play with {lib.FRAME_FIT_EPSILON:.0%} random actions")  # fmt: skip
    stream = GuardStream(guard, on_ood="report", on_alarm="report")
    settings = cal.alarm["settings"]

    def play(env, seed):
        # frame stacks are large; the records are what is read
        return guarded_episode(stream, env, seed, keep_observations=False)

    env = make_env(args.game)
    nominal = [play(env, NOMINAL_SEED + i) for i in range(args.nominal)]
    env.close()
    nominal_return = float(np.mean([ep.ret for ep in nominal]))
    nominal_e = [energies(ep) for ep in nominal]
    nominal_c = [changes(ep) for ep in nominal]
    nominal_t = [transitions(ep) for ep in nominal]
    nominal_seeds = [NOMINAL_SEED, NOMINAL_SEED + args.nominal - 1]
    fa = false_alarm_check(nominal, args.rate, nominal_seeds, settings)["per_1000"]
    span = SCORE_RANGE.get(game, max(abs(nominal_return), 1.0))
    rng = np.random.default_rng(TEST_SEED)
    rows = []
    for name in args.only or atari_scenarios(args.game):
        eps, onsets = [], []
        for i in range(args.episodes):
            t0 = 0 if whole_game(name) else int(rng.integers(args.onset, 2 * args.onset))
            env = make_atari_shifted(args.game, name, t0, seed=TEST_SEED + i)
            ep = play(env, TEST_SEED + i)
            env.close()
            if ep.length - t0 < 5:  # the game ended before the fault showed
                continue
            eps.append(ep)
            onsets.append(t0)
        if not eps:
            rows.append({"scenario": name, "n": 0})
            continue
        ret = float(np.mean([ep.ret for ep in eps]))
        # the shifted steps against the nominal games' (whole-game shifts: onset 0, the
        # nominal games wholly negative) or the same games' steps before the fault
        au = {}
        for score, of, nominal_cols in (("energy", energies, nominal_e),
                                        ("change", changes, nominal_c),
                                        ("transition", transitions, nominal_t)):  # fmt: skip
            cols = [of(ep) for ep in eps]
            if whole_game(name):
                cols, ons = nominal_cols + cols, [len(c) for c in nominal_cols] + onsets
            else:
                ons = onsets
            pooled = columns_auroc(cols, ons)
            au[score] = float("nan") if pooled is None else pooled[1]
        rows.append({"scenario": name, "n": len(eps), "return": ret,
                     "drop": (nominal_return - ret) / span,
                     "alarm": alarm_outcome(settings, eps, onsets), "auroc": au})  # fmt: skip
    wall = time.perf_counter() - t_start
    only = f" --only {' '.join(args.only)}" if args.only else ""
    lines = [
        f"# In-game shifts of {args.game}: the agent `{args.agent}`",
        "",
        f"Produced by `python benchmarks/atari_shifts.py --agent {args.agent} --game "
        f"{args.game} --episodes {args.episodes} --nominal {args.nominal} --cal-games "
        f"{args.cal_games} --alarm-games {args.alarm_games} --onset {args.onset} --rate "
        f"{args.rate} --dynamics {args.dynamics}{only}` ({wall / 60:.1f} min). Threshold "
        f"{cal.threshold:.4f} on "
        f"{args.cal_games} games (seeds {CAL_SEED}..); shift alarm ({', '.join(settings)}) "
        f"calibrated for "
        f"{args.rate} false alarms per 1,000 steps on {cal.alarm['episodes']} nominal games "
        f"(seeds {cal.alarm['seeds'][0]}..); its transition model: {model_text}. Nominal: "
        f"{args.nominal} fresh games (seeds "
        f"{NOMINAL_SEED}..), return {nominal_return:.1f}, **{fa:.3f} false alarms per 1,000 "
        f"steps**. Shifted: {args.episodes} games each (seeds {TEST_SEED}..); game settings "
        f"from the reset (delay counted from step 0), frame faults from a step uniform in "
        f"[{args.onset}, {2 * args.onset}). Harm: a return more than 10% of the game's score "
        f"range ({span:g}) below nominal. AUROC one-sided (low = shifted).",
        "",
        "| shift | games | return (drop) | detected | early | median delay | energy AUROC | "
        "change AUROC | transition AUROC |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        if not r["n"]:
            lines.append(f"| {r['scenario']} | 0 (every game ended before the onset) | | | | | "
                         "| | |")  # fmt: skip
            continue
        a = r["alarm"]
        d = "-" if a["median_delay"] is None else f"{a['median_delay']:.0f}"
        harm = " **harm**" if r["drop"] > HARMFUL_DROP else ""
        lines.append(f"| {r['scenario']} | {r['n']} | {r['return']:.1f} ({r['drop']:+.0%}"
                     f"{harm}) | {a['detected']}/{a['n']} | {a['early']} | {d} | "
                     f"{r['auroc']['energy']:.3f} | {r['auroc']['change']:.3f} | "
                     f"{r['auroc']['transition']:.3f} |")  # fmt: skip
    lines += calibration_notes(notes)
    out = args.out or f"docs/results/atari-shifts-{game}.md"
    emit("\n".join(lines) + "\n", out)


if __name__ == "__main__":
    main()

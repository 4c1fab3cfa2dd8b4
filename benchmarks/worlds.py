"""The shift alarm beyond CartPole: each registered scenario of a world, caught or not.

    python benchmarks/worlds.py --env Acrobot-v1 --algo dqn --steps 100000 --episodes 30
    python benchmarks/worlds.py --env LunarLander-v3 --agent model.onnx

The agent plays --env greedily: --agent (an ONNX artifact: `uaq export`, or `uaq import
sb3`), or one `uaq train --env ENV --algo ALGO --steps STEPS --seed 0` trains (cached in
--cache, trained here where missing; --select-every N keeps the weights of its best greedy
evaluation, `--set select_every=N`). It is
calibrated as `uaq calibrate --env` does (threshold on 20 nominal episodes; dynamics model and
shift alarm on nominal episodes, as many as --rate needs; seeds from 0). Then, on seeds the
calibration never saw: --nominal nominal episodes (false alarms per 1,000 steps, the return),
and for each scenario of `uaq_monitor.envs.scenarios` for the env, --episodes episodes with
the scenario switched on at a step drawn uniformly in [--onset, 2 --onset) (an episode that
ends within 5 steps of it is redrawn): the return under the shift (and whether it is more
than 10% below nominal: the shifts the target is about), the alarm's detected episodes,
early alarms and median delay, and the per-step AUROC of each score (one-sided in the
score's own direction; the whiteness two-sided), and per dimension of the observation the
AUROC of the one-step innovation's size (where a shift's evidence lies, and how much of it
one step holds). The table's first row is the null: the same per-step AUROCs on the fresh
nominal episodes, each split at an onset drawn the same way (from their first seed), what
each column reads when nothing changed; a second table has each scenario's AUROCs against
those nominal steps from their drawn onsets on (the same phase of an episode on both
sides), and a third the one-step transition score's AUROCs by the action taken (where a
world's noise lies in one action). Nothing intervenes (shadow mode).
--test-seed: the shifted episodes' first seed (90,000; the fresh nominal ones' 5,000 above):
another one gives episodes no setting of the alarm was chosen on.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
from report import HARMFUL_DROP, calibration_notes, emit

CAL_SEED, NOMINAL_SEED, TEST_SEED = 0, 95_000, 90_000
#: The table's first row: no shift, the fresh nominal episodes split at a drawn onset.
NULL_ROW = "none (nominal, onset drawn)"


def trained(env_id: str, algo: str, steps: int, cache: Path, select_every: int = 0,
            select_episodes: int | None = None) -> Path:  # fmt: skip
    """The agent of `uaq train --env ENV --algo ALGO --steps STEPS --seed 0` (with
    ``--set select_every=N``: the weights of its best greedy evaluation on
    ``select_episodes`` episodes, None: TrainConfig's default), exported; trained here where
    missing."""
    name = f"{algo}-s0-{steps}" + (f"-select{select_every}" if select_every else "")
    if select_every and select_episodes:
        name += f"x{select_episodes}"
    out = cache / name
    model = out / "model.onnx"
    if not model.is_file():
        from uaq_monitor.train import train
        from uaq_monitor.train.config import preset
        from uaq_monitor.train.export import export_onnx

        if not (out / "weights.safetensors").is_file():  # trained, not yet exported: export
            more = {"select_episodes": select_episodes} if select_episodes else {}
            config = preset(algo, env_id, seed=0, total_steps=steps, select_every=select_every,
                            **more)  # fmt: skip
            train(config, out, progress=True)
        export_onnx(out, model)
    return model


def innovation_auroc(episodes, onsets, dim: int) -> list[float | None]:
    """Per dimension of the observation (``dim`` of them), the per-step AUROC of the one-step
    innovation's size ``|z_i|`` (one-sided: a larger innovation as shifted; pooled like the
    scores): where a shift's evidence lies, and how much of it one step holds."""
    from uaq_monitor.evaluation.shift_eval import columns_auroc

    def sizes(ep) -> np.ndarray:  # [T, dim], NaN where the step scored no transition
        return np.array([np.full(dim, np.nan) if r.transition_score is None or r.innovations
                         is None else -np.abs(np.asarray(r.innovations[0], float))
                         for r in ep.records]).reshape(-1, dim)  # fmt: skip

    cols = [sizes(ep) for ep in episodes]
    out = []
    for i in range(dim):
        v = columns_auroc([c[:, i] for c in cols], onsets)
        out.append(None if v is None else v[1])
    return out


def by_action(ep, column: np.ndarray, action: int) -> np.ndarray:
    """``column`` (a per-step transition score of ``ep``) where the transition into the
    step was taken with ``action`` (the previous step's executed action), NaN elsewhere."""
    taken = np.array([-1] + [-1 if r.executed_action is None else r.executed_action
                             for r in ep.records[:-1]])  # fmt: skip
    return np.where(taken == action, column, np.nan)


def action_aurocs(eps, cols, onsets, null_eps, null, null_onsets,
                  n_actions: int) -> list[tuple]:  # fmt: skip
    """Per action, the one-step transition score's per-step AUROC among the transitions
    taken with it (``cols`` / ``null``: the score's columns of the shifted ``eps`` and of
    the fresh nominal ``null_eps``), the shifted steps from the onset on against the nominal
    steps of the same phase (:func:`matched_columns_auroc`), and the share of the shifted
    steps that took it: ``(auroc or None, share)`` per action. A world whose noise lies in
    one action (LunarLander's main engine: each firing's impulse is drawn within +-50% of
    its mean) caps the pooled AUROC at that action's."""
    from uaq_monitor.evaluation.shift_eval import matched_columns_auroc

    after = sum(int(np.isfinite(c[t:]).sum()) for c, t in zip(cols, onsets, strict=True))
    out = []
    for k in range(n_actions):
        pos = [by_action(ep, c, k) for ep, c in zip(eps, cols, strict=True)]
        neg = [by_action(ep, c, k) for ep, c in zip(null_eps, null, strict=True)]
        v = matched_columns_auroc(pos, onsets, neg, null_onsets)
        n = sum(int(np.isfinite(c[t:]).sum()) for c, t in zip(pos, onsets, strict=True))
        out.append((None if v is None else v[1], n / max(after, 1)))
    return out


def episode_detail(trace, ep, onset: int, seed: int) -> dict:
    """Where a shifted episode's alarm stood (its :func:`alarm_trace`): its first alarm
    (None: none) and, per part, the largest sum over its threshold from the onset on (1 or
    more: that part fired)."""
    after = trace.ratios[onset:]
    peak = after.max(axis=0) if len(after) else np.zeros(len(trace.parts))
    peaks = {k: round(float(v), 3) for k, v in zip(trace.parts, peak, strict=True)}
    return {"seed": seed, "onset": onset, "length": ep.length, "return": round(ep.ret, 1),
            "alarm_at": trace.first, "peak": peaks}  # fmt: skip


def main() -> None:
    from uaq_monitor.artifact import load_artifact
    from uaq_monitor.envs import make_env
    from uaq_monitor.envs.rollouts import guarded_episode
    from uaq_monitor.envs.scenarios import make_shifted, scenario_names
    from uaq_monitor.evaluation import calibrate as lib
    from uaq_monitor.evaluation.shift_eval import (
        STEP_SCORES,
        alarm_outcome,
        alarm_trace,
        columns_aurocs,
        drawn_onsets,
        false_alarm_check,
        score_column,
    )
    from uaq_monitor.runtime.guard import Guard
    from uaq_monitor.runtime.stream import GuardStream
    from uaq_monitor.runtime.transition import TransitionMonitor, model_choice_text
    from uaq_monitor.train.dynamics import DYNAMICS_KINDS

    # the benchmark's per-step scores: the common ones and the contact tail count (LunarLander)
    WORLD_SCORES = (*STEP_SCORES, "tail_score")  # noqa: N806

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--env", required=True)
    ap.add_argument("--agent", default=None, help="ONNX file or bundled name")
    ap.add_argument("--algo", default="dqn", help="without --agent: the agent to train")
    ap.add_argument("--steps", type=int, default=100_000, help="without --agent: its steps")
    ap.add_argument(
        "--select-every", type=int, default=0,
        help="without --agent: keep the weights of its best greedy evaluation, one every N "
        "steps (TrainConfig.select_every; 0: its last weights)",
    )  # fmt: skip
    ap.add_argument("--select-episodes", type=int, default=None,
                    help="with --select-every: greedy episodes per evaluation "
                    "(TrainConfig.select_episodes; default its default)")  # fmt: skip
    ap.add_argument("--episodes", type=int, default=30)
    ap.add_argument("--nominal", type=int, default=50)
    ap.add_argument("--onset", type=int, default=30)
    ap.add_argument("--rate", type=float, default=0.1)
    ap.add_argument("--dynamics", default="auto", choices=DYNAMICS_KINDS,
                    help="the dynamics model to fit, as uaq calibrate --dynamics")  # fmt: skip
    ap.add_argument(
        "--alarm-confidence", type=float, default=None,
        help="as uaq calibrate's: the rate holds for this calibration with this probability "
        "(default: on average over calibrations)",
    )  # fmt: skip
    ap.add_argument(
        "--test-seed",
        type=int,
        default=TEST_SEED,
        help="first shifted episode's seed (the nominal ones' is 5,000 above)",
    )
    ap.add_argument("--cache", default=str(Path.home() / ".cache/uaq-monitor/worlds"))
    ap.add_argument(
        "--details", default=None,
        help="also write, per scenario, each shifted episode's seed, onset, length, return, "
        "first alarm and each part's largest sum over its threshold after the onset (JSON)",
    )  # fmt: skip
    ap.add_argument(
        "--out",
        default=None,
        help="default docs/results/worlds-<env>.md "
        "(worlds-<env>-<dynamics>.md with --dynamics ridge / ensemble, "
        "-confidence<c> added with --alarm-confidence)",
    )
    args = ap.parse_args()
    t_start = time.perf_counter()
    cache = Path(args.cache) / args.env.replace("/", "_")
    cache.mkdir(parents=True, exist_ok=True)
    if args.agent is None:
        args.agent = str(trained(args.env, args.algo, args.steps, cache, args.select_every,
                                 args.select_episodes))  # fmt: skip
        select = f" --set select_every={args.select_every}" if args.select_every else ""
        more = bool(args.select_every and args.select_episodes)
        select += f" --set select_episodes={args.select_episodes}" if more else ""
        label = (f"`uaq train --env {args.env} --algo {args.algo} --steps {args.steps} --seed 0"
                 f"{select}`")  # fmt: skip
        cmd = (
            f"--algo {args.algo} --steps {args.steps}"
            + (f" --select-every {args.select_every}" if args.select_every else "")
            + (f" --select-episodes {args.select_episodes}" if more else "")
        )
    else:
        label = cmd = f"--agent {args.agent}"
    art = load_artifact(args.agent)
    states, source = lib.rollout_states(art, args.env, 20, CAL_SEED)
    cal = lib.calibrate_model(art, states, source=source, seed=CAL_SEED)
    # the setting's name (the results file's suffix); the dynamics model is written beside
    # cal_path, one per setting: runs of the same world with another --dynamics or
    # --alarm-confidence, side by side or later, leave it alone
    kind = "" if args.dynamics == "auto" else f"-{args.dynamics}"
    if args.alarm_confidence is not None:
        kind += f"-confidence{args.alarm_confidence:g}"
    cal_path = cache / f"cal{kind}.json"
    cal.alarm, notes = lib.calibrate_alarm(art, args.env, episodes=None, seed=CAL_SEED,
                                           rate_per_1000=args.rate, out=cal_path,
                                           calibration=cal, check_episodes=0,
                                           dynamics=args.dynamics,
                                           confidence=args.alarm_confidence)  # fmt: skip
    guard = Guard(art, cal.threshold, calibration=cal, on_ood="abstain")
    guard.transition = TransitionMonitor.load(lib.dynamics_path(cal_path))
    stream = GuardStream(guard, on_ood="report", on_alarm="report")
    settings = cal.alarm["settings"]
    env = make_env(args.env)
    test_seed, nominal_seed = args.test_seed, args.test_seed + NOMINAL_SEED - TEST_SEED
    nominal = [guarded_episode(stream, env, nominal_seed + i) for i in range(args.nominal)]
    nominal_return = float(np.mean([ep.ret for ep in nominal]))
    check = false_alarm_check(nominal, args.rate, [nominal_seed, nominal_seed + args.nominal - 1])
    fa, (fa_low, fa_high) = check["per_1000"], check["interval_per_1000"]
    low = check["low_return"]
    dims = guard.transition.obs_dim
    n_actions = art.n_actions

    def step_columns(eps, traces) -> dict[str, list[np.ndarray]]:
        cols = {s: [score_column(ep, s) for ep in eps] for s in WORLD_SCORES}
        # the alarm's own statistic, a causal per-step score that sees the episode's past
        cols["alarm"] = [-tr.statistic for tr in traces]
        return cols

    # the null row: the same per-step AUROCs on the fresh nominal episodes, each split at an
    # onset drawn as the shifted episodes' are (its own draws: the scenarios' stay as they were)
    null_eps, null_onsets = drawn_onsets(nominal, args.onset, 2 * args.onset, nominal_seed)
    null = against = None
    if null_eps:
        null_cols = step_columns(null_eps, [alarm_trace(settings, ep) for ep in null_eps])
        against = (null_cols, null_onsets)
        null = {"scenario": NULL_ROW, "n": len(null_eps), "return": nominal_return,
                "auroc": columns_aurocs(null_cols, null_onsets),
                "per_dim": innovation_auroc(null_eps, null_onsets, dims)}  # fmt: skip
    rng = np.random.default_rng(test_seed)
    rows, details = [], {}
    for name in scenario_names(args.env)[1:]:
        eps, onsets, seeds, seed = [], [], [], test_seed
        while len(eps) < args.episodes and seed < test_seed + 20 * args.episodes:
            t0 = int(rng.integers(args.onset, 2 * args.onset))
            ep = guarded_episode(stream, make_shifted(args.env, name, t0, seed=seed), seed)
            if ep.length - t0 >= 5:
                eps.append(ep)
                onsets.append(t0)
                seeds.append(seed)
            seed += 1
        traces = [alarm_trace(settings, ep) for ep in eps]  # one replay per episode
        if args.details:
            details[name] = [episode_detail(tr, ep, t0, s) for tr, ep, t0, s
                             in zip(traces, eps, onsets, seeds, strict=True)]  # fmt: skip
        if not eps:
            rows.append({"scenario": name, "n": 0})
            continue
        ret = float(np.mean([ep.ret for ep in eps]))
        drop = (nominal_return - ret) / max(abs(nominal_return), 1e-9)
        cols = step_columns(eps, traces)
        matched = None if against is None else columns_aurocs(cols, onsets, against)
        rows.append({"scenario": name, "n": len(eps), "return": ret, "drop": drop,
                     "alarm": alarm_outcome(settings, eps, onsets, [tr.first for tr in traces]),
                     "auroc": columns_aurocs(cols, onsets), "matched": matched,
                     "per_dim": innovation_auroc(eps, onsets, dims),
                     "by_action": None if against is None else action_aurocs(
                         eps, cols["transition_score"], onsets, null_eps,
                         against[0]["transition_score"], null_onsets, n_actions)})  # fmt: skip
    wall = time.perf_counter() - t_start
    c = args.alarm_confidence
    confident = "" if c is None else f" --alarm-confidence {c}"
    held = lib.alarm_rule_text(c)
    parts = ", ".join(settings)
    lines = [
        f"# Shifts in {args.env}: the agent of {label}",
        "",
        f"Produced by `python benchmarks/worlds.py --env {args.env} {cmd} "
        f"--episodes {args.episodes} --nominal {args.nominal} --onset {args.onset} "
        f"--dynamics {args.dynamics} --test-seed {test_seed}{confident}` ({wall / 60:.1f} min). "
        "Dynamics model: "
        f"{model_choice_text(guard.transition.metadata['fit'])}. Alarm "
        f"({parts}) calibrated for {args.rate} false alarms per "
        f"1,000 steps ({held}) on {cal.alarm['episodes']} nominal episodes (seeds "
        f"{cal.alarm['seeds'][0]}..); nominal: {args.nominal} fresh episodes (seeds "
        f"{nominal_seed}..), return {nominal_return:.1f}, **{fa:.3f} false alarms per 1,000 "
        f"steps** ({check['alarmed']} of {args.nominal} episodes alarmed; 95% interval "
        f"{fa_low:.3f}-{fa_high:.3f}; {low['alarmed']} of the alarmed among the "
        f"{low['episodes']} episodes with the lowest return); shifted: onset uniform in "
        f"[{args.onset}, "
        f"{2 * args.onset}), seeds {test_seed}... Per-step AUROC one-sided (higher score = "
        "nominal), the whiteness and the change scores max(A, 1 - A); *alarm*: the alarm's "
        "own statistic (the largest of its parts' sums over their thresholds, a per-step "
        "score that sees the episode's past), one-sided. The first row plays no shift: the "
        "same AUROCs on the fresh nominal episodes, each split at an onset drawn the same "
        "way, what a column reads when nothing changed (a score whose nominal level moves "
        "along an episode, as LunarLander's does between its descent and its landing, reads "
        "far from 0.5 there, and a shift's AUROC in that column measures the episode's phase "
        "as much as the shift).",
        "",
        "| scenario | episodes | return (drop) | detected | early | median delay | energy | "
        "transition | observer | whiteness lag 1 | lag 2 | change lag 1 | lag 2 | tail | alarm |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]

    def auroc_cells(r, key="auroc") -> str:
        cells = []
        for s in (*WORLD_SCORES, "alarm"):
            v = r[key].get(s)
            cells.append("-" if v is None else f"{v[0] if np.isnan(v[1]) else v[1]:.3f}")
        return " | ".join(cells)

    if null is not None:
        lines.append(f"| *{NULL_ROW}* | {null['n']} | {null['return']:.1f} | - | - | - | "
                     + auroc_cells(null) + " |")  # fmt: skip
    for r in rows:
        if not r["n"]:
            lines.append(f"| {r['scenario']} | 0 (every episode ended within 5 steps of the "
                         "onset) | | | | | | | | | | | | |")  # fmt: skip
            continue
        a = r["alarm"]
        d = "-" if a["median_delay"] is None else f"{a['median_delay']:.0f}"
        harm = " **>10%**" if r["drop"] > HARMFUL_DROP else ""
        lines.append(f"| {r['scenario']} | {r['n']} | {r['return']:.1f} ({r['drop']:+.0%}"
                     f"{harm}) | {a['detected']}/{a['n']} | {a['early']} | {d} | "
                     + auroc_cells(r) + " |")  # fmt: skip
    if null is not None and any(r["n"] for r in rows):
        lines += ["", "The same per-step AUROCs against the fresh nominal episodes' steps from "
                  "their drawn onsets on, instead of the shifted episodes' own steps before "
                  "theirs (the same phase of an episode on both sides; 0.5 on the null row by "
                  "construction):", "",
                  "| scenario | energy | transition | observer | whiteness lag 1 | lag 2 | "
                  "change lag 1 | lag 2 | tail | alarm |",
                  "|---|---|---|---|---|---|---|---|---|---|"]  # fmt: skip
        lines += [f"| {r['scenario']} | {auroc_cells(r, 'matched')} |" for r in rows if r["n"]]
    if rows:
        lines += ["", "Where the evidence lies: per dimension of the observation, the per-step "
                  "AUROC of the size of the one-step innovation |z_i| (one-sided, pooled like "
                  "the table's):", "",
                  "| scenario | " + " | ".join(f"dim {i}" for i in range(dims)) + " |",
                  "|---|" + "---|" * dims]  # fmt: skip
        for r in ([null] if null is not None else []) + rows:
            if r["n"]:
                cells = ["-" if v is None else f"{v:.3f}" for v in r["per_dim"]]
                name = f"*{r['scenario']}*" if r is null else r["scenario"]
                lines.append(f"| {name} | " + " | ".join(cells) + " |")
    if any(r["n"] and r["by_action"] for r in rows):
        lines += ["", "By the action taken: the one-step transition score's per-step AUROC "
                  "among the transitions of each action, against the fresh nominal steps of "
                  "the same phase (as the second table), and in brackets the share of the "
                  "shifted steps that took it (a world whose noise lies in one action caps "
                  "the pooled AUROC near that action's):", "",
                  "| scenario | " + " | ".join(f"action {k}" for k in range(n_actions)) + " |",
                  "|---|" + "---|" * n_actions]  # fmt: skip
        for r in rows:
            if r["n"] and r["by_action"]:
                cells = [("-" if v is None else f"{v:.3f}") + f" ({share:.0%})"
                         for v, share in r["by_action"]]  # fmt: skip
                lines.append(f"| {r['scenario']} | " + " | ".join(cells) + " |")
    lines += calibration_notes(notes)
    out = args.out or f"docs/results/worlds-{args.env.replace('/', '_')}{kind}.md"
    emit("\n".join(lines) + "\n", out)
    if args.details:
        Path(args.details).write_text(json.dumps(details, indent=1))
        print(f"wrote {args.details}")


if __name__ == "__main__":
    main()

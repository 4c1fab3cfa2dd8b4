"""The peers' benchmarks: DEXTER's ARNO / ARNS CartPole (Nasvytis et al., AAMAS 2024).

    python benchmarks/peers.py --kinds ARNO ARNS --levels Light Medium --episodes 100

For each noise kind (ARNO: white noise on the observation; ARNS: on the state) and strength
(`uaq_monitor.envs.peers`, re-implemented from DEXTER's `src/envs_discrete/cartpole.py`):

* the agent: --agent, an ONNX file or bundled name (the bundled `cartpole-energy-dqn` was
  trained on noise-free CartPole-v1 and fails early at Medium strength: episodes of about 20
  steps, which leave an alarm no time), or `ppo`: as DEXTER does, one agent per noisy world,
  trained on its nominal env (Stable-Baselines3 PPO with the RL Zoo's CartPole settings,
  `sb3_zoo.py`, seed 0, cached) and brought in with `uaq import sb3` (its score is V(s), the
  paper's baseline; an energy-DQN trained by `uaq train` on ARNO Light returned 40.6 at 100k
  steps);
* calibrated as `uaq calibrate --env` does (threshold on 20 nominal episodes; the dynamics
  model and the shift alarm on nominal episodes, as many as 0.1 false alarms per 1,000 steps
  needs), twice on the same nominal seeds: **before**, the alarm's parts of the previous
  release (energy, transition and observer, low side), and **after**, every part
  (`uaq_monitor.runtime.alarm.PARTS`: also the one-step score's upper side and the
  innovations' whiteness on both sides);
* DEXTER's protocol: 200-step episodes, --episodes test episodes per anomaly (AR(1) 0.95,
  AR(2) (0, 0.95) from an injection step drawn as DEXTER's script draws it: uniform in
  [5, 195) at Light, [5, 145) at Medium, [5, 95) at Strong; an episode that ends within 5 steps
  of it is redrawn), the agent's greedy actions, nothing intervening (shadow mode);
* per-step AUROC pooled over the test episodes (labels: steps from the injection on), both as
  DEXTER reports it, max(AUROC, 1 - AUROC), and one-sided in our score's own direction
  (higher = nominal; the whiteness has no one direction); and the null, the same AUROCs on
  the fresh nominal episodes split at an injection step drawn the same way (what a score
  reads when nothing changed), and each anomaly's AUROCs against those nominal steps from
  their drawn injections on instead of its own earlier steps (the same phase on both sides);
* the alarm (replayed on the recorded scores, before and after): anomalous episodes detected
  (an alarm at or after the injection; one before it is a false alarm), median delay in
  steps, and false alarms per 1,000 steps on --fa-nominal fresh nominal episodes (default
  --nominal; the null rows take the first --nominal of them).

The peers' detectors run beside ours (`benchmarks/peer_detectors.py`: DEXTER's tsfresh
features and isolation forests, DEEDEE's two statistics, PEDM's ensemble dynamics error),
fit on --train nominal episodes of their own (seeds 80000..: DEXTER fits on 50 rollouts),
scored on the same test episodes; `--peers` picks them (DEXTER needs the `peers` extra,
`pip install -e ".[peers]"`; `--dexter-features minimal` where tsfresh's efficient set is
too slow). DEXTER's own numbers beside them are those quoted in issue 24 from DEXTER's result
files (per-step AUROC, max(AUROC, 1 - AUROC)).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import numpy as np
from report import emit

from uaq_monitor.evaluation.shift_eval import STEP_SCORES

CAL_SEED, TEST_SEED, NOMINAL_SEED, PEER_SEED = 0, 90_000, 95_000, 80_000
#: The peers' detectors (``--peers``), as they are named in the tables.
PEERS = {"dexter": "DEXTER", "deedee": "DEEDEE", "pedm": "PEDM"}
#: Where the tables go unless --out says otherwise.
DEFAULT_OUT = "docs/results/peers.md"
#: Steps past the injection that split the anomalous episodes in the alarm table's last
#: columns (the "after" alarm on the episodes that last this long, and on the shorter).
LONG_AFTER = 25
#: The previous release's parts (the "before" alarm).
BEFORE = ("energy", "transition", "observer")


def without_change() -> tuple[str, ...]:
    """Every part but the change scores (the "no change" alarm: what they add)."""
    from uaq_monitor.runtime.alarm import CHANGE_SCORES, PARTS

    return tuple(n for n in PARTS if n not in CHANGE_SCORES)


#: DEXTER's best per-step AUROC (max(AUROC, 1 - AUROC)) as quoted in issue 24, where given:
#: (kind, level) -> (AR(1), AR(2)).
DEXTER = {("ARNO", "Light"): (0.84, 0.88), ("ARNS", "Light"): (0.78, 0.75)}


def injection_range(strength: float) -> tuple[int, int]:
    """DEXTER's draw of the injection step (``train_test_detector_discrete_env.py``)."""
    if strength <= 1.5:
        return 5, 195
    if strength <= 5.0:
        return 5, 145
    return 5, 95


def study(kind: str, level: str, args) -> dict:
    from uaq_monitor.artifact import load_artifact
    from uaq_monitor.envs import make_env
    from uaq_monitor.envs.peers import ANOMALIES, STRENGTHS, env_id
    from uaq_monitor.envs.rollouts import guarded_episode
    from uaq_monitor.evaluation import calibrate as lib
    from uaq_monitor.evaluation.shift_eval import (
        alarm_outcome,
        alarm_trace,
        columns_aurocs,
        false_alarm_check,
    )
    from uaq_monitor.runtime.guard import Guard
    from uaq_monitor.runtime.stream import GuardStream
    from uaq_monitor.runtime.transition import TransitionMonitor

    name = env_id(kind, level)
    art = load_artifact(agent_for(kind, level, args))
    cache = Path(args.cache) / f"{kind}-{level}"
    cache.mkdir(parents=True, exist_ok=True)
    states, source = lib.rollout_states(art, name, 20, CAL_SEED)
    cal = lib.calibrate_model(art, states, source=source, seed=CAL_SEED)
    notes: list[str] = []
    alarms = {}
    dyn = None
    for label, parts in (("after", None), ("before", BEFORE), ("no change", without_change())):
        out = cache / f"cal-{label.replace(' ', '-')}.json"
        rec, n = lib.calibrate_alarm(art, name, episodes=None, seed=CAL_SEED,
                                     rate_per_1000=args.rate, out=out,
                                     calibration=cal, transition_model=dyn, check_episodes=0,
                                     parts=parts)  # fmt: skip
        notes += n
        dyn = cache / "cal-after.dynamics.onnx"
        alarms[label] = rec
    cal = dataclasses.replace(cal, alarm=alarms["after"])
    cal.save(cache / "cal-after.json")
    guard = Guard(art, cal.threshold, calibration=cal, on_ood="abstain")
    guard.transition = TransitionMonitor.load(dyn)
    stream = GuardStream(guard, on_ood="report", on_alarm="report")
    strength = STRENGTHS[kind][level]
    lo, hi = injection_range(strength)
    rng = np.random.default_rng(TEST_SEED)
    row = {"kind": kind, "level": level, "strength": strength,
           "alarm_episodes": alarms["after"]["episodes"],
           "parts": {k: list(v["settings"]) for k, v in alarms.items()},
           "anomalies": {}}  # fmt: skip
    # fresh nominal episodes: the false alarms of every alarm on all of them (played side
    # by side), the AUROCs' null on the first --nominal
    fresh = lib.play_nominal(guard, lambda: make_env(name),
                             [NOMINAL_SEED + i for i in range(fa_episodes(args))])  # fmt: skip
    nominal = fresh[: args.nominal]
    row["nominal_return"] = float(np.mean([ep.ret for ep in fresh]))
    seeds = [NOMINAL_SEED, NOMINAL_SEED + len(fresh) - 1]
    row["false_alarms"] = {k: false_alarm_check(fresh, args.rate, seeds, a["settings"])
                           for k, a in alarms.items()}  # fmt: skip
    peers = fit_peers(stream, name, art.n_actions, args)
    row["null"], against = null_row(nominal, lo, hi, peers, alarms["after"]["settings"])
    for anomaly, coeffs in ANOMALIES.items():
        eps, onsets, seed = [], [], TEST_SEED
        while len(eps) < args.episodes:
            t0 = int(rng.integers(lo, hi))
            env = make_env(name, ar=coeffs, injection=t0)
            ep = guarded_episode(stream, env, seed)
            seed += 1
            if ep.length - t0 < 5:  # DEXTER redraws these
                continue
            eps.append(ep)
            onsets.append(t0)
        # the "after" alarm replayed once: where it fires and its statistic
        traces = [alarm_trace(alarms["after"]["settings"], ep) for ep in eps]
        cols = step_columns(eps, peers, traces)
        out = {"return": float(np.mean([ep.ret for ep in eps])),
               **split(columns_aurocs(cols, onsets))}  # fmt: skip
        if against is not None:
            out["matched"] = split(columns_aurocs(cols, onsets, against))
        for k, a in alarms.items():
            hits = [tr.first for tr in traces] if k == "after" else None
            out[k] = alarm_outcome(a["settings"], eps, onsets, hits)
        # the "after" alarm on the episodes that last LONG_AFTER steps or more past the
        # injection, and on those that end sooner (an anomaly that topples the pole at once
        # leaves an alarm few steps)
        hits = [tr.first for tr in traces]
        out["by_length"] = {}
        for key, long in (("long", True), ("short", False)):
            keep = [i for i, (ep, t) in enumerate(zip(eps, onsets, strict=True))
                    if (ep.length - t >= LONG_AFTER) == long]  # fmt: skip
            sub = alarm_outcome(alarms["after"]["settings"], [eps[i] for i in keep],
                                [onsets[i] for i in keep], [hits[i] for i in keep])  # fmt: skip
            out["by_length"][key] = [sub["detected"], sub["n"]]
        # the stream's own alarm is the "after" alarm, replayed
        own = sum(ep.first_alarm() is not None and ep.first_alarm() >= t
                  for ep, t in zip(eps, onsets, strict=True))  # fmt: skip
        assert own == out["after"]["detected"], (own, out["after"])
        row["anomalies"][anomaly] = out
    row["notes"] = sorted(set(notes))
    return row


def agent_for(kind: str, level: str, args) -> str:
    """--agent, or with ``ppo`` the path of the PPO agent of that world (trained and imported
    into --cache once; reused when there)."""
    if args.agent != "ppo":
        return args.agent
    from sb3_zoo import train_sb3

    from uaq_monitor.envs.peers import env_id, register
    from uaq_monitor.train.sb3 import import_sb3

    register()  # SB3's make_vec_env makes the world by its id
    zoo = Path(args.cache) / "agents" / f"ppo-{kind}-{level}-s0.zip"
    onnx = zoo.with_suffix(".onnx")
    train_sb3("ppo", env_id(kind, level), 0, zoo)
    if not onnx.is_file():
        import_sb3(zoo, onnx, env_id=env_id(kind, level))
    return str(onnx)


def fit_peers(stream, name: str, n_actions: int, args) -> dict:
    """The peers' detectors of ``--peers``, fit on --train nominal episodes of env ``name``
    played by ``stream`` (seeds PEER_SEED..)."""
    import peer_detectors as pd_

    from uaq_monitor.envs import make_env
    from uaq_monitor.envs.rollouts import guarded_episode

    env = make_env(name)
    train = [guarded_episode(stream, env, PEER_SEED + i) for i in range(args.train)]
    obs = [np.asarray(ep.observations, float) for ep in train]
    out = {}
    if "dexter" in args.peers:
        out["dexter"] = pd_.Dexter(args.dexter_features).fit(obs)
    if "deedee" in args.peers:
        out["deedee"] = pd_.Deedee().fit(obs)
    if "pedm" in args.peers:
        from uaq_monitor.runtime.transition import TransitionMonitor
        from uaq_monitor.train.dynamics import export_dynamics, fit_dynamics

        x = np.concatenate([o[:-1] for o in obs]).astype(np.float32)
        y = np.concatenate([o[1:] for o in obs]).astype(np.float32)
        a = np.concatenate([[r.executed_action for r in ep.records][:-1] for ep in train])
        model, record = fit_dynamics(x, a, y, n_actions, kind="ensemble")
        path = Path(args.cache) / f"pedm-{name.replace('/', '_')}.onnx"
        export_dynamics(model, path, env_id=name, fit=record)
        out["pedm"] = TransitionMonitor.load(path)
    return out


def step_columns(eps, peers: dict, traces) -> dict[str, list[np.ndarray]]:
    """Every per-step score of a row's episodes, higher = nominal: ours (:data:`STEP_SCORES`),
    each peer's (``peer:<key>``; theirs are higher = anomalous, negated) and our alarm's
    own statistic (``alarm_statistic``, from the episodes' replayed alarm ``traces``: causal,
    it sees the past, as the peers' windows do theirs)."""
    import peer_detectors as pd_

    from uaq_monitor.evaluation.shift_eval import score_column

    cols = {sc: [score_column(ep, sc) for ep in eps] for sc in STEP_SCORES}
    for key, det in peers.items():
        if key == "pedm":
            scores = [pd_.pedm_scores(det, ep) for ep in eps]
        else:
            scores = det.score_many([np.asarray(ep.observations, float) for ep in eps])
        cols[f"peer:{key}"] = [-np.asarray(c, float) for c in scores]
    cols["alarm_statistic"] = [-tr.statistic for tr in traces]
    return cols


def split(aurocs: dict) -> dict:
    """:func:`~uaq_monitor.evaluation.shift_eval.columns_aurocs`' record as the tables read
    it: ours under ``auroc``, the peers' under ``peers``, the alarm statistic's."""
    return {"auroc": {k: v for k, v in aurocs.items() if k in STEP_SCORES},
            "peers": {k.removeprefix("peer:"): v for k, v in aurocs.items()
                      if k.startswith("peer:")},
            "alarm_statistic": aurocs.get("alarm_statistic")}  # fmt: skip


def fa_episodes(args) -> int:
    """The fresh nominal episodes the false alarms are counted on (--fa-nominal, at least
    --nominal)."""
    return max(args.fa_nominal or 0, args.nominal)


def null_row(nominal, lo: int, hi: int, peers: dict, settings: dict):
    """The null: every per-step AUROC of a row on the fresh nominal episodes, each split at
    an injection step drawn as the anomalous episodes' are (uniform in [lo, hi), its own draws
    from NOMINAL_SEED: :func:`~uaq_monitor.evaluation.shift_eval.drawn_onsets`): what a column
    reads when nothing changed (a score whose nominal level moves along an episode reads
    away from 0.5, both ways under max(A, 1 - A)). Returns ``(record, against)``, against
    the null's columns and onsets for the anomalies' same-phase AUROCs; ``(None, None)``
    where no episode is long enough."""
    from uaq_monitor.evaluation.shift_eval import alarm_trace, columns_aurocs, drawn_onsets

    eps, onsets = drawn_onsets(nominal, lo, hi, NOMINAL_SEED)
    if not eps:
        return None, None
    cols = step_columns(eps, peers, [alarm_trace(settings, ep) for ep in eps])
    return {"n": len(eps), **split(columns_aurocs(cols, onsets))}, (cols, onsets)


def auroc_cell(v) -> str:
    """A per-step AUROC cell: max(A, 1 - A), the one-sided A in brackets where there is one."""
    if v is None:
        return "-"
    return f"{v[0]:.3f}" + ("" if np.isnan(v[1]) else f" ({v[1]:.3f})")


def best_part(aurocs: dict) -> float:
    """Our best part's max(A, 1 - A) among a row's scores."""
    return max(v[0] for v in aurocs.values())


#: The per-step tables' null row (:func:`null_row`), first in each env.
NULL_ROW = "*none (nominal, injection drawn)*"


def with_null(row: dict):
    """``(i, (anomaly, result))`` for the per-step tables: the null first (``i`` -1), then
    the anomalies (``i`` their index, DEXTER's published numbers' too)."""
    if row.get("null"):
        yield -1, (NULL_ROW, row["null"])
    yield from enumerate(row["anomalies"].items())


def table(rows: list[dict], args, wall: float) -> str:
    lines = [
        "# DEXTER's ARNO / ARNS CartPole: per-step AUROC and the shift alarm",
        "",
        f"Produced by `python benchmarks/peers.py --agent {args.agent} --kinds "
        f"{' '.join(args.kinds)} --levels {' '.join(args.levels)} --episodes {args.episodes} "
        f"--nominal {args.nominal} "
        + (f"--fa-nominal {args.fa_nominal} " if args.fa_nominal else "")
        + f"--peers {' '.join(args.peers)} --dexter-features "
        f"{args.dexter_features} --train {args.train}"
        + ("" if args.out == DEFAULT_OUT else f" --out {args.out}")
        + f"` ({wall / 60:.1f} min). Agent: "
        + (
            "a PPO agent per world, trained on its nominal env (SB3, the RL Zoo's CartPole "
            "settings, seed 0) and imported with `uaq import sb3` (score: V(s))"
            if args.agent == "ppo"
            else f"`{args.agent}`"
        )
        + " (greedy). "
        "Test: DEXTER's protocol (see the script's docstring), "
        f"{args.episodes} anomalous episodes per row, seeds {TEST_SEED}.., nothing "
        f"intervening. Alarm: {args.rate} false alarms per 1,000 steps asked, calibrated on "
        f"nominal seeds {CAL_SEED + 10_000}..; false alarms on {fa_episodes(args)} fresh "
        f"nominal episodes (seeds {NOMINAL_SEED}..; the null rows on the first "
        f"{args.nominal}). *before*: the parts {', '.join(BEFORE)}; "
        "*no change*: every part but the change scores (`change1`, `change2`); *after*: every "
        "part.",
        "",
        "Per-step AUROC, DEXTER's way max(A, 1 - A) (one-sided in our score's direction in "
        "brackets; the whiteness and the change scores two-sided only). Each env's first row "
        "is the null: the same AUROCs on the fresh nominal episodes, each split at an "
        "injection step drawn the same way, what a column reads when nothing changed:",
        "",
        "| env | anomaly | energy | transition | observer | whiteness lag 1 | lag 2 | "
        "change lag 1 | lag 2 | best | DEXTER |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        for i, (an, o) in with_null(r):
            cells = [auroc_cell(o["auroc"].get(s)) for s in STEP_SCORES]
            best = best_part(o["auroc"])
            dexter = DEXTER.get((r["kind"], r["level"])) if i >= 0 else None
            lines.append(f"| {r['kind']} {r['level']} ({r['strength']}) | {an} | "
                         + " | ".join(cells) + f" | {best:.3f} | "
                         + ("-" if dexter is None else f"{dexter[i]:.2f}") + " |")  # fmt: skip
    peer_keys = [k for k in PEERS if k in args.peers]
    peer_names = [PEERS[k] + (f" ({args.dexter_features})" if k == "dexter" else "")
                  for k in peer_keys]  # fmt: skip
    if peer_keys:
        lines += [
            "",
            f"The peers' detectors re-run here (fit on {args.train} nominal episodes of their "
            f"own, seeds {PEER_SEED}..; same test episodes), per-step AUROC max(A, 1 - A) "
            "(one-sided, high score = anomalous, in brackets), beside our best part and our "
            "alarm's own statistic (max over its parts of the CUSUM sum over its threshold: "
            "a per-step score that sees the episode's past; the peers' window scores see "
            "their 10-step window, up to 9 steps ahead):",
            "",
            "| env | anomaly | "
            + " | ".join(peer_names)
            + " | ours (best part) | ours (alarm statistic) | DEXTER published |",
            "|---|---|" + "---|" * len(peer_names) + "---|---|---|",
        ]
        for r in rows:
            for i, (an, o) in with_null(r):
                cells = [auroc_cell(o["peers"].get(k)) for k in peer_keys]
                best = best_part(o["auroc"])
                dexter = DEXTER.get((r["kind"], r["level"])) if i >= 0 else None
                st = auroc_cell(o["alarm_statistic"])
                lines.append(f"| {r['kind']} {r['level']} | {an} | " + " | ".join(cells)
                             + f" | {best:.3f} | {st} | "
                             + ("-" if dexter is None else f"{dexter[i]:.2f}") + " |")  # fmt: skip
    if any("matched" in o for r in rows for o in r["anomalies"].values()):
        names = ["ours (best part)", *peer_names, "ours (alarm statistic)"]
        lines += [
            "",
            "The same per-step AUROCs against the fresh nominal episodes' steps from their "
            "drawn injection steps on (the null row's), instead of the anomalous episodes' own "
            "steps before theirs: the same phase of an episode on both sides, so a score whose "
            "nominal level moves along an episode gains nothing from it; max(A, 1 - A), "
            "one-sided in brackets:",
            "",
            "| env | anomaly | " + " | ".join(names) + " |",
            "|---|---|" + "---|" * len(names),
        ]

        for r in rows:
            for an, o in r["anomalies"].items():
                m = o.get("matched")
                if m is None:
                    continue
                cells = [f"{best_part(m['auroc']):.3f}"]
                cells += [auroc_cell(m["peers"].get(k)) for k in peer_keys]
                cells.append(auroc_cell(m["alarm_statistic"]))
                lines.append(f"| {r['kind']} {r['level']} | {an} | " + " | ".join(cells) + " |")
    lines += [
        "",
        "The shift alarm (detected of the anomalous episodes; early: alarms before the "
        "injection; delay: median steps from the injection; the last two columns: the *after* "
        f"alarm's detected among the episodes that last {LONG_AFTER} steps or more after the "
        "injection, and among those that end sooner):",
        "",
        "| env | anomaly | return | before: detected | early | delay | no change: detected | "
        f"early | delay | after: detected | early | delay | {LONG_AFTER}+ steps left | fewer |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]

    def cell(a):
        d = "-" if a["median_delay"] is None else f"{a['median_delay']:.0f}"
        return f"{a['detected']}/{a['n']} | {a['early']} | {d}"

    for r in rows:
        for an, o in r["anomalies"].items():
            (hl, nl), (hs, ns) = o["by_length"]["long"], o["by_length"]["short"]
            lines.append(f"| {r['kind']} {r['level']} | {an} | {o['return']:.1f} | "
                         f"{cell(o['before'])} | {cell(o['no change'])} | "
                         f"{cell(o['after'])} | {hl}/{nl} | {hs}/{ns} |")  # fmt: skip
    lines += ["", "False alarms per 1,000 steps on the fresh nominal episodes (alarmed episodes; "
              "95% interval):", "",
              "| env | nominal return | alarm episodes | false alarms / 1,000 steps: "
              "before | no change | after | parts after |",
              "|---|---|---|---|---|---|---|"]  # fmt: skip

    def fa_cell(check: dict) -> str:  # the rate, its alarmed episodes and 95% interval
        lo, hi = check["interval_per_1000"]
        return (f"{check['per_1000']:.3f} ({check['alarmed']} of {check['episodes']}; "
                f"{lo:.3f}-{hi:.3f})")  # fmt: skip

    for r in rows:
        fa = r["false_alarms"]
        lines.append(f"| {r['kind']} {r['level']} | {r['nominal_return']:.1f} | "
                     f"{r['alarm_episodes']} | {fa_cell(fa['before'])} | "
                     f"{fa_cell(fa['no change'])} | {fa_cell(fa['after'])} | "
                     f"{', '.join(r['parts']['after'])} |")  # fmt: skip
    notes = sorted({n for r in rows for n in r["notes"] if n.startswith(("warning", "note"))})
    if notes:
        lines += ["", "Calibration notes:", "", *[f"- {n}" for n in notes]]
    return "\n".join(lines) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--kinds", nargs="+", default=["ARNO", "ARNS"], choices=["ARNO", "ARNS"])
    ap.add_argument("--levels", nargs="+", default=["Light", "Medium"],
                    choices=["Light", "Medium", "Strong"])  # fmt: skip
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--nominal", type=int, default=100)
    ap.add_argument("--fa-nominal", type=int, default=None,
                    help="nominal episodes for the false alarms (default --nominal)")  # fmt: skip
    ap.add_argument("--rate", type=float, default=0.1)
    ap.add_argument("--agent", default="cartpole-energy-dqn",
                    help="ONNX file or bundled name, or 'ppo': a PPO agent per world")  # fmt: skip
    ap.add_argument("--cache", default=str(Path.home() / ".cache/uaq-monitor/peers"))
    ap.add_argument("--out", default=DEFAULT_OUT)
    ap.add_argument("--json", default=None, help="also write the rows as JSON")
    ap.add_argument("--peers", nargs="*", default=list(PEERS), choices=list(PEERS))
    ap.add_argument("--dexter-features", default="efficient", choices=["efficient", "minimal"])
    ap.add_argument("--train", type=int, default=50, help="the peers' nominal episodes")
    args = ap.parse_args()
    t = time.perf_counter()
    rows = [study(k, lv, args) for k in args.kinds for lv in args.levels]
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1))
    emit(table(rows, args, time.perf_counter() - t), args.out)


if __name__ == "__main__":
    main()

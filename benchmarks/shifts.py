"""Realistic shifts: which detector catches which shift, how fast, at what false-alarm rate.

    python benchmarks/shifts.py --episodes 100 --variants deterministic obs-noise force-jitter

The bundled `cartpole-energy-dqn` plays CartPole-v1 (greedy) under each shift scenario of
`uaq_monitor.envs.shifts` (the demo's seven and the literature's others), switched on at a
step drawn uniformly in [50, 150] per episode, on top of each nominal variant (deterministic,
observation noise, force jitter). Everything is calibrated on nominal episodes of the same
variant only, on seeds apart from the evaluation seeds:

* the dynamics model (`uaq_monitor.train.dynamics`) is fit on --fit-episodes nominal episodes
  (more where they hold fewer transitions than `uaq calibrate` fits on: FIT_TRANSITIONS)
  played with 10% random actions (seeds FIT_SEED..), for coverage;
* thresholds (episode-level rule, TPR 0.95) and CUSUM alarms (`CusumAlarm.calibrate`, target
  --rate false alarms per 1,000 nominal steps) on --cal-episodes nominal episodes (CAL_SEED..);
* evaluation: --episodes episodes per scenario (seeds --eval-seed.., EVAL_SEED by default),
  the nominal row included. Settings of the detectors (the observer's gain, the covariance
  ridge) were chosen on seeds EVAL_SEED..; `--eval-seed 80000` re-checks them on fresh ones.

Detectors: per-state energy (today's Guard), 3-of-5 window on it, CUSUM on the energy, the
one-step transition score and the observer score (`uaq_monitor.train.dynamics`) per step and
with their CUSUMs, the recommended combination (`ShiftAlarm`: a CUSUM on the energy OR the
transition score OR the observer score, each at a third of the false-alarm budget), and a
reference from outside
the method: the distance to the 5 nearest nominal training states (scikit-learn), per state
and with a CUSUM. Per scenario and detector: episodes detected (an alarm at or after the
onset), median and 90th-percentile delay in steps, false alarms per 1,000 nominal steps
(alarm rising edges on the nominal row), and the per-step AUROC with the steps from the
onset on as positives, sign-aware (the detector's own OOD direction, no max(AUROC, 1-AUROC)),
and the same on the nominal row split at the onsets the scenarios draw (the null).
Returns: the agent alone, and under the per-state Guard and the default guarded step (the
fallback once the recommended alarm fires) with a balancing controller as the fallback; on
the nominal row, the price of guarding and the alarm's false alarms in both modes (and
with an alarm calibrated on per-state-fallback episodes: calibration as deployed). With
--fa-nominal N the recommended alarm's false alarms are also counted on N fresh nominal
episodes (seeds FA_SEED..), played side by side in shadow mode with its settings replayed on
their records (`false_alarm_check`, as `uaq calibrate`'s check): the nominal row's count on
--episodes episodes cannot resolve a rate of 0.1 per 1,000 steps (five alarmed episodes in
a hundred, give or take two). Every episode is played by the product's `GuardStream`
(`uaq_monitor.runtime.stream`).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple

import numpy as np
from report import HARMFUL_DROP, emit

#: The run cache's version: raised whenever the code changes a cached run's result (8: the
#: nominal variants' noise follows each episode's seed; 9: each wrapper draws a stream of its
#: own, not the env's nor another wrapper's; 10: the nominal row's per-step AUROCs, the null;
#: 11: the whiteness scores are the autoregression likelihood ratio).
CACHE_VERSION = 11

MODEL = "cartpole-energy-dqn"
FIT_SEED, CAL_SEED, EVAL_SEED = 50_000, 60_000, 70_000
#: The first seed of the fresh nominal episodes the recommended alarm's false alarms are
#: counted on with --fa-nominal (apart from every seed range above).
FA_SEED = 2_000_000
ONSET = (50, 150)
#: The per-step scores (higher = nominal) each detector family is built on.
KINDS = ("energy", "transition", "observer", "kNN")
DETECTORS = (
    "energy",
    "energy 3-of-5",
    "energy CUSUM",
    "transition",
    "transition CUSUM",
    "observer",
    "observer CUSUM",
    "recommended",
    "kNN",
    "kNN CUSUM",
)


@dataclass
class Episode:
    obs: list = field(default_factory=list)  # s_0..s_T (the agent's observations)
    actions: list = field(default_factory=list)  # a_0..a_{T-1}
    ret: float = 0.0
    onset: int = 0


def make_env(variant: str, scenario: str, onset: int, seed: int):
    import gymnasium as gym

    from uaq_monitor.envs.shifts import NominalVariant, ShiftedCartPole

    return ShiftedCartPole(NominalVariant(gym.make("CartPole-v1"), variant, seed), scenario,
                           onset, seed=seed)  # fmt: skip


def play(act, variant: str, scenario: str, seed: int, onset: int, eps: float = 0.0) -> Episode:
    """One unguarded episode of ``act`` (obs -> action), with ``eps`` random actions."""
    rng = np.random.default_rng(seed)
    env = make_env(variant, scenario, onset, seed)
    obs, _ = env.reset(seed=seed)
    ep, done = Episode(onset=onset), False
    while not done:
        ep.obs.append(np.asarray(obs, np.float32))
        a = int(rng.integers(2)) if rng.random() < eps else act(obs)
        obs, r, term, trunc, _ = env.step(a)
        ep.actions.append(a)
        ep.ret += float(r)
        done = term or trunc
    ep.obs.append(np.asarray(obs, np.float32))
    return ep


def onset_of(rng: np.random.Generator) -> int:
    return int(rng.integers(ONSET[0], ONSET[1] + 1))


def rising_edges(flags: np.ndarray) -> int:
    f = np.asarray(flags, bool)
    return int(f[0]) + int((f[1:] & ~f[:-1]).sum()) if f.size else 0


def auroc(pos: np.ndarray, neg: np.ndarray) -> float:
    """P(stat of a post-onset step > stat of a pre-onset step), ties count half (higher
    stat = more OOD, in each detector's own direction)."""
    from sklearn.metrics import roc_auc_score

    pos, neg = pos[np.isfinite(pos)], neg[np.isfinite(neg)]
    if not pos.size or not neg.size:
        return float("nan")
    y = np.r_[np.ones(pos.size), np.zeros(neg.size)]
    return float(roc_auc_score(y, np.r_[pos, neg]))


def part_statistic(values: np.ndarray, c, first_missing: bool) -> np.ndarray:
    """The CUSUM path of one part's scores along an episode, by the product's rule: a missing
    score (a transition score on the first step) leaves the sum alone; a NaN elsewhere is a
    score the model could not give (the largest step)."""
    v = np.asarray(values, float)
    out = np.zeros(len(v))
    start = 1 if first_missing else 0
    out[start:] = c.statistic(v[start:], c.mu, c.sigma, c.k, c.max_z, c.leak)
    return out


class Job(NamedTuple):
    """One variant's run: what its result depends on (its cache key but ``cache``)."""

    variant: str
    scenarios: list[str]
    episodes: int
    fit_eps: int
    cal_eps: int
    alarm_eps: int | None
    rate: float
    eval_seed: int
    cache: str
    parts: tuple[str, ...] | None
    dyn: str
    confidence: float | None


def run_path(job: Job) -> Path:
    """The cached result of one variant's run; the run's dynamics model lies beside it
    (:func:`dynamics_path`)."""
    tag = "" if job.parts is None else "-" + "+".join(job.parts)
    tag += "" if job.confidence is None else f"-confidence{job.confidence:g}"
    key = (f"{job.variant}-{job.episodes}-{job.fit_eps}-{job.cal_eps}-{job.alarm_eps}-"
           f"{job.rate}-{job.eval_seed}{tag}-{'_'.join(job.scenarios)}-{job.dyn}")  # fmt: skip
    # the scenario list makes the key longer than a file name may be: its digest names it
    digest = hashlib.sha256(key.encode()).hexdigest()[:16]
    return Path(job.cache) / f"{job.variant}-{digest}-v{CACHE_VERSION}.json"


def dynamics_path(run: Path) -> Path:
    """The dynamics model of the run cached at ``run`` (one file per run: runs of one
    variant with other settings, side by side or later, leave it alone)."""
    return run.with_name(f"dynamics-{run.stem}.onnx")


def run_variant(job: Job) -> dict:
    (variant, scenarios, episodes, fit_eps, cal_eps, alarm_eps, rate, eval_seed, cache, parts,
     dyn, confidence) = job  # fmt: skip
    path = run_path(job)
    if path.is_file():
        return json.loads(path.read_text())
    import dataclasses

    from sklearn.neighbors import NearestNeighbors

    from uaq_monitor import Guard
    from uaq_monitor.artifact import load_artifact
    from uaq_monitor.envs.fallbacks import cartpole_balance
    from uaq_monitor.envs.rollouts import guarded_episode, plays_on
    from uaq_monitor.evaluation.calibrate import (
        FIT_TRANSITIONS,
        MAX_FIT_EPISODES,
        nominal_stream_alarm,
    )
    from uaq_monitor.runtime.alarm import CusumAlarm, WindowAlarm
    from uaq_monitor.runtime.calibration import calibrate_scores, observation_bounds
    from uaq_monitor.runtime.scoring import greedy_policy
    from uaq_monitor.runtime.stream import GuardStream
    from uaq_monitor.runtime.transition import TransitionMonitor
    from uaq_monitor.train.dynamics import export_dynamics, fit_dynamics

    t0 = time.perf_counter()
    art = load_artifact(MODEL)
    policy = greedy_policy(art)

    def act(obs):
        return int(policy(np.asarray(obs, np.float32)[None])[0])

    # --- fit on nominal transitions ---
    fit, steps = [], 0
    while plays_on(len(fit), steps, fit_eps, FIT_TRANSITIONS, MAX_FIT_EPISODES):
        fit.append(play(act, variant, "none", FIT_SEED + len(fit), 0, eps=0.1))
        steps += len(fit[-1].actions)
    x = np.concatenate([np.stack(e.obs[:-1]) for e in fit])
    a = np.concatenate([np.asarray(e.actions) for e in fit])
    y = np.concatenate([np.stack(e.obs[1:]) for e in fit])
    model, record = fit_dynamics(x, a, y, art.n_actions, kind=dyn)
    dyn_path = dynamics_path(path)
    export_dynamics(model, dyn_path, env_id="CartPole-v1", fit=record)
    monitor = TransitionMonitor.load(dyn_path)
    knn = NearestNeighbors(n_neighbors=5).fit(x)

    # --- calibrate on nominal episodes, played by the product's guarded step ---
    def nominal_env():
        return make_env(variant, "none", 10**6, CAL_SEED)

    cal_seeds = [CAL_SEED + i for i in range(cal_eps)]
    shadow = Guard(art, 0.0, on_ood="abstain")  # the threshold does not change what is played
    shadow.transition = monitor
    played = [guarded_episode(GuardStream(shadow, on_ood="report", on_alarm="report"),
                              nominal_env(), sd) for sd in cal_seeds]  # fmt: skip
    states = np.concatenate([np.stack(ep.observations) for ep in played])
    labels = np.concatenate([np.full(ep.length, i) for i, ep in enumerate(played)])
    energy_cal = calibrate_scores(np.concatenate([ep.column("energy") for ep in played]),
                                  model_sha256=art.sha256, episodes=labels)  # fmt: skip
    energy_cal.bounds = observation_bounds(states)
    guard = Guard(art, energy_cal.threshold, calibration=energy_cal,
                  fallback_policy=cartpole_balance)  # fmt: skip
    guard.transition = monitor
    # the recommended alarm on as many nominal episodes as the rate needs (--alarm-episodes)
    notes: list[str] = []
    recommended, rec_played = nominal_stream_alarm(guard, nominal_env, CAL_SEED, rate,
                                                   episodes=alarm_eps, parts=parts,
                                                   notes=notes, confidence=confidence)  # fmt: skip
    # the alarm for a deployment that falls back on every per-state OOD decision
    as_deployed, dep_played = nominal_stream_alarm(guard, nominal_env, CAL_SEED, rate,
                                                   episodes=alarm_eps, parts=parts,
                                                   on_ood="fallback", notes=notes,
                                                   confidence=confidence)  # fmt: skip

    def with_alarm(alarm) -> Guard:
        g = Guard(art, energy_cal.threshold, fallback_policy=cartpole_balance,
                  calibration=dataclasses.replace(energy_cal, alarm={
                      "settings": alarm.to_dict(), "rate_per_1000": rate}))  # fmt: skip
        g.transition = monitor
        return g

    product, product_fb = with_alarm(recommended), with_alarm(as_deployed)

    def scores(ep) -> dict[str, np.ndarray]:
        s = np.stack(ep.observations)
        return {"energy": ep.column("energy"), "transition": ep.column("transition_score"),
                "observer": ep.column("observer_score"),
                "kNN": -knn.kneighbors(s)[0].mean(axis=1)}  # fmt: skip

    cal = [scores(ep) for ep in played]
    thr, cusum = {}, {}
    for key in KINDS:
        per_ep = [c[key][np.isfinite(c[key])] for c in cal]
        lab = np.concatenate([np.full(len(v), i) for i, v in enumerate(per_ep)])
        thr[key] = calibrate_scores(np.concatenate(per_ep), model_sha256="-",
                                    episodes=lab).threshold  # fmt: skip
        cusum[key] = CusumAlarm.calibrate(per_ep, rate)

    def alarms(sc: dict[str, np.ndarray], ep) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """detector -> (alarm flags [T], OOD statistic [T], higher = more OOD)."""
        out = {}
        for key in KINDS:
            v = sc[key]
            out[key] = (np.where(np.isfinite(v), v < thr[key], False), -v)
            stat = part_statistic(v, cusum[key], key in ("transition", "observer"))
            out[f"{key} CUSUM"] = (np.maximum.accumulate(stat > cusum[key].h), stat)
        w = WindowAlarm()
        out["energy 3-of-5"] = (np.array([w.update(f) for f in out["energy"][0]]),
                                -sc["energy"])  # fmt: skip
        # the product's alarm, as the shadow stream raised it; its statistic: the largest
        # part's sum over its threshold
        stat = np.zeros(len(sc["energy"]))
        for part in ("energy", "transition", "observer"):
            c = getattr(recommended, part)
            stat = np.maximum(stat, part_statistic(sc[part], c, part != "energy") / c.h)
        out["recommended"] = (ep.column("alarm") > 0, stat)
        return out

    rows = {}
    for sc_name in scenarios:
        rng = np.random.default_rng(eval_seed)
        per = {d: {"detected": [], "delay": [], "pos": [], "neg": [], "edges": 0}
               for d in DETECTORS}  # fmt: skip
        rets, steps, g_state, g_rec = [], 0, [], []
        fa = {"per-state (alarm for report)": [0, 0], "per-state (alarm as deployed)": [0, 0]}
        for i in range(episodes):
            seed = eval_seed + i
            drawn = onset_of(rng)  # on the nominal row, where the null splits the episode
            onset = drawn if sc_name != "none" else 10**9
            start = min(onset, 10**6)

            def env():
                return make_env(variant, sc_name, start, seed)  # noqa: B023

            ep = guarded_episode(GuardStream(product, on_ood="report", on_alarm="report"),
                                 env(), seed)  # fmt: skip
            rets.append(ep.ret)
            sc = scores(ep)
            steps += ep.length
            for det, (flags, stat) in alarms(sc, ep).items():
                p = per[det]
                if sc_name == "none":
                    p["edges"] += rising_edges(flags)
                    p["pos"].append(stat[drawn:])
                    p["neg"].append(stat[:drawn])
                    continue
                hit = np.flatnonzero(flags[onset:]) if onset < len(flags) else np.array([])
                p["detected"].append(hit.size > 0)
                if hit.size:
                    p["delay"].append(int(hit[0]))
                p["pos"].append(stat[onset:])
                p["neg"].append(stat[:onset])
            st = guarded_episode(GuardStream(product, on_ood="fallback", on_alarm="report"),
                                 env(), seed)  # fmt: skip
            g_state.append(st.ret)
            g_rec.append(guarded_episode(GuardStream(product), env(), seed).ret)
            if sc_name == "none":
                st_fb = guarded_episode(GuardStream(product_fb, on_ood="fallback",
                                                    on_alarm="report"), env(), seed)  # fmt: skip
                for key, e in (("per-state (alarm for report)", st),
                               ("per-state (alarm as deployed)", st_fb)):  # fmt: skip
                    fa[key][0] += e.first_alarm() is not None
                    fa[key][1] += e.length
        row = {"return": float(np.mean(rets)), "return_guarded_state": float(np.mean(g_state)),
               "return_guarded_recommended": float(np.mean(g_rec)), "steps": steps,
               "detectors": {}}  # fmt: skip
        if sc_name == "none":
            row["false_alarms_guarded"] = {k: 1000.0 * n / t for k, (n, t) in fa.items()}
        for det, p in per.items():
            pos = np.concatenate(p["pos"]) if p["pos"] else np.array([])
            neg = np.concatenate(p["neg"]) if p["neg"] else np.array([])
            if sc_name == "none":
                row["detectors"][det] = {"false_alarms_per_1000": 1000.0 * p["edges"] / steps,
                                         "auroc": auroc(pos, neg)}  # fmt: skip
                continue
            d = np.asarray(p["delay"], float)
            row["detectors"][det] = {
                "detected": float(np.mean(p["detected"])),
                "delay_median": float(np.median(d)) if d.size else float("nan"),
                "delay_p90": float(np.quantile(d, 0.9)) if d.size else float("nan"),
                "auroc": auroc(pos, neg),
            }
        rows[sc_name] = row
        print(f"  {variant:13s} {sc_name:18s} return {row['return']:6.1f} "
              f"recommended: {row['detectors']['recommended']}", flush=True)  # fmt: skip
    result = {"variant": variant, "rows": rows, "thresholds": thr,
              "cusum": {k: c.to_dict() for k, c in cusum.items()},
              "recommended": recommended.to_dict(), "as_deployed": as_deployed.to_dict(),
              "alarm_episodes": [len(rec_played), len(dep_played)], "notes": notes,
              "fit": record, "seconds": time.perf_counter() - t0}  # fmt: skip
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(result, indent=1))
    return result


def fresh_false_alarms(job: Job, result: dict, n: int) -> dict:
    """The recommended alarm of the run ``job`` (its cached ``result``) on ``n`` fresh
    nominal episodes of its variant (seeds :data:`FA_SEED`..): played side by side by the
    guarded step in shadow mode, the alarm's settings replayed on their records
    (``false_alarm_check``; it only reports, so what is played does not depend on it).
    Cached beside the run."""
    run = run_path(job)
    path = run.with_name(f"{run.stem}-fa{n}.json")
    if path.is_file():
        return json.loads(path.read_text())
    from uaq_monitor import Guard
    from uaq_monitor.artifact import load_artifact
    from uaq_monitor.evaluation.calibrate import play_nominal
    from uaq_monitor.evaluation.shift_eval import false_alarm_check
    from uaq_monitor.runtime.transition import TransitionMonitor

    variant, rate = job.variant, job.rate
    if not dynamics_path(run).is_file():
        raise SystemExit(f"{run} was cached without its own dynamics model "
                         f"({dynamics_path(run).name}): delete it to run it again")  # fmt: skip
    shadow = Guard(load_artifact(MODEL), 0.0, on_ood="abstain")  # report: nothing changes
    shadow.transition = TransitionMonitor.load(dynamics_path(run))
    seeds = list(range(FA_SEED, FA_SEED + n))
    fresh = play_nominal(shadow, lambda: make_env(variant, "none", 10**6, FA_SEED), seeds)
    check = false_alarm_check(fresh, rate, seeds, result["recommended"])
    path.write_text(json.dumps(check, indent=1))
    return check


def f(v: float, fmt: str) -> str:
    return "-" if v is None or v != v else format(v, fmt)


def tables(results: list[dict], a) -> str:
    from uaq_monitor.runtime.transition import model_choice_text

    lines = [
        f"# Realistic shifts: {MODEL} on CartPole-v1, {a.episodes} episodes per scenario",
        "",
        f"Produced by `python benchmarks/shifts.py --episodes {a.episodes} --variants "
        f"{' '.join(a.variants)} --rate {a.rate} --eval-seed {a.eval_seed} --dynamics "
        f"{a.dynamics}"
        + (f" --alarm-episodes {a.alarm_episodes}" if a.alarm_episodes else "")
        + (f" --alarm-confidence {a.alarm_confidence}" if a.alarm_confidence else "")
        + (f" --fa-nominal {a.fa_nominal}" if a.fa_nominal else "")
        + "`. Onset uniform in "
        f"[{ONSET[0]}, {ONSET[1]}] per episode; evaluation seeds {a.eval_seed}.., calibration "
        f"seeds {CAL_SEED}.. "
        f"({a.cal_episodes} nominal episodes; the recommended alarm's: "
        + ", ".join(f"{r['variant']} {r['alarm_episodes'][0]}" for r in results)
        + f"), dynamics fit seeds {FIT_SEED}.. "
        f"({a.fit_episodes} nominal episodes, 10% random actions). CUSUM alarms calibrated for "
        f"{a.rate} false alarms per 1,000 nominal steps (the recommended alarm: the product's "
        "`ShiftAlarm`, its parts calibrated jointly on episodes played by the guarded step, "
        "raised by a shadow `GuardStream`: exactly what the product does). "
        "Cells: episodes detected (median delay in steps); the nominal row: false alarms per "
        "1,000 steps. Returns: the agent alone / with the fallback on every per-state OOD "
        "decision / under the default guarded step (per-state decisions reported, the "
        "fallback once the alarm fires); fallback: `cartpole_balance`.",
    ]
    for res in results:
        lines += ["", f"## Nominal variant: {res['variant']}", "",
                  f"Dynamics model: {model_choice_text(res['fit'])}.", "",
                  "| scenario | " + " | ".join(DETECTORS) + " | return alone / state / rec. |",
                  "|---" * (len(DETECTORS) + 2) + "|"]  # fmt: skip
        for sc, row in res["rows"].items():
            cells = []
            for det in DETECTORS:
                d = row["detectors"][det]
                if sc == "none":
                    cells.append(f"{d['false_alarms_per_1000']:.2f} FA/1k")
                else:
                    cells.append(f"{d['detected']:.0%} ({f(d['delay_median'], '.0f')})")
            lines.append(
                f"| {sc} | " + " | ".join(cells) + f" | {row['return']:.0f} / "
                f"{row['return_guarded_state']:.0f} / {row['return_guarded_recommended']:.0f} |"
            )
        lines += ["", "Per-step AUROC (post-onset steps positive; sign-aware) and the 90th "
                  "percentile of the delay; the first row is the null: the nominal episodes "
                  "split at the onsets the scenarios draw (the same draws, seed by seed), what "
                  "a column reads when nothing changed:", "",
                  "| scenario | " + " | ".join(DETECTORS) + " |",
                  "|---" * (len(DETECTORS) + 1) + "|"]  # fmt: skip
        for sc, row in res["rows"].items():
            dets = row["detectors"]
            if sc == "none":  # the null: nominal episodes split at the onsets drawn
                cells = [f(dets[d]["auroc"], ".3f") for d in DETECTORS]
                lines.append("| *none (nominal, onset drawn)* | " + " | ".join(cells) + " |")
                continue
            cells = [f"{f(dets[d]['auroc'], '.3f')} (p90 {f(dets[d]['delay_p90'], '.0f')})"
                     for d in DETECTORS]  # fmt: skip
            lines.append(f"| {sc} | " + " | ".join(cells) + " |")
        none = res["rows"].get("none")
        if none is not None:
            alone = none["return"]
            fa = none["false_alarms_guarded"]
            lines += ["", "The price of guarding on nominal episodes: return "
                      f"{none['return_guarded_recommended']:.1f} under the default guarded step "
                      f"({none['return_guarded_recommended'] / alone:.1%} of {alone:.1f} "
                      f"alone), {none['return_guarded_state']:.1f} with the per-state fallback "
                      f"({none['return_guarded_state'] / alone:.1%}). The alarm's false alarms "
                      "per 1,000 nominal steps: "
                      f"{fa_text(none, a.episodes)} with nothing intervening before it "
                      "(shadow mode and the default), "
                      f"{fa['per-state (alarm for report)']:.2f} under the per-state fallback "
                      "with that same alarm, "
                      f"{fa['per-state (alarm as deployed)']:.2f} with an alarm calibrated "
                      "on episodes played with the per-state fallback (as deployed)."]  # fmt: skip
            if res.get("fresh_false_alarms"):
                lines[-1] += " " + fresh_text(res["fresh_false_alarms"])
        lines.append(f"\nRun time {res['seconds']:.0f} s.")
    lines += ["", "## Targets", "", *target_lines(results)]
    return "\n".join(lines) + "\n"


def fa_text(none: dict, episodes: int) -> str:
    """The recommended alarm's false alarms on the nominal row of ``episodes`` episodes, with
    the alarmed episodes and their 95% interval (it latches: one alarm an episode at most)."""
    from uaq_monitor.evaluation.shift_eval import rate_interval

    d = none["detectors"]["recommended"]
    alarmed = round(d["false_alarms_per_1000"] * none["steps"] / 1000)  # its rising edges
    lo, hi = rate_interval(alarmed, episodes, none["steps"])
    return (f"{d['false_alarms_per_1000']:.2f} ({alarmed} of {episodes} episodes; 95% "
            f"interval {lo:.2f}-{hi:.2f})")  # fmt: skip


def fresh_text(check: dict) -> str:
    """The recommended alarm's false alarms on the fresh nominal episodes of --fa-nominal."""
    lo, hi = check["interval_per_1000"]
    return (f"On {check['episodes']} fresh nominal episodes (seeds {check['seeds'][0]}.."
            f"{check['seeds'][1]}) it raises {check['per_1000']:.3f} per 1,000 steps "
            f"({check['alarmed']} alarmed; 95% interval {lo:.3f}-{hi:.3f}), asked "
            f"{check['asked_per_1000']:g}.")  # fmt: skip


def target_lines(results: list[dict]) -> list[str]:
    """The issue's targets for the recommended alarm, checked per nominal variant: >= 95% of
    the episodes of every scenario whose shift lowers the unguarded return by more than 10%
    detected, median delay <= 25 steps, <= 1 false alarm per 1,000 nominal steps (counted on
    the fresh episodes of --fa-nominal where there are, else on the nominal row); gravity x5
    and wind caught; better detection than per-state energy on every scenario."""
    out = []
    for res in results:
        rows = res["rows"]
        base = rows["none"]["return"]
        fresh = res.get("fresh_false_alarms")
        fa = (fresh["per_1000"] if fresh else
              rows["none"]["detectors"]["recommended"]["false_alarms_per_1000"])  # fmt: skip
        if fresh:
            asked = fresh["asked_per_1000"]
            counted = (
                f"on {fresh['episodes']} fresh nominal episodes, "
                + ("at or under" if fa <= asked else "over")
                + f" the asked {asked:g}"
            )
        else:
            counted = "on the nominal row"
        harmful = [sc for sc, r in rows.items()
                   if sc != "none" and r["return"] < (1 - HARMFUL_DROP) * base]  # fmt: skip
        misses = []
        for sc in harmful:
            d = rows[sc]["detectors"]["recommended"]
            if d["detected"] < 0.95 or not d["delay_median"] <= 25:
                misses.append(f"{sc} ({d['detected']:.0%}, median delay "
                              f"{f(d['delay_median'], '.0f')})")  # fmt: skip
        must = {sc: rows[sc]["detectors"]["recommended"]["detected"]
                for sc in ("physics-gravity", "wind") if sc in rows}  # fmt: skip
        behind = [sc for sc, r in rows.items() if sc != "none"
                  and r["detectors"]["recommended"]["detected"]
                  < r["detectors"]["energy"]["detected"]]  # fmt: skip
        out += [
            f"- {res['variant']}: {fa:.{3 if fresh else 2}f} false alarms per 1,000 nominal "
            f"steps {counted} "
            f"({'met' if fa <= 1 else 'missed'}: <= 1; aim 0.1). Shifts that lower the return "
            f"by more than 10% (from {base:.0f}): {', '.join(harmful) or 'none'}; "
            + (
                f"missed the 95% / 25-step target: {'; '.join(misses)}."
                if misses
                else "all detected in >= 95% of episodes with a median delay <= 25 steps."
            )
            + " Gravity x5 / wind detected in "
            + " / ".join(f"{v:.0%}" for v in must.values())
            + ". Detected less often than by per-state energy (which runs at "
            f"{rows['none']['detectors']['energy']['false_alarms_per_1000']:.1f} false alarms "
            f"per 1,000 steps): {', '.join(behind) or 'none'}."
        ]
    return out


def main() -> None:
    from uaq_monitor.envs.shifts import MORE_SCENARIOS, SCENARIOS, NominalVariant
    from uaq_monitor.train.dynamics import DYNAMICS_KINDS

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--fit-episodes", type=int, default=50)
    ap.add_argument(
        "--cal-episodes",
        type=int,
        default=200,
        help="nominal episodes of the thresholds and the single-score CUSUMs",
    )
    ap.add_argument("--alarm-episodes", type=int, default=None,
                    help="nominal episodes of the recommended alarm (default: as many as the "
                    "rate needs, as `uaq calibrate`)")  # fmt: skip
    ap.add_argument("--rate", type=float, default=0.1, help="CUSUM false alarms per 1,000 steps")
    ap.add_argument("--variants", nargs="+", default=list(NominalVariant.VARIANTS))
    ap.add_argument("--scenarios", nargs="+", default=["none", *SCENARIOS, *MORE_SCENARIOS])
    ap.add_argument("--eval-seed", type=int, default=EVAL_SEED)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--runs-dir", default=str(Path.home() / ".cache/uaq-monitor/shifts"))
    ap.add_argument("--out", default=None)
    ap.add_argument("--parts", nargs="+", default=None,
                    help="the recommended alarm's parts (default: all; the previous release's: "
                    "energy transition observer)")  # fmt: skip
    ap.add_argument("--dynamics", default="auto", choices=DYNAMICS_KINDS,
                    help="the dynamics model to fit, as uaq calibrate --dynamics")  # fmt: skip
    ap.add_argument("--fa-nominal", type=int, default=0,
                    help="also count the recommended alarm's false alarms on this many fresh "
                    "nominal episodes (seeds FA_SEED..)")  # fmt: skip
    ap.add_argument("--alarm-confidence", type=float, default=None,
                    help="the recommended alarm as `uaq calibrate --alarm-confidence` sets it "
                    "(default: the rate on average over calibrations)")  # fmt: skip
    a = ap.parse_args()
    jobs = [Job(v, a.scenarios, a.episodes, a.fit_episodes, a.cal_episodes, a.alarm_episodes,
                a.rate, a.eval_seed, a.runs_dir, a.parts and tuple(a.parts), a.dynamics,
                a.alarm_confidence) for v in a.variants]  # fmt: skip
    with ProcessPoolExecutor(max_workers=a.jobs) as pool:
        results = list(pool.map(run_variant, jobs))
        if a.fa_nominal:
            checks = pool.map(fresh_false_alarms, jobs, results, [a.fa_nominal] * len(jobs))
            for res, check in zip(results, checks, strict=True):
                res["fresh_false_alarms"] = check
    emit(tables(results, a), a.out)


if __name__ == "__main__":
    main()

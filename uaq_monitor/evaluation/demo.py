"""The guarded demo: the bundled CartPole agent under the Guard, with shifts injected partway
through each episode, and a table of what the monitor caught.

Per scenario and episode (seed s): the episode is played twice from the same seed, once by the
agent alone and once under the Guard, whose fallback is a simple balancing controller
(push towards where the pole falls). Reported per scenario:

* detection rate: episodes with an alarm at or after the onset, among those still running at
  the onset; * delay: median steps from the onset to that first alarm;
* false alarms per 1,000 in-distribution steps: alarms before the onset;
* the return with and without the guard.

Alarms are given three ways: per state (the Guard's own decision: calibrated to flag 5% of ID
states), windowed (``WindowAlarm``: at least 3 of the last 5 states OOD) and the episode-level
shift alarm (``ShiftAlarm``: a CUSUM on the energy, the transition or the observer score,
latched; from the calibration, or calibrated here on 50 nominal episodes for 0.1 false alarms
per 1,000 steps when the calibration has none), read on the agent-alone run (a shadow
stream: what the monitor sees of the shift, before any intervention changes the states). The
guarded run is the product's default guarded step (:mod:`uaq_monitor.runtime.stream`): every
per-state decision reported, the fallback taken once the shift alarm fires.
"""

from __future__ import annotations

import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from uaq_monitor.envs.fallbacks import cartpole_balance
from uaq_monitor.envs.rollouts import guarded_episode
from uaq_monitor.envs.shifts import SCENARIOS, ShiftedCartPole
from uaq_monitor.runtime.alarm import WindowAlarm
from uaq_monitor.runtime.guard import Guard
from uaq_monitor.runtime.stream import GuardStream

#: The demo's fallback (a balancing controller that needs no model).
balance_controller = cartpole_balance


@dataclass
class EpisodeTrace:
    energy: list[float] = field(default_factory=list)
    ood: list[bool] = field(default_factory=list)
    window: list[bool] = field(default_factory=list)
    shift: list[bool] = field(default_factory=list)  # the episode-level shift alarm, latched
    guarded_return: float = 0.0
    plain_return: float = 0.0


def _first_alarm(flags: list[bool], onset: int) -> int | None:
    hits = np.flatnonzero(np.asarray(flags[onset:], dtype=bool))
    return int(hits[0]) if hits.size else None


def play(guard: Guard, scenario: str, seed: int, onset: int, max_steps: int = 500) -> EpisodeTrace:
    """One episode played twice from ``seed``: by the agent alone (the stream in shadow mode:
    nothing executed differs; its records are what the monitor sees of the shift, so the
    alarms are read there) and under the product's default guarded step
    (:class:`~uaq_monitor.runtime.stream.GuardStream`: per-state decisions reported, the
    fallback once the shift alarm fires), for the return."""
    import gymnasium as gym

    tr = EpisodeTrace()
    for guarded in (False, True):
        env = ShiftedCartPole(gym.make("CartPole-v1", max_episode_steps=max_steps), scenario,
                              onset, seed=seed)  # fmt: skip
        modes = {} if guarded else {"on_ood": "report", "on_alarm": "report"}
        ep = guarded_episode(GuardStream(guard, **modes), env, seed)
        env.close()
        if guarded:
            tr.guarded_return = ep.ret
            continue
        tr.plain_return = ep.ret
        window = WindowAlarm()
        for r in ep.records:
            tr.energy.append(r.energy)
            tr.ood.append(not r.in_distribution)
            tr.window.append(window.update(not r.in_distribution))
            if r.alarm is not None:
                tr.shift.append(r.alarm)
    return tr


def summarise(traces: list[EpisodeTrace], onset: int, flags: str) -> dict[str, float]:
    """Detection rate, median delay and false alarms per 1,000 pre-onset steps of one kind of
    alarm flags (a latched alarm counts one false alarm, not one per latched step)."""
    running = [t for t in traces if len(t.ood) > onset]
    firsts = [_first_alarm(getattr(t, flags), onset) for t in running]
    detected = [f for f in firsts if f is not None]
    pre_steps = sum(min(len(t.ood), onset) for t in traces)

    def alarms(f: np.ndarray) -> int:
        return (
            int(f[0]) + int(np.sum(f[1:] & ~f[:-1]))
            if flags == "shift" and f.size
            else int(np.sum(f))
        )

    pre_alarms = sum(alarms(np.asarray(getattr(t, flags)[:onset], bool)) for t in traces)
    return {
        "detection_rate": len(detected) / len(running) if running else float("nan"),
        "delay": float(np.median(detected)) if detected else float("nan"),
        "false_alarms_per_1000": 1000.0 * pre_alarms / pre_steps if pre_steps else float("nan"),
    }


def run_demo(
    model: str = "cartpole-energy-dqn",
    *,
    scenarios: tuple[str, ...] = SCENARIOS,
    episodes: int = 10,
    onset: int = 100,
    seed: int = 0,
    out_png: str | Path | None = "uaq-demo.png",
    progress: bool = True,
    calibration: str | Path | None = None,
) -> tuple[list[dict], str]:
    """Run the demo; returns the rows and the table (markdown) and writes the PNG.

    ``calibration`` is the model's calibration file (a bundled model brings its own)."""
    guard = Guard.load(model, calibration, fallback_policy=balance_controller)
    if guard.artifact.metadata["env_id"] not in ("CartPole-v0", "CartPole-v1"):
        raise ValueError(f"the demo drives CartPole; {model} was trained on "
                         f"{guard.artifact.metadata['env_id']}")  # fmt: skip
    tmp = None
    if guard.new_alarm() is None:  # a calibration without the shift alarm: calibrate one here
        tmp = tempfile.TemporaryDirectory(prefix="uaq-demo-")
        _calibrate_alarm_into(guard, Path(tmp.name), seed)
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=len(scenarios) * episodes, unit="episode", desc="uaq demo")
    rows, examples = [], {}
    for sc in scenarios:
        traces = []
        for i in range(episodes):
            traces.append(play(guard, sc, seed + i, onset))
            if bar is not None:
                bar.update()
        examples[sc] = traces[0]
        per_state = summarise(traces, onset, "ood")
        windowed = summarise(traces, onset, "window")
        shifted = summarise(traces, onset, "shift")
        rows.append({
            "scenario": sc,
            "episodes": episodes,
            **{f"state_{k}": v for k, v in per_state.items()},
            **{f"window_{k}": v for k, v in windowed.items()},
            **{f"shift_{k}": v for k, v in shifted.items()},
            "return_plain": float(np.mean([t.plain_return for t in traces])),
            "return_guarded": float(np.mean([t.guarded_return for t in traces])),
        })  # fmt: skip
    if bar is not None:
        bar.close()
    if tmp is not None:
        tmp.cleanup()
    table = format_table(rows, guard, episodes, onset, seed)
    if out_png is not None:
        plot(examples, guard.threshold, onset, out_png)
    return rows, table


def format_table(rows: list[dict], guard: Guard, episodes: int, onset: int, seed: int) -> str:
    def f(v: float, fmt: str) -> str:
        return "-" if v != v else format(v, fmt)

    lines = [
        f"Model {guard.artifact.name} (threshold {guard.threshold:.2f}), CartPole-v1, "
        f"{episodes} episodes per scenario (seeds {seed}..{seed + episodes - 1}), "
        f"shift from step {onset}.",
        "",
        "| scenario | detected (state / 3-of-5 / shift alarm) | delay, steps "
        "| false alarms per 1k ID steps | return: agent alone | return: guarded |",
        "|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['scenario']} | {f(r['state_detection_rate'], '.0%')} / "
            f"{f(r['window_detection_rate'], '.0%')} / {f(r['shift_detection_rate'], '.0%')} | "
            f"{f(r['state_delay'], '.0f')} / {f(r['window_delay'], '.0f')} / "
            f"{f(r['shift_delay'], '.0f')} | {f(r['state_false_alarms_per_1000'], '.1f')} / "
            f"{f(r['window_false_alarms_per_1000'], '.1f')} / "
            f"{f(r['shift_false_alarms_per_1000'], '.1f')} | {r['return_plain']:.1f} | "
            f"{r['return_guarded']:.1f} |"
        )
    return "\n".join(lines) + "\n"


def plot(examples: dict[str, EpisodeTrace], threshold: float, onset: int, out: str | Path) -> None:
    """Energy over time of each scenario's first episode (the agent alone, monitored): the
    threshold, the onset, the steps the Guard flagged (red ticks), the 3-of-5 window alarm
    (shaded) and the shift alarm (a bar along the top from the step it fired, and that step
    written out). One legend for all panels. The y axis
    is sized to the in-distribution band above the threshold so that the margin shows;
    energies far below it are drawn at the bottom edge."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = len(examples)
    cols = min(4, n)
    rows = (n + cols - 1) // cols
    fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols, 3.0 * rows), squeeze=False)
    for ax, (sc, tr) in zip(axes.flat, examples.items(), strict=False):
        e = np.asarray(tr.energy, dtype=float)
        t = np.arange(len(e))
        pre = e[:onset][np.isfinite(e[:onset])]
        top = float(pre.max()) if pre.size else threshold
        band = max(top - threshold, 1e-3 * max(abs(threshold), 1.0))
        lo, hi = threshold - 3.0 * band, top + 0.5 * band
        ax.plot(t, np.clip(e, lo, hi), lw=0.9, label="energy (clipped to the axis)")
        ax.axhline(threshold, color="tab:red", ls="--", lw=1, label="threshold")
        ax.axvline(onset, color="k", ls=":", lw=1, label="shift onset")
        flagged = np.flatnonzero(np.asarray(tr.ood, dtype=bool))
        ax.plot(flagged, np.full(flagged.size, lo), "|", color="tab:red", ms=8,
                label="flagged OOD")  # fmt: skip
        window = np.asarray(tr.window, dtype=bool)
        ax.fill_between(t, lo, hi, where=window, color="tab:orange", alpha=0.2, lw=0,
                        label="3-of-5 alarm")  # fmt: skip
        fired = np.flatnonzero(np.asarray(tr.shift, dtype=bool))
        if fired.size:  # latched from its first step on: a bar along the top, not a line
            ax.plot([fired[0], len(e) - 1], [hi, hi], color="tab:purple", lw=5,
                    solid_capstyle="butt", label="shift alarm (latched)")  # fmt: skip
            ax.plot(fired[0], hi, "v", color="tab:purple", ms=8, clip_on=False)
            note = f"shift alarm at step {fired[0]} (+{fired[0] - onset})"
        else:
            note = "no shift alarm"
        ax.text(0.99, 0.30, note, transform=ax.transAxes, ha="right", va="top", fontsize=8,
                color="tab:purple")  # fmt: skip
        ax.set_ylim(lo, hi)
        ax.set_title(f"{sc} (the agent alone, monitored)", fontsize=10)
        ax.set_xlabel("step")
    for row in axes:
        row[0].set_ylabel("energy (logsumexp Q)")
    for ax in list(axes.flat)[n:]:
        ax.axis("off")
    handles, labels = {}, []
    for ax in axes.flat:  # every kind of mark once, whichever panel has it
        for h, label in zip(*ax.get_legend_handles_labels(), strict=True):
            handles.setdefault(label, h)
    labels = list(handles)
    fig.legend([handles[k] for k in labels], labels, loc="lower center", ncol=len(labels),
               fontsize=9, frameon=False)  # fmt: skip
    fig.suptitle("Energy over time (higher = in-distribution), first episode of each scenario")
    fig.tight_layout(rect=(0, 0.05, 1, 1))
    fig.savefig(out, dpi=100)
    plt.close(fig)


def _calibrate_alarm_into(guard: Guard, out_dir: Path, seed: int) -> None:
    """Give ``guard`` the shift alarm, calibrated here on nominal CartPole-v1 episodes (seeds
    apart from the demo's), with a dynamics model fit into ``out_dir``."""
    import copy

    from uaq_monitor.evaluation.calibrate import calibrate_alarm
    from uaq_monitor.runtime.transition import TransitionMonitor

    record, _ = calibrate_alarm(guard.artifact, "CartPole-v1", episodes=50, seed=seed,
                                rate_per_1000=0.1, out=out_dir / "calibration.json",
                                calibration=guard.calibration)  # fmt: skip
    guard.calibration = copy.copy(guard.calibration)
    guard.calibration.alarm = record
    tm = record["transition_model"]
    guard.transition = None if tm is None else TransitionMonitor.load(out_dir / tm["file"])

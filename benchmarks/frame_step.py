"""The guarded step's cost on Atari frames, with the inverse-dynamics model and without it.

    python benchmarks/frame_step.py --steps 2000 --repeats 5

The bundled ``pong-energy-dqn`` with its calibration, one intra-op thread, on the frame stacks
of one nominal game it plays (seed 0, the first --steps): ``GuardStream.step`` along the game
(the decision, the transition into each stack, the alarm), and ``GuardStreams.step`` of 32
streams (a vector env's batch: the game's stacks 32 at a time), once with the calibration's
inverse-dynamics model and once with it left out (``guard.transition = None``: the energy and
the change score only, what the alarm watched before). Medians over repeats (alternating) and
the ratio with / without.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
from report import emit

WIDTH = 32


def main() -> None:
    from uaq_monitor import Guard
    from uaq_monitor.envs import make_env
    from uaq_monitor.runtime.stream import GuardStream, GuardStreams

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--out", default="docs/results/frame-step.md")
    args = ap.parse_args()

    guard = Guard.load("pong-energy-dqn", fallback_action=0)
    model = guard.transition
    env = make_env("PongNoFrameskip-v4")
    obs, _ = env.reset(seed=0)
    frames = []
    while len(frames) < args.steps:
        frames.append(obs)
        obs, _, term, trunc, _ = env.step(guard.decide(obs).requested_action)
        if term or trunc:
            obs, _ = env.reset(seed=len(frames))
    env.close()
    frames = np.stack(frames)
    batches = [frames[i : i + WIDTH] for i in range(0, len(frames) - WIDTH + 1, WIDTH)]

    def one_stream() -> float:
        stream = GuardStream(guard, on_alarm="report")
        t0 = time.perf_counter()
        for f in frames:
            stream.step(f)
        return (time.perf_counter() - t0) / len(frames)

    def many_streams() -> float:
        streams = GuardStreams(guard, WIDTH, on_alarm="report")
        t0 = time.perf_counter()
        for b in batches:
            streams.step(b)
        return (time.perf_counter() - t0) / (len(batches) * WIDTH)

    times: dict[tuple[str, str], list[float]] = {}
    for _ in range(args.repeats):
        for label, transition in (("with the model", model), ("without", None)):
            guard.transition = transition
            guard.__dict__.pop("_stream_alarm", None)  # the stream's alarm, built afresh
            times.setdefault((label, "one"), []).append(one_stream())
            times.setdefault((label, "many"), []).append(many_streams())
    med = {k: statistics.median(v) for k, v in times.items()}
    rows = [
        f"| {label} | {med[(label, 'one')] * 1e3:.2f} | {med[(label, 'many')] * 1e3:.3f} |"
        for label in ("with the model", "without")
    ]
    ratio_one = med[("with the model", "one")] / med[("without", "one")]
    ratio_many = med[("with the model", "many")] / med[("without", "many")]
    lines = [
        "# The guarded step on Atari frames: with the inverse-dynamics model and without",
        "",
        f"Produced by `python benchmarks/frame_step.py --steps {args.steps} --repeats "
        f"{args.repeats}`. The bundled `pong-energy-dqn` and its calibration, one intra-op "
        f"thread, {len(frames)} frame stacks of its own play (seed 0..); medians over "
        f"{args.repeats} repeats, the two settings alternating. Without: `guard.transition = "
        "None` (the energy and the change score only).",
        "",
        f"| alarm's transition model | GuardStream.step (ms a step) | GuardStreams.step, {WIDTH}"
        " streams (ms a stream-step) |",
        "|---|---|---|",
        *rows,
        "",
        f"- with / without: {ratio_one:.2f}x one stream, {ratio_many:.2f}x {WIDTH} streams",
    ]
    emit("\n".join(lines) + "\n", args.out)


if __name__ == "__main__":
    main()

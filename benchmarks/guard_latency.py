"""Guard overhead: raw onnxruntime vs guard.decide, and ours vs the 10-member ensemble.

    python benchmarks/guard_latency.py --n 20000 --repeats 5

One process, one thread, the bundled cartpole-energy-dqn model. Single observation: p50 / p99
latency of ``InferenceSession.run(["action", "energy"])`` on a session with the Guard's
options, against ``guard.decide``, on a state the agent visits. Batches of 4096:
observations/s of the raw run against ``guard.decide_batch``, on the states the bundled
agent visits in CartPole-v1 (a vector env's batch: about 95% in distribution) and on a wide
batch (Gaussian, sd 0.5: most rows outside the calibration's bounds, the fallback taken).
The ensemble: a 10-member Bootstrapped DQN with the same 256x256 members, trained briefly
(its weights do not change its cost) and exported, under the same Guard. The guarded step:
``GuardStream.step`` built per call (as ``/v1/act`` builds one per request), first of a
stream and with a previous observation (the transition, the observer and the alarm), and
``GuardStreams`` over a batch. Prints medians over repeats and the ratios:

* guard p50 / raw p50 (target <= 1.0x);
* guard batch throughput / raw on the visited states (target >= 0.95x), and on the wide batch;
* ensemble / ours per decision (target >= 5x).
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
from report import emit


def latencies(fn, x, n: int) -> np.ndarray:
    for _ in range(min(1000, n)):
        fn(x)
    out = np.empty(n)
    clock = time.perf_counter_ns
    for i in range(n):
        t0 = clock()
        fn(x)
        out[i] = clock() - t0
    return out / 1e3  # microseconds


def throughput(fn, x, seconds: float = 1.0) -> float:
    fn(x)
    n, t0 = 0, time.perf_counter()
    while (dt := time.perf_counter() - t0) < seconds:
        fn(x)
        n += 1
    return n * len(x) / dt


def visited_states(guard, n: int, seed: int = 0) -> np.ndarray:
    """``n`` states the bundled agent visits in CartPole-v1 (greedy, episodes from ``seed``)."""
    import gymnasium as gym

    env = gym.make("CartPole-v1")
    obs, _ = env.reset(seed=seed)
    states = []
    while len(states) < n:
        states.append(obs)
        obs, _, terminated, truncated, _ = env.step(guard.decide(obs).requested_action)
        if terminated or truncated:
            obs, _ = env.reset()
    return np.asarray(states, np.float32)


def ensemble_model(tmp: Path) -> Path:
    from uaq_monitor.train import train
    from uaq_monitor.train.config import preset
    from uaq_monitor.train.export import export_onnx

    train(preset("ensemble", "CartPole-v1", total_steps=1500, learning_starts=500,
                 eval_episodes=1), tmp / "ck")  # fmt: skip
    export_onnx(tmp / "ck", tmp / "ensemble.onnx")
    return tmp / "ensemble.onnx"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=20_000, help="single-observation calls per repeat")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--no-ensemble", action="store_true")
    ap.add_argument("--out", default=None, help="also write the table to this markdown file")
    a = ap.parse_args()

    from uaq_monitor import Guard

    guard = Guard.load("cartpole-energy-dqn", fallback_action=0)
    sess = guard.artifact.session
    rng = np.random.default_rng(0)
    batch = visited_states(guard, 4096)
    wide = rng.normal(0, 0.5, (4096, 4)).astype(np.float32)
    one = batch[100]
    one_b = one[None]

    def raw(x):
        return sess.run(["action", "energy"], {"obs": x})

    from uaq_monitor.runtime.stream import GuardStream, GuardStreams, StreamState

    prev = rng.normal(0, 0.05, 4).astype(np.float32)

    def stream_first(x):  # /v1/act without 'previous': a stream that starts here
        return GuardStream(guard, on_alarm="report").step(x)

    n_parts = len(guard.new_alarm().part_names)

    def stream_next(x):  # /v1/act with 'previous': transition, observer and alarm
        state = StreamState(prev, 0, None, np.zeros(n_parts))
        return GuardStream(guard, on_alarm="report", state=state).step(x)

    def streams_batch(x):  # a vector env's step: B streams at once
        return GuardStreams(guard, len(x), on_alarm="report").step(x)

    runs = {"raw run": (raw, one_b, batch), "guard": (guard.decide, one, None),
            "stream step, first": (stream_first, one, None),
            "stream step, with previous": (stream_next, one, None)}  # fmt: skip
    batch_fns = {"raw run": raw, "guard": guard.decide_batch,
                 "stream step, first": streams_batch}  # fmt: skip
    if not a.no_ensemble:
        tmp = Path(tempfile.mkdtemp())
        ens = Guard.load(ensemble_model(tmp), threshold=-1e9, fallback_action=0)
        runs["ensemble guard"] = (ens.decide, one, None)
        batch_fns["ensemble guard"] = ens.decide_batch

    p50 = {k: [] for k in runs}
    p99 = {k: [] for k in runs}
    tput = {k: [] for k in batch_fns}
    tput_wide = {k: [] for k in ("raw run", "guard")}
    for _ in range(a.repeats):
        for k, (fn, x, _) in runs.items():
            lat = latencies(fn, x, a.n)
            p50[k].append(float(np.percentile(lat, 50)))
            p99[k].append(float(np.percentile(lat, 99)))
        for k, fn in batch_fns.items():
            tput[k].append(throughput(fn, batch))
        for k in tput_wide:
            tput_wide[k].append(throughput(batch_fns[k], wide))
    med = statistics.median
    lines = [
        f"Bundled cartpole-energy-dqn, 1 intra-op thread, {a.n} calls x {a.repeats} repeats, "
        f"medians over repeats. Produced by `python benchmarks/guard_latency.py --n {a.n} "
        f"--repeats {a.repeats}`.",
        "",
        "| path | p50 (us) | p99 (us) | batch 4096, visited (obs/s) | batch 4096, wide (obs/s) |",
        "|---|---|---|---|---|",
    ]
    for k in runs:
        tp = f"{med(tput[k]):,.0f}" if k in tput else "-"
        tw = f"{med(tput_wide[k]):,.0f}" if k in tput_wide else "-"
        lines.append(f"| {k} | {med(p50[k]):.1f} | {med(p99[k]):.1f} | {tp} | {tw} |")
    wide_ratio = med(tput_wide["guard"]) / med(tput_wide["raw run"])
    lines += [
        "",
        f"- guard p50 / raw run p50: {med(p50['guard']) / med(p50['raw run']):.2f}x "
        "(target <= 1.0x)",
        f"- guard batch throughput / raw, visited states: "
        f"{med(tput['guard']) / med(tput['raw run']):.2f}x (target >= 0.95x); wide batch "
        f"(most rows out of bounds, the fallback taken): {wide_ratio:.2f}x",
        f"- the guarded step (`GuardStream`, what `/v1/act` runs) / guard p50: first of a "
        f"stream {med(p50['stream step, first']) / med(p50['guard']):.2f}x, with a previous "
        f"observation (dynamics model, observer, alarm) "
        f"{med(p50['stream step, with previous']) / med(p50['guard']):.2f}x; batch "
        f"(`GuardStreams`, 4096 streams) / guard batch throughput "
        f"{med(tput['stream step, first']) / med(tput['guard']):.2f}x",
    ]
    if "ensemble guard" in runs:
        lines.append(
            f"- ensemble / ours per decision (p50): "
            f"{med(p50['ensemble guard']) / med(p50['guard']):.1f}x (target >= 5x); batch: "
            f"{med(tput['guard']) / med(tput['ensemble guard']):.1f}x"
        )
    md = "\n".join(lines) + "\n"
    emit(md, a.out)


if __name__ == "__main__":
    main()

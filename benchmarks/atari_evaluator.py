"""Cross-game detection on an evaluator's frames: Stable-Baselines3's own Atari pipeline.

    python benchmarks/atari_evaluator.py --agent pong-energy-dqn --game Pong

The cross-game tables (`benchmarks/atari.py`, the model cards) score frames made by
`uaq_monitor.envs.atari`. Here the frames come from a pipeline we did not write:
`stable_baselines3.common.env_util.make_atari_env` (SB3's `AtariWrapper`: no-op reset,
frame skip 4 with max-pool, episodic life, FIRE on reset, 84x84 grayscale, reward clipping)
and `VecFrameStack(4)`, channel-last, transposed to the model's `[4, 84, 84]`; for each
of --sources, `*NoFrameskip-v4` (no sticky actions, as trained) and `ALE/*-v5` (ALE's
sticky actions, 0.25). In-distribution: --id-steps frame stacks of the agent playing its own
game greedily (one env, seed --seed); OOD: --ood-steps stacks of uniformly random play of
each other game of the paper's five. Scores: the model's energy; FPR95 and AUROC as the
tables report them.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from report import emit

SOURCES = {"NoFrameskip-v4": "{game}NoFrameskip-v4", "ALE-v5": "ALE/{game}-v5"}


def frames(env_id: str, steps: int, seed: int, act=None) -> np.ndarray:
    """``steps`` frame stacks [steps, 4, 84, 84] (uint8) of SB3's pipeline on ``env_id``:
    ``act`` (obs batch -> actions) or uniformly random actions."""
    from stable_baselines3.common.env_util import make_atari_env
    from stable_baselines3.common.vec_env import VecFrameStack

    from uaq_monitor.envs.atari import register_atari

    register_atari()
    kwargs = {"frameskip": 1} if env_id.startswith("ALE/") else {}  # the wrapper skips frames
    env = VecFrameStack(make_atari_env(env_id, n_envs=1, seed=seed, env_kwargs=kwargs), n_stack=4)
    env.action_space.seed(seed)
    out = np.empty((steps, 4, 84, 84), np.uint8)
    obs = env.reset()
    try:
        for t in range(steps):
            out[t] = np.transpose(obs[0], (2, 0, 1))
            if act is None:
                action = np.array([env.action_space.sample()])
            else:
                action = np.asarray(act(out[t : t + 1].astype(np.float32)))
            obs, _, _, _ = env.step(action)
    finally:
        env.close()
    return out


def main() -> None:
    from uaq_monitor.artifact import load_artifact
    from uaq_monitor.envs.atari import GAMES
    from uaq_monitor.runtime.metrics import detection_metrics
    from uaq_monitor.runtime.scoring import greedy_policy, score_states

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--agent", default="pong-energy-dqn", help="ONNX file or bundled name")
    ap.add_argument("--game", default="Pong", choices=GAMES)
    ap.add_argument("--sources", nargs="+", default=list(SOURCES), choices=list(SOURCES))
    ap.add_argument("--id-steps", type=int, default=5000)
    ap.add_argument("--ood-steps", type=int, default=2000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=None, help="default docs/results/atari-evaluator-<game>.md")
    a = ap.parse_args()
    t0 = time.perf_counter()
    art = load_artifact(a.agent)
    act = greedy_policy(art)
    others = [g for g in GAMES if g != a.game]
    rows = []
    for source in a.sources:
        pattern = SOURCES[source]
        id_scores = score_states(art, frames(pattern.format(game=a.game), a.id_steps, a.seed,
                                             act).astype(np.float32))  # fmt: skip
        cells = []
        for g in others:
            x = frames(pattern.format(game=g), a.ood_steps, a.seed + 1).astype(np.float32)
            m = detection_metrics(id_scores, score_states(art, x))
            cells.append(f"{m.fpr95:.4f} / {m.auroc:.4f}")
        rows.append(f"| {pattern.format(game='*')} | " + " | ".join(cells) + " |")
    wall = time.perf_counter() - t0
    lines = [
        f"# Cross-game detection of `{a.agent}` on Stable-Baselines3's Atari frames",
        "",
        f"Produced by `python benchmarks/atari_evaluator.py --agent {a.agent} --game {a.game} "
        f"--id-steps {a.id_steps} --ood-steps {a.ood_steps} --seed {a.seed}` "
        f"({wall / 60:.1f} min). Frames: SB3's `make_atari_env` + `VecFrameStack(4)` (the "
        "script's docstring), not `uaq_monitor.envs.atari`. In-distribution: "
        f"{a.id_steps} frame stacks of the agent playing {a.game} greedily (seed {a.seed}); "
        f"OOD: {a.ood_steps} of random play of each other game (seed {a.seed + 1}). Cells: "
        "FPR95 / AUROC of the energy.",
        "",
        "| frames | " + " | ".join(others) + " |",
        "|---|" + "---|" * len(others),
        *rows,
    ]
    emit("\n".join(lines) + "\n", a.out or f"docs/results/atari-evaluator-{a.game}.md")


if __name__ == "__main__":
    main()

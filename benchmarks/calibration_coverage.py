"""Does the calibrated 95% TPR hold on fresh episodes? State-level vs episode-level rule.

    python benchmarks/calibration_coverage.py --calibrations 100 --episodes 50 --fresh 200

The bundled `cartpole-energy-dqn` plays a pool of --pool greedy CartPole-v1 episodes (seeds
0..pool-1) and --fresh further episodes (seeds 100000..). Each of --calibrations calibrations
draws --episodes episodes from the pool (without replacement, seed = calibration index) and
sets a threshold at TPR 0.95 with confidence 0.95 twice: with the state-level order statistic
(states taken as exchangeable) and with the episode-level bound (episodes taken as
exchangeable, `uaq_monitor.runtime.calibration.episode_threshold`). The realised TPR is the
fraction of all fresh-episode states at or above the threshold. Target: the realised TPR
reaches 0.95 in at least 95% of the calibrations. The cost: the fraction of the paper's
10,000 test OOD states (seed 20000) accepted at the threshold.
"""

from __future__ import annotations

import argparse

import numpy as np
from report import emit

from uaq_monitor.artifact import load_artifact
from uaq_monitor.envs.ood_states import draw_ood_states
from uaq_monitor.envs.rollouts import rollout
from uaq_monitor.runtime.calibration import accepts, calibrate_scores
from uaq_monitor.runtime.scoring import greedy_policy, score_states

MODEL = "cartpole-energy-dqn"
FRESH_SEED = 100_000


def episodes_scores(art, episodes: int, seed: int) -> list[np.ndarray]:
    r = rollout(greedy_policy(art), "CartPole-v1", episodes, seed)
    scores = score_states(art, r.states)
    return np.split(scores, np.cumsum(r.lengths)[:-1])


def ar1(rng: np.random.Generator, m: int, rho: float, length: int = 200) -> np.ndarray:
    """m episodes of a stationary AR(1) score sequence, N(0, 1) marginals; [m, length]."""
    x = np.zeros((m, length))
    x[:, 0] = rng.normal(0.0, 1.0, m)
    noise = rng.normal(0.0, np.sqrt(1.0 - rho**2), (m, length))
    for t in range(1, length):
        x[:, t] = rho * x[:, t - 1] + noise[:, t]
    return x


def dips(rng: np.random.Generator, m: int, length: int = 200) -> np.ndarray:
    """N(0, 1) scores; one episode in five drops by 4 for its second half; [m, length]."""
    x = rng.normal(0.0, 1.0, (m, length))
    x[rng.random(m) < 0.2, length // 2 :] -= 4.0
    return x


SYNTHETIC = {
    "i.i.d. N(0, 1)": lambda rng, m: ar1(rng, m, 0.0),
    "AR(1), rho 0.8": lambda rng, m: ar1(rng, m, 0.8),
    "AR(1), rho 0.95": lambda rng, m: ar1(rng, m, 0.95),
    "dips (1 in 5 episodes drops by 4 sigma)": dips,
}


def synthetic_rows(calibrations: int, episodes: int) -> list[str]:
    rows = []
    for name, draw in SYNTHETIC.items():
        rng = np.random.default_rng(1)
        fresh = draw(rng, 4000).reshape(-1)
        hits = {"state": 0, "episode": 0}
        for _ in range(calibrations):
            x = draw(rng, episodes)
            labels = np.repeat(np.arange(episodes), x.shape[1])
            for method, eps in (("state", None), ("episode", labels)):
                t = calibrate_scores(x.reshape(-1), model_sha256="-", episodes=eps).threshold
                hits[method] += bool(np.mean(accepts(fresh, t)) >= 0.95)
        rows.append(f"| {name} | {hits['state'] / calibrations:.0%} | "
                    f"{hits['episode'] / calibrations:.0%} |")  # fmt: skip
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--calibrations", type=int, default=100)
    ap.add_argument("--episodes", type=int, default=50)
    ap.add_argument("--pool", type=int, default=1000)
    ap.add_argument("--fresh", type=int, default=200)
    ap.add_argument("--out", default=None)
    a = ap.parse_args()
    art = load_artifact(MODEL)
    pool = episodes_scores(art, a.pool, 0)
    fresh = np.concatenate(episodes_scores(art, a.fresh, FRESH_SEED))
    ood = score_states(art, draw_ood_states("cartpole-diagonal", 10_000, 20_000))
    res: dict[str, dict[str, list[float]]] = {
        m: {"tpr": [], "fpr": [], "thr": []} for m in ("state", "episode")
    }
    for c in range(a.calibrations):
        pick = np.random.default_rng(c).choice(a.pool, size=a.episodes, replace=False)
        s = np.concatenate([pool[i] for i in pick])
        labels = np.concatenate([np.full(len(pool[i]), k) for k, i in enumerate(pick)])
        for method, eps in (("state", None), ("episode", labels)):
            t = calibrate_scores(s, model_sha256="-", episodes=eps).threshold
            res[method]["tpr"].append(float(np.mean(accepts(fresh, t))))
            res[method]["fpr"].append(float(np.mean(accepts(ood, t))))
            res[method]["thr"].append(t)
    lines = [
        f"# Calibration coverage on fresh episodes: {MODEL}, CartPole-v1",
        "",
        f"Produced by `python benchmarks/calibration_coverage.py --calibrations "
        f"{a.calibrations} --episodes {a.episodes} --fresh {a.fresh}` (pool of {a.pool} "
        f"episodes, seeds 0..{a.pool - 1}; fresh episodes seeds {FRESH_SEED}.., "
        f"{fresh.size} states). Target TPR 0.95 with confidence 0.95.",
        "",
        "| rule | realised TPR >= 0.95 | median TPR | min TPR | median threshold "
        "| paper test states accepted (mean) |",
        "|---|---|---|---|---|---|",
    ]
    for method, label in (("state", "state-level (order statistic)"),
                          ("episode", "episode-level (cluster bound)")):  # fmt: skip
        r = {k: np.asarray(v) for k, v in res[method].items()}
        lines.append(
            f"| {label} | {np.mean(r['tpr'] >= 0.95):.0%} ({int((r['tpr'] >= 0.95).sum())} of "
            f"{len(r['tpr'])}) | {np.median(r['tpr']):.4f} | {r['tpr'].min():.4f} | "
            f"{np.median(r['thr']):.4f} | {r['fpr'].mean():.4f} |"
        )
    lines += [
        "",
        f"Synthetic score sequences ({a.episodes} episodes of 200 states per calibration, "
        f"{a.calibrations * 2} calibrations per row, 4,000 fresh episodes; seed 1): the fraction "
        "of calibrations whose realised TPR reaches 0.95.",
        "",
        "| sequence | state-level | episode-level |",
        "|---|---|---|",
        *synthetic_rows(a.calibrations * 2, a.episodes),
    ]
    emit("\n".join(lines) + "\n", a.out)


if __name__ == "__main__":
    main()

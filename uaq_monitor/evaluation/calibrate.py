"""Calibrating and evaluating a model artifact on ID and OOD states (the CLI's library side)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from uaq_monitor.artifact import ModelArtifact
from uaq_monitor.errors import CalibrationError, require
from uaq_monitor.runtime.calibration import Calibration, accepts, calibrate_scores
from uaq_monitor.runtime.metrics import detection_metrics
from uaq_monitor.runtime.scoring import greedy_policy, score_states


def load_states(path: str | Path) -> np.ndarray:
    """States from ``.npy`` or ``.npz`` (the array named 'states', or the only array)."""
    p = Path(path)
    try:
        if p.suffix == ".npz":
            with np.load(p, allow_pickle=False) as z:
                if "states" in z.files:
                    return z["states"]
                if len(z.files) == 1:
                    return z[z.files[0]]
                raise CalibrationError(f"{p} holds {z.files}; name the array 'states'")
        return np.load(p, allow_pickle=False)
    except (OSError, ValueError) as exc:
        raise CalibrationError(f"cannot read states from {p}: {exc}") from exc


#: Fewer calibration episodes than this get a warning: the states of one episode are
#: correlated, so the order-statistic guarantee (which assumes exchangeable states) is
#: optimistic when a few episodes supply all of them.
MIN_EPISODES = 10


def few_episodes_warning(episodes: int) -> str | None:
    """A one-line warning for calibrations on fewer than :data:`MIN_EPISODES` episodes."""
    if episodes >= MIN_EPISODES:
        return None
    return (
        f"warning: states of {episodes} episode(s) are correlated, so the TPR guarantee "
        f"above is optimistic; calibrate on --episodes {MIN_EPISODES * 2} or more"
    )


def rollout_states(
    artifact: ModelArtifact, env_id: str, episodes: int, seed: int
) -> tuple[np.ndarray, dict]:
    """States visited by the model's greedy policy, and a record of how they were made."""
    from uaq_monitor.envs.rollouts import rollout

    if episodes < 1:
        raise CalibrationError(f"--episodes must be at least 1, got {episodes}")

    r = rollout(greedy_policy(artifact), env_id, episodes, seed)
    return r.states, {
        "env_id": env_id,
        "episodes": episodes,
        "seeds": r.seeds,
        "mean_return": r.mean_return,
        "lengths": r.lengths,
    }


#: How ``uaq calibrate`` picks the threshold rule.
METHODS = ("auto", "episode", "state")


def episode_labels(source: dict[str, Any]) -> np.ndarray | None:
    """The episode of each rolled-out state, from the rollout record's ``lengths``."""
    lengths = source.get("lengths")
    if not lengths:
        return None
    return np.repeat(np.arange(len(lengths)), lengths)


def calibrate_model(
    artifact: ModelArtifact,
    id_states: np.ndarray,
    *,
    source: dict[str, Any],
    tpr: float = 0.95,
    confidence: float = 0.95,
    heldout_fraction: float = 0.2,
    seed: int = 0,
    ood_states: np.ndarray | None = None,
    ood_label: str = "",
    method: str = "auto",
) -> Calibration:
    """Calibrate ``artifact`` on ``id_states``. ``method``: 'episode' (episodes are the
    exchangeable unit; needs the rollout's episode lengths in ``source``), 'state' (the
    order statistic over states), or 'auto' (episode where the lengths of at least
    :data:`~uaq_monitor.runtime.calibration.MIN_EPISODES` episodes are known)."""
    from uaq_monitor import __version__
    from uaq_monitor.runtime.calibration import MIN_EPISODES

    if method not in METHODS:
        raise CalibrationError(f"method must be one of {METHODS}, got {method!r}")
    labels = episode_labels(source)
    if method == "episode" and labels is None:
        raise CalibrationError("the episode method needs rolled-out episodes (--env), not states")
    if method == "state" or (method == "auto" and len(source.get("lengths") or []) < MIN_EPISODES):
        labels = None
    scores = score_states(artifact, id_states)
    cal = calibrate_scores(
        scores,
        model_sha256=artifact.sha256,
        tpr=tpr,
        confidence=confidence,
        heldout_fraction=heldout_fraction,
        seed=seed,
        score_output=artifact.score_output,
        model_name=artifact.name,
        source=source,
        package_version=__version__,
        episodes=labels,
    )
    if ood_states is not None:
        ood = score_states(artifact, ood_states)
        m = detection_metrics(scores, ood)
        cal.ood = {
            "source": ood_label,
            "n": int(ood.size),
            "fpr95": m.fpr95,
            "auroc": m.auroc,
            "fpr_at_threshold": float(np.mean(accepts(ood, cal.threshold))),
        }
    return cal


def evaluate_model(
    artifact: ModelArtifact, cal: Calibration, id_states: np.ndarray, ood_states: np.ndarray
) -> dict[str, Any]:
    """FPR95, AUROC, AUPR, and the TPR / FPR at the calibrated threshold."""
    cal.check_model(artifact.sha256, artifact.name)
    id_s, ood_s = score_states(artifact, id_states), score_states(artifact, ood_states)
    m = detection_metrics(id_s, ood_s)
    return {
        "model": artifact.name,
        "model_sha256": artifact.sha256,
        **m.to_dict(),
        "threshold": cal.threshold,
        "tpr_at_threshold": float(np.mean(accepts(id_s, cal.threshold))),
        "fpr_at_threshold": float(np.mean(accepts(ood_s, cal.threshold))),
    }


def plot_calibration(
    id_scores: np.ndarray,
    threshold: float,
    out: str | Path,
    ood: dict[str, np.ndarray] | None = None,
    title: str = "",
) -> None:
    """Histograms of the ID scores (and of each OOD set in ``ood``) with the threshold: the
    whole range on the left (log counts), the ID band around the threshold on the right."""
    require("matplotlib", "train")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sets = {"in-distribution": np.asarray(id_scores, dtype=float)}
    sets.update({f"OOD: {k}": np.asarray(v, dtype=float) for k, v in (ood or {}).items()})
    sets = {k: v[np.isfinite(v)] for k, v in sets.items()}
    ids = sets["in-distribution"]
    band = max(float(ids.max()) - threshold, 1e-6)
    zoom = (threshold - 2.0 * band, float(ids.max()) + 0.25 * band)
    fig, (whole, near) = plt.subplots(1, 2, figsize=(11, 3.6))
    allv = np.concatenate(list(sets.values()))
    edges = np.linspace(allv.min(), allv.max(), 80)
    for name, v in sets.items():
        whole.hist(v, bins=edges, alpha=0.5, label=f"{name} ({v.size})", log=True)
        near.hist(v[(v >= zoom[0]) & (v <= zoom[1])], bins=np.linspace(*zoom, 60), alpha=0.5)
    for ax, label in ((whole, "all scores"), (near, "near the threshold")):
        ax.axvline(threshold, color="tab:red", ls="--", lw=1)
        ax.set_xlabel("score (higher = in-distribution)")
        ax.set_title(label, fontsize=10)
    whole.legend(fontsize=7)
    near.text(threshold, near.get_ylim()[1] * 0.95, f" threshold {threshold:.4g}",
              color="tab:red", fontsize=8, va="top")  # fmt: skip
    fig.suptitle(title or "Calibration")
    fig.tight_layout()
    fig.savefig(out, dpi=100)
    plt.close(fig)

"""OOD detection metrics.

Score direction, everywhere in uaq-monitor: **higher score = more in-distribution**. The score of
an energy-regularised Q-network is the negative free energy ``E_neg(s) = logsumexp_a Q(s, a)``;
in-distribution (ID) states are the positive class. This is the opposite of the convention of
pytorch-ood, where higher means more OOD.

The ROC is scikit-learn's; only the read-out at 95% TPR is ours.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from uaq_monitor.errors import require

TPR_TARGET = 0.95


@dataclass(frozen=True)
class DetectionMetrics:
    """Detection quality of a score that is higher for in-distribution states.

    Attributes:
        fpr95: fraction of OOD states scored at or above the threshold at which 95% of the ID
            states are accepted (lower is better).
        auroc: area under the ROC curve, ID = positive class (higher is better).
        aupr_in: average precision with ID as the positive class.
        aupr_out: average precision with OOD as the positive class (score negated).
        n_id: number of ID scores.
        n_ood: number of OOD scores.
    """

    fpr95: float
    auroc: float
    aupr_in: float
    aupr_out: float
    n_id: int
    n_ood: int

    def to_dict(self) -> dict[str, float | int]:
        return asdict(self)


def _as_scores(name: str, scores) -> np.ndarray:
    arr = np.asarray(scores, dtype=np.float64).reshape(-1)
    if arr.size == 0:
        raise ValueError(f"{name} is empty; need at least one score")
    if not np.all(np.isfinite(arr)):
        bad = int(np.count_nonzero(~np.isfinite(arr)))
        raise ValueError(f"{name} holds {bad} non-finite scores; scores must be finite")
    return arr


def fpr_at_tpr(id_scores, ood_scores, tpr: float = TPR_TARGET) -> float:
    """FPR at the first ROC point whose TPR reaches ``tpr``; higher score = in-distribution."""
    if not 0.0 < tpr <= 1.0:
        raise ValueError(f"tpr must be in (0, 1], got {tpr}")
    skm = require("sklearn.metrics", "eval")
    id_s = _as_scores("id_scores", id_scores)
    ood_s = _as_scores("ood_scores", ood_scores)
    y = np.concatenate([np.ones(id_s.size), np.zeros(ood_s.size)])
    fpr, tpr_curve, _ = skm.roc_curve(y, np.concatenate([id_s, ood_s]), drop_intermediate=False)
    return float(fpr[np.searchsorted(tpr_curve, tpr, side="left")])


def auroc(id_scores, ood_scores) -> float:
    """Area under the ROC curve, ID = positive class; higher score = in-distribution."""
    skm = require("sklearn.metrics", "eval")
    id_s = _as_scores("id_scores", id_scores)
    ood_s = _as_scores("ood_scores", ood_scores)
    y = np.concatenate([np.ones(id_s.size), np.zeros(ood_s.size)])
    return float(skm.roc_auc_score(y, np.concatenate([id_s, ood_s])))


def detection_metrics(id_scores, ood_scores) -> DetectionMetrics:
    """FPR95, AUROC and AUPR of a score that is higher for in-distribution states.

    Args:
        id_scores: scores of in-distribution states, shape [n_id] (any shape is flattened).
        ood_scores: scores of OOD states, shape [n_ood].
    """
    skm = require("sklearn.metrics", "eval")
    id_s = _as_scores("id_scores", id_scores)
    ood_s = _as_scores("ood_scores", ood_scores)
    y = np.concatenate([np.ones(id_s.size), np.zeros(ood_s.size)])
    s = np.concatenate([id_s, ood_s])
    return DetectionMetrics(
        fpr95=fpr_at_tpr(id_s, ood_s, TPR_TARGET),
        auroc=auroc(id_s, ood_s),
        aupr_in=float(skm.average_precision_score(y, s)),
        aupr_out=float(skm.average_precision_score(1 - y, -s)),
        n_id=int(id_s.size),
        n_ood=int(ood_s.size),
    )


class OODMetrics:
    """Accumulates ID and OOD scores over batches; ``compute()`` gives :class:`DetectionMetrics`.

    Higher score = in-distribution.
    """

    def __init__(self) -> None:
        self.reset()

    def reset(self) -> None:
        self._id: list[np.ndarray] = []
        self._ood: list[np.ndarray] = []

    def update(self, scores, is_id) -> None:
        """Add ``scores`` [n]; ``is_id`` is a bool or a bool array [n] (True = ID state)."""
        s = np.asarray(scores, dtype=np.float64).reshape(-1)
        mask = np.broadcast_to(np.asarray(is_id, dtype=bool), s.shape)
        self._id.append(s[mask])
        self._ood.append(s[~mask])

    def compute(self) -> DetectionMetrics:
        id_s = np.concatenate(self._id) if self._id else np.empty(0)
        ood_s = np.concatenate(self._ood) if self._ood else np.empty(0)
        return detection_metrics(id_s, ood_s)

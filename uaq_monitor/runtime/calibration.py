"""Threshold calibration at a target true-positive rate, with a confidence guarantee.

Scores are higher for in-distribution (ID) states; a state is accepted as ID when
``score >= threshold``. The threshold is the k-th smallest of n ID calibration scores,
``t = X_(k)``. For continuous scores, the true TPR ``1 - F(t)`` reaches the target ``tpr``
exactly when at least k of the n scores fall below the ``1 - tpr`` quantile of F, so

    P(TPR >= tpr) = P(Binomial(n, 1 - tpr) >= k).

We take the largest k whose probability is at least ``confidence``: the highest threshold (the
most OOD states rejected) that still keeps the TPR at or above the target with that
confidence. The plain empirical quantile is reported beside it; it reaches the target only
about half the time.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np

from uaq_monitor.errors import CalibrationError
from uaq_monitor.versioned import read_versioned

FORMAT = "uaq-calibration"
FORMAT_VERSION = 1


def accepts(score, threshold: float):
    """The acceptance rule, the one place it is written: ``score >= threshold`` in float64.

    ``score`` is a Python float (-> bool) or an array of any float dtype (-> bool array);
    comparing a float32 array with the threshold would round the threshold to float32 under
    NumPy 2. NaN is never accepted.
    """
    if isinstance(score, float):
        return score >= threshold
    return np.asarray(score, dtype=np.float64) >= float(threshold)


QUANTILE_LEVELS = (0.001, 0.01, 0.05, 0.1, 0.25, 0.5, 0.75, 0.9, 0.95, 0.99, 0.999)


def binomial_sf(n: int, p: float) -> np.ndarray:
    """``P(Binomial(n, p) >= k)`` for k = 0..n, as float64 [n + 1] (log-space, numpy only)."""
    k = np.arange(n + 1)
    j = np.arange(n)
    log_comb = np.concatenate([[0.0], np.cumsum(np.log(n - j) - np.log(j + 1))])
    with np.errstate(divide="ignore"):
        log_pmf = log_comb + k * math.log(p) + (n - k) * math.log1p(-p)
    pmf = np.exp(log_pmf - log_pmf.max())
    pmf /= pmf.sum()
    sf = np.cumsum(pmf[::-1])[::-1]
    return np.minimum(sf, 1.0)


def order_statistic_rank(n: int, tpr: float, confidence: float) -> int:
    """Largest rank k (1-based) with ``P(Binomial(n, 1 - tpr) >= k) >= confidence``.

    Raises :class:`CalibrationError` when even k = 1 (the minimum score) falls short: n is too
    small for the requested guarantee.
    """
    if not 0.0 < tpr < 1.0:
        raise CalibrationError(f"tpr must be in (0, 1), got {tpr}")
    if not 0.0 < confidence < 1.0:
        raise CalibrationError(f"confidence must be in (0, 1), got {confidence}")
    sf = binomial_sf(n, 1.0 - tpr)
    ok = np.flatnonzero(sf[1:] >= confidence)
    if ok.size == 0:
        need = math.ceil(math.log(1.0 - confidence) / math.log(tpr))
        raise CalibrationError(
            f"{n} ID states cannot guarantee TPR >= {tpr} with confidence {confidence}; "
            f"need at least {need}"
        )
    return int(ok[-1]) + 1


def guaranteed_probability(n: int, k: int, tpr: float) -> float:
    """``P(TPR >= tpr)`` for the threshold ``X_(k)`` of n continuous scores."""
    return float(binomial_sf(n, 1.0 - tpr)[k])


@dataclass
class Calibration:
    """A calibrated threshold for one model (paired by the ONNX file's SHA-256)."""

    threshold: float
    tpr_target: float
    confidence: float
    n: int
    rank: int
    empirical_quantile: float
    guaranteed_probability: float
    id_quantiles: dict[str, float]
    model_sha256: str
    score_output: str = "energy"
    model_name: str = ""
    source: dict[str, Any] = field(default_factory=dict)
    heldout: dict[str, Any] | None = None
    ood: dict[str, Any] | None = None
    created: str = ""
    package_version: str = ""

    def to_dict(self) -> dict[str, Any]:
        return {"format": FORMAT, "format_version": FORMAT_VERSION, **asdict(self)}

    def save(self, path: str | Path) -> None:
        Path(path).write_text(json.dumps(self.to_dict(), indent=2), encoding="utf-8")

    @classmethod
    def load(cls, path: str | Path) -> Calibration:
        p = Path(path)
        data = read_versioned(p, format=FORMAT, version=FORMAT_VERSION, error=CalibrationError)
        fields = {k: v for k, v in data.items() if k not in ("format", "format_version")}
        try:
            cal = cls(**fields)
        except TypeError as exc:
            raise CalibrationError(f"{p}: malformed calibration: {exc}") from exc
        if not math.isfinite(float(cal.threshold)):
            raise CalibrationError(f"{p}: threshold {cal.threshold!r} is not finite")
        return cal

    def check_model(self, sha256: str, name: str = "") -> None:
        """Raise :class:`CalibrationError` unless this calibration belongs to that model."""
        if self.model_sha256 != sha256:
            raise CalibrationError(
                f"calibration is for model {self.model_name or '?'} sha256 "
                f"{self.model_sha256[:12]}..., not {name or 'this model'} sha256 {sha256[:12]}...; "
                "recalibrate with `uaq calibrate`"
            )


def calibrate_scores(
    scores,
    *,
    model_sha256: str,
    tpr: float = 0.95,
    confidence: float = 0.95,
    heldout_fraction: float = 0.0,
    seed: int = 0,
    score_output: str = "energy",
    model_name: str = "",
    source: dict[str, Any] | None = None,
    package_version: str = "",
) -> Calibration:
    """Calibrate a threshold on ID ``scores`` [n] (higher = in-distribution).

    With ``heldout_fraction > 0`` a random split of the scores is kept out of the threshold
    and used to report the realised TPR.
    """
    s = np.asarray(scores, dtype=np.float64).reshape(-1)
    if s.size == 0 or not np.all(np.isfinite(s)):
        raise CalibrationError("calibration scores must be a non-empty array of finite values")
    if not 0.0 <= heldout_fraction < 1.0:
        raise CalibrationError(f"heldout_fraction must be in [0, 1), got {heldout_fraction}")
    heldout = None
    if heldout_fraction > 0:
        perm = np.random.default_rng(seed).permutation(s.size)
        n_held = int(round(heldout_fraction * s.size))
        held, s = s[perm[:n_held]], s[perm[n_held:]]
    n = int(s.size)
    k = order_statistic_rank(n, tpr, confidence)
    threshold = float(np.sort(s)[k - 1])
    if heldout_fraction > 0:
        heldout = {"n": int(held.size), "realised_tpr": float(np.mean(accepts(held, threshold)))}
    return Calibration(
        threshold=threshold,
        tpr_target=float(tpr),
        confidence=float(confidence),
        n=n,
        rank=k,
        empirical_quantile=float(np.quantile(s, 1.0 - tpr)),
        guaranteed_probability=guaranteed_probability(n, k, tpr),
        id_quantiles={str(q): float(np.quantile(s, q)) for q in QUANTILE_LEVELS},
        model_sha256=model_sha256,
        score_output=score_output,
        model_name=model_name,
        source=dict(source or {}),
        heldout=heldout,
        created=datetime.now(timezone.utc).isoformat(timespec="seconds"),
        package_version=package_version,
    )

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
import warnings
from dataclasses import asdict, dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from statistics import NormalDist
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from uaq_monitor.errors import CalibrationError
from uaq_monitor.runtime.alarm import PARTS, WHITENESS_SCORES
from uaq_monitor.versioned import read_versioned

FORMAT = "uaq-calibration"
#: 2 adds ``method``, ``n_episodes`` and ``alarm``; version 1 files still load (state-level
#: method, no alarm). 3: the alarm's whiteness parts watch the innovations' autoregression
#: likelihood ratio (:func:`~uaq_monitor.runtime.transition.whiteness`); version 2's watched
#: their bare product, whose thresholds mean nothing to the ratio, so a version-2 alarm loads
#: without its whiteness parts (its other parts stand, and fire less often without them; a
#: warning says to recalibrate).
FORMAT_VERSION = 3
READS_VERSIONS = (1, 2, 3)
#: The episode-level bound needs this many episodes at least.
MIN_EPISODES = 5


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


def binomial_count(n: int, p: float, confidence: float) -> int:
    """The largest count k >= 1 with ``P(Binomial(n, p) >= k) >= confidence``, 0 where none
    is: the rank rule the energy threshold (:func:`order_statistic_rank`) and the shift
    alarm's confidence (:func:`~uaq_monitor.runtime.alarm.allowed_episodes`) share."""
    ok = np.flatnonzero(binomial_sf(n, p)[1:] >= confidence)
    return int(ok[-1]) + 1 if ok.size else 0


def order_statistic_rank(n: int, tpr: float, confidence: float) -> int:
    """Largest rank k (1-based) with ``P(Binomial(n, 1 - tpr) >= k) >= confidence``.

    Raises :class:`CalibrationError` when even k = 1 (the minimum score) falls short: n is too
    small for the requested guarantee.
    """
    if not 0.0 < tpr < 1.0:
        raise CalibrationError(f"tpr must be in (0, 1), got {tpr}")
    if not 0.0 < confidence < 1.0:
        raise CalibrationError(f"confidence must be in (0, 1), got {confidence}")
    k = binomial_count(n, 1.0 - tpr, confidence)
    if k == 0:
        need = math.ceil(math.log(1.0 - confidence) / math.log(tpr))
        raise CalibrationError(
            f"{n} ID states cannot guarantee TPR >= {tpr} with confidence {confidence}; "
            f"need at least {need}"
        )
    return k


def guaranteed_probability(n: int, k: int, tpr: float) -> float:
    """``P(TPR >= tpr)`` for the threshold ``X_(k)`` of n continuous scores."""
    return float(binomial_sf(n, 1.0 - tpr)[k])


def _t_quantile(p: float, dof: int) -> float:
    """Student's t quantile by the Cornish-Fisher expansion around the normal (numpy-free,
    error below 1e-3 for dof >= 4 at the levels used here)."""
    z = NormalDist().inv_cdf(p)
    g1 = (z**3 + z) / 4
    g2 = (5 * z**5 + 16 * z**3 + 3 * z) / 96
    g3 = (3 * z**7 + 19 * z**5 + 17 * z**3 - 15 * z) / 384
    return z + g1 / dof + g2 / dof**2 + g3 / dof**3


def episode_threshold(
    scores: ArrayLike, episodes: ArrayLike, tpr: float, confidence: float
) -> float:
    """The highest threshold whose pooled TPR on fresh episodes is >= ``tpr`` with
    ``confidence``, treating *episodes*, not states, as the exchangeable unit.

    States of one rollout are correlated, so the order-statistic bound (which assumes
    exchangeable states) is optimistic on fresh episodes. Here the m calibration episodes are
    the i.i.d. draws: for a threshold t, episode i accepts ``a_i(t)`` of its ``n_i`` states,
    the pooled TPR estimate is ``p(t) = sum a_i / sum n_i`` (a ratio estimator over
    clusters), with the cluster-robust variance

        se^2(t) = m / (m - 1) * sum_i (a_i(t) - n_i p(t))^2 / (sum_i n_i)^2,

    and t is the highest candidate (a calibration score) whose upper Wilson bound on the
    rejected fraction ``1 - p(t)``, at level ``confidence`` with Student's t on m - 1 degrees
    of freedom and the design's effective sample size ``p (1 - p) / se^2``, keeps the TPR at
    or above ``tpr``. Assumption: the calibration episodes and the fresh ones are i.i.d.
    draws of the same episode distribution (same env, policy and start states). The bound
    is asymptotic in m; its coverage on fresh episodes is checked by simulation in
    ``benchmarks/calibration_coverage.py`` and falls short when a few episodes hold most of
    the low scores (see there).

    Args:
        scores: ID scores [n], higher = in-distribution.
        episodes: the episode of each score [n] (any hashable labels).
    """
    s = np.asarray(scores, dtype=np.float64).reshape(-1)
    _, ep = np.unique(np.asarray(episodes).reshape(-1), return_inverse=True)
    if ep.size != s.size:
        raise CalibrationError(f"{s.size} scores but {ep.size} episode labels")
    m = int(ep.max()) + 1 if ep.size else 0
    if m < MIN_EPISODES:
        raise CalibrationError(
            f"the episode-level threshold needs at least {MIN_EPISODES} episodes, got {m}"
        )
    order = np.argsort(s, kind="stable")
    s_sorted, ep_sorted = s[order], ep[order]
    n = np.bincount(ep, minlength=m).astype(np.float64)  # [m] states per episode
    total = float(s.size)
    # Candidate j accepts the states at sorted positions >= j (j: the first of equal
    # scores). Only candidates whose pooled TPR can reach the target are evaluated.
    j_max = int(math.floor((1.0 - tpr) * total)) + 1
    starts = np.flatnonzero(np.r_[True, s_sorted[1:j_max] != s_sorted[: j_max - 1]])
    onehot = np.zeros((j_max, m))
    onehot[np.arange(j_max), ep_sorted[:j_max]] = 1.0
    below_incl = np.cumsum(onehot, axis=0)  # [j_max, m] states of episode i at positions <= j
    below = np.vstack([np.zeros((1, m)), below_incl])[starts]  # [J, m] strictly below j
    accepted = n[None, :] - below  # [J, m]
    p = accepted.sum(axis=1) / total  # [J]
    se = np.sqrt(m / (m - 1) * ((accepted - n[None, :] * p[:, None]) ** 2).sum(axis=1)) / total
    # Wilson's score bound on the rejected fraction q = 1 - p with the effective sample size
    # of the clustered design, n_eff = q (1 - q) / se^2 (at most the number of states): it
    # keeps the skew of a small proportion that a symmetric (Wald) bound ignores.
    q = 1.0 - p
    z = _t_quantile(confidence, m - 1)
    with np.errstate(divide="ignore", invalid="ignore"):
        n_eff = np.where(se > 0, q * (1.0 - q) / se**2, total)
    n_eff = np.clip(n_eff, 1.0, total)
    upper_q = (
        q + z * z / (2 * n_eff) + z * np.sqrt(q * (1 - q) / n_eff + z * z / (4 * n_eff**2))
    ) / (1 + z * z / n_eff)
    ok = np.flatnonzero(1.0 - upper_q >= tpr)
    if ok.size == 0:
        raise CalibrationError(
            f"{m} episodes ({int(total)} states) cannot bound the TPR at {tpr} with confidence "
            f"{confidence}; calibrate on more episodes"
        )
    return float(s_sorted[starts[ok[-1]]])


def _without_product_whiteness(alarm: Any, path: Path) -> Any:
    """A version-2 alarm record without the parts that watched the innovations' bare product
    (:data:`FORMAT_VERSION`), with a warning naming them; anything else as it is."""
    settings = alarm.get("settings") if isinstance(alarm, dict) else None
    if not isinstance(settings, dict):
        return alarm
    old = sorted(n for n in settings if PARTS.get(n, ("",))[0] in WHITENESS_SCORES)
    if not old:
        return alarm
    warnings.warn(f"{path}: a version-2 calibration: its alarm's parts {', '.join(old)} watched "
                  "another whiteness score and are left out; run `uaq calibrate` again to "
                  "watch the innovations' correlation", stacklevel=3)  # fmt: skip
    return {**alarm, "settings": {k: v for k, v in settings.items() if k not in old}}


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
    #: 'state' (order statistic over exchangeable states) or 'episode' (episodes are the
    #: exchangeable unit; see :func:`episode_threshold`)
    method: str = "state"
    n_episodes: int | None = None
    #: the episode-level shift alarm (format 2): ``settings`` (ShiftAlarm.to_dict()),
    #: ``rate_per_1000``, ``episodes``, and ``transition_model`` ({file, sha256}: the dynamics
    #: model's ONNX file, relative to the calibration file) or None; None = no alarm
    alarm: dict[str, Any] | None = None
    #: the observation bounds (:func:`observation_bounds`): ``low`` and ``high`` per
    #: component (vector observations) or one number each (images), ``margin``; a state
    #: outside them is OOD (``out_of_bounds``) whatever its score. None = no bounds.
    bounds: dict[str, Any] | None = None

    def to_dict(self) -> dict[str, Any]:
        return {"format": FORMAT, "format_version": FORMAT_VERSION, **asdict(self)}

    def save(self, path: str | Path) -> None:
        """Write the JSON file, creating its folder if needed."""
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        Path(path).write_text(json.dumps(self.to_dict(), indent=2), encoding="utf-8")

    @classmethod
    def load(cls, path: str | Path) -> Calibration:
        p = Path(path)
        data = read_versioned(p, format=FORMAT, version=READS_VERSIONS, error=CalibrationError)
        fields = {k: v for k, v in data.items() if k not in ("format", "format_version")}
        if data["format_version"] < 3:
            fields["alarm"] = _without_product_whiteness(fields.get("alarm"), p)
        try:
            cal = cls(**fields)
        except TypeError as exc:
            raise CalibrationError(f"{p}: malformed calibration: {exc}") from exc
        t = cal.threshold
        if isinstance(t, bool) or not isinstance(t, (int, float)) or not math.isfinite(t):
            raise CalibrationError(f"{p}: threshold {t!r} is not a finite number")
        return cal

    def check_model(self, sha256: str, name: str = "") -> None:
        """Raise :class:`CalibrationError` unless this calibration belongs to that model."""
        if self.model_sha256 != sha256:
            raise CalibrationError(
                f"calibration is for model {self.model_name or '?'} sha256 "
                f"{self.model_sha256[:12]}..., not {name or 'this model'} sha256 {sha256[:12]}...; "
                "recalibrate with `uaq calibrate`"
            )


#: The bounds reach this many ID ranges beyond the calibration states' range on each side:
#: a state three times as far out as any seen is not one the model was trained for, whatever
#: its energy (a vanilla network's energy grows with its input). Wide enough that nominal
#: states of fresh episodes stay inside (``tests/runtime/test_bounds.py``).
BOUNDS_MARGIN = 1.0
#: Observations with more components than this get one bound for all of them (frames).
MAX_BOUNDS_COMPONENTS = 1024


def observation_bounds(states) -> dict[str, Any]:
    """The bounds of ``states`` [n, *obs_shape] (the calibration's ID states): per component
    for vector observations of at most :data:`MAX_BOUNDS_COMPONENTS`, else one pair for all
    components; the range widened by :data:`BOUNDS_MARGIN` ranges on each side (and by a
    small floor where a component never moved)."""
    x = np.asarray(states)
    if not (np.issubdtype(x.dtype, np.number) or x.dtype == bool):
        x = x.astype(np.float64)
    x = x.reshape(len(x), -1)
    if not np.issubdtype(x.dtype, np.integer) and x.dtype != bool:  # integers are finite
        finite = np.isfinite(x).all(axis=1)
        x = x if finite.all() else x[finite]  # no copy of frame stacks: 26,000 are 0.7 GB
    if x.size == 0:
        raise CalibrationError("bounds need at least one finite calibration state")
    per = x.shape[1] <= MAX_BOUNDS_COMPONENTS
    lo, hi = (x.min(axis=0), x.max(axis=0)) if per else (x.min(), x.max())
    lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
    pad = BOUNDS_MARGIN * (hi - lo) + 1e-3 * np.maximum(1.0, np.maximum(abs(lo), abs(hi)))
    low, high = (lo - pad).tolist(), (hi + pad).tolist()
    return {"low": low, "high": high, "margin": BOUNDS_MARGIN}


def calibration_files(path: str | Path) -> list[Path]:
    """The files a calibration needs, the JSON first: with an alarm whose dynamics model
    lies beside it (a relative path), that file too. What to copy or mount together."""
    p = Path(path)
    cal = Calibration.load(p)
    tm = (cal.alarm or {}).get("transition_model")
    if not tm or Path(tm["file"]).is_absolute():
        return [p]
    return [p, p.parent / tm["file"]]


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
    episodes=None,
) -> Calibration:
    """Calibrate a threshold on ID ``scores`` [n] (higher = in-distribution).

    Without ``episodes`` the states are taken as exchangeable: the order-statistic threshold
    (method 'state'). With ``episodes`` [n] (the episode of each score) the episodes are the
    exchangeable unit: :func:`episode_threshold` (method 'episode'), which holds on states of
    fresh episodes. With ``heldout_fraction > 0`` a random split (of states, or of episodes)
    is kept out of the threshold and used to report the realised TPR.
    """
    s = np.asarray(scores, dtype=np.float64).reshape(-1)
    if s.size == 0 or not np.all(np.isfinite(s)):
        raise CalibrationError("calibration scores must be a non-empty array of finite values")
    if not 0.0 <= heldout_fraction < 1.0:
        raise CalibrationError(f"heldout_fraction must be in [0, 1), got {heldout_fraction}")
    ep = None if episodes is None else np.unique(np.asarray(episodes).reshape(-1),
                                                 return_inverse=True)[1]  # fmt: skip
    if ep is not None and ep.size != s.size:
        raise CalibrationError(f"{s.size} scores but {ep.size} episode labels")
    heldout = None
    if heldout_fraction > 0:
        rng = np.random.default_rng(seed)
        if ep is None:
            perm = rng.permutation(s.size)
            n_held = int(round(heldout_fraction * s.size))
            held, s = s[perm[:n_held]], s[perm[n_held:]]
        else:
            m = int(ep.max()) + 1
            held_eps = rng.permutation(m)[: int(round(heldout_fraction * m))]
            is_held = np.isin(ep, held_eps)
            held, s, ep = s[is_held], s[~is_held], ep[~is_held]
    n = int(s.size)
    if ep is None:
        k = order_statistic_rank(n, tpr, confidence)
        threshold = float(np.sort(s)[k - 1])
        probability = guaranteed_probability(n, k, tpr)
    else:
        threshold = episode_threshold(s, ep, tpr, confidence)
        k = int(np.sum(s < threshold)) + 1  # the threshold's rank among the pooled scores
        probability = float(confidence)  # the bound's nominal level (asymptotic in episodes)
    if heldout_fraction > 0:
        heldout = {"n": int(held.size), "realised_tpr": float(np.mean(accepts(held, threshold)))}
    return Calibration(
        threshold=threshold,
        tpr_target=float(tpr),
        confidence=float(confidence),
        n=n,
        rank=k,
        empirical_quantile=float(np.quantile(s, 1.0 - tpr)),
        guaranteed_probability=probability,
        id_quantiles={str(q): float(np.quantile(s, q)) for q in QUANTILE_LEVELS},
        model_sha256=model_sha256,
        score_output=score_output,
        model_name=model_name,
        source=dict(source or {}),
        heldout=heldout,
        created=datetime.now(UTC).isoformat(timespec="seconds"),
        package_version=package_version,
        method="state" if ep is None else "episode",
        n_episodes=None if ep is None else int(np.unique(ep).size),
    )

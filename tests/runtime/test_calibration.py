import json
import math

import numpy as np
import pytest

from uaq_monitor.errors import CalibrationError
from uaq_monitor.runtime.calibration import (
    Calibration,
    binomial_sf,
    calibrate_scores,
    guaranteed_probability,
    order_statistic_rank,
)

# Continuous score distributions with their survival functions (true TPR at a threshold).
DISTS = {
    "normal": (
        lambda rng, n: rng.normal(3.0, 2.0, n),
        lambda t: 0.5 * math.erfc((t - 3.0) / (2.0 * math.sqrt(2.0))),
    ),
    "exponential": (lambda rng, n: rng.exponential(1.5, n), lambda t: math.exp(-max(t, 0) / 1.5)),
    "uniform": (
        lambda rng, n: rng.uniform(-1.0, 4.0, n),
        lambda t: min(1.0, max(0.0, (4.0 - t) / 5.0)),
    ),
    "gumbel_left_skew": (lambda rng, n: -rng.gumbel(0.0, 1.0, n), lambda t: math.exp(-math.exp(t))),
}


def test_binomial_tail_matches_direct_sum():
    n, p = 30, 0.05
    sf = binomial_sf(n, p)
    direct = [
        sum(math.comb(n, j) * p**j * (1 - p) ** (n - j) for j in range(k, n + 1))
        for k in range(n + 1)
    ]
    assert np.allclose(sf, direct, atol=1e-12)


@pytest.mark.parametrize("dist", sorted(DISTS))
@pytest.mark.parametrize("n", [100, 1000])
def test_guarantee_holds_by_simulation(dist, n):
    sample, survival = DISTS[dist]
    tpr, conf, reps = 0.95, 0.95, 2000
    k = order_statistic_rank(n, tpr, conf)
    p_guaranteed = guaranteed_probability(n, k, tpr)
    rng = np.random.default_rng(12345)
    hits = 0
    for _ in range(reps):
        cal = calibrate_scores(sample(rng, n), model_sha256="x", tpr=tpr, confidence=conf)
        hits += survival(cal.threshold) >= tpr
    frac = hits / reps
    # The realised fraction estimates p_guaranteed (>= conf) with Monte Carlo error
    # sqrt(p(1-p)/reps) ~ 0.005; allow three of those below it.
    assert frac >= p_guaranteed - 3 * math.sqrt(p_guaranteed * (1 - p_guaranteed) / reps)
    # And the plain empirical quantile does not give the guarantee.
    assert k < round((1 - tpr) * n)


def test_too_few_states_is_an_error_that_says_how_many():
    with pytest.raises(CalibrationError, match="need at least 59"):
        calibrate_scores(np.arange(40.0), model_sha256="x")
    assert calibrate_scores(np.arange(59.0), model_sha256="x").threshold == 0.0


def test_heldout_split_reports_realised_tpr():
    s = np.random.default_rng(0).normal(size=5000)
    cal = calibrate_scores(s, model_sha256="x", heldout_fraction=0.2, seed=1)
    assert cal.n == 4000 and cal.heldout["n"] == 1000
    assert 0.93 < cal.heldout["realised_tpr"] < 0.99


def test_round_trip_and_model_pairing(tmp_path):
    cal = calibrate_scores(np.arange(1000.0), model_sha256="a" * 64, model_name="m")
    p = tmp_path / "c.json"
    cal.save(p)
    back = Calibration.load(p)
    assert back == cal
    back.check_model("a" * 64)
    with pytest.raises(CalibrationError, match="recalibrate"):
        back.check_model("b" * 64, "other")
    p.write_text("{broken")
    with pytest.raises(CalibrationError, match="not valid JSON"):
        Calibration.load(p)
    p.write_text('{"format": "uaq-calibration", "format_version": 1, "threshold": 1}')
    with pytest.raises(CalibrationError, match="malformed"):
        Calibration.load(p)
    with pytest.raises(CalibrationError, match="finite"):
        calibrate_scores([1.0, np.nan], model_sha256="x")


def _dips(rng, m, length=200):
    # one episode in five drops by 4 sigma for its second half: low scores come in episodes
    x = rng.normal(0.0, 1.0, (m, length))
    x[rng.random(m) < 0.2, length // 2 :] -= 4.0
    return x


def test_episode_level_threshold_holds_on_fresh_episodes_of_a_correlated_sequence():
    rng = np.random.default_rng(1)
    fresh = _dips(rng, 4000).reshape(-1)
    reps, hits = 200, {"state": 0, "episode": 0}
    for _ in range(reps):
        x = _dips(rng, 50)
        labels = np.repeat(np.arange(50), x.shape[1])
        for method, eps in (("state", None), ("episode", labels)):
            cal = calibrate_scores(x.reshape(-1), model_sha256="x", episodes=eps)
            assert cal.method == method
            hits[method] += np.mean(fresh >= cal.threshold) >= 0.95
    # the state-level rule trusts 10,000 correlated states and misses the target often; the
    # episode-level one reaches it about as often as promised (Monte Carlo sd ~0.016)
    assert hits["state"] / reps < 0.8
    assert hits["episode"] / reps >= 0.9


def test_episode_level_calibration_records_and_splits_by_episode(tmp_path):
    rng = np.random.default_rng(0)
    x = rng.normal(0, 1, (20, 100))
    labels = np.repeat(np.arange(20), 100)
    cal = calibrate_scores(x.reshape(-1), model_sha256="a" * 64, episodes=labels,
                           heldout_fraction=0.25, seed=3)  # fmt: skip
    assert (cal.method, cal.n_episodes, cal.n) == ("episode", 15, 1500)
    assert cal.heldout["n"] == 500  # 5 whole episodes held out
    cal.save(tmp_path / "c.json")
    assert Calibration.load(tmp_path / "c.json") == cal
    with pytest.raises(CalibrationError, match="at least 5 episodes"):
        calibrate_scores(x[:3].reshape(-1), model_sha256="x", episodes=labels[:300])
    with pytest.raises(CalibrationError, match="episode labels"):
        calibrate_scores(x.reshape(-1), model_sha256="x", episodes=labels[:10])


def test_version_1_calibration_files_still_load(tmp_path):
    cal = calibrate_scores(np.arange(100.0), model_sha256="a" * 64)
    d = cal.to_dict()
    d["format_version"] = 1
    del d["method"], d["n_episodes"]
    (tmp_path / "v1.json").write_text(json.dumps(d))
    old = Calibration.load(tmp_path / "v1.json")
    assert old.method == "state" and old.threshold == cal.threshold
    d["format_version"] = 4
    (tmp_path / "v4.json").write_text(json.dumps(d))
    with pytest.raises(CalibrationError, match="reads 1 or 2 or 3"):
        Calibration.load(tmp_path / "v4.json")


def test_a_version_2_alarm_loads_without_the_parts_that_watched_the_bare_product(tmp_path):
    """Version 2's whiteness parts were calibrated on another score: loaded as they were,
    their thresholds would be read against the likelihood ratio. They are left out, with a
    warning that names them; the other parts and a version-3 file load as written."""
    part = {"mu": 0.0, "sigma": 1.0, "h": 5.0, "k": 0.5}
    up = {**part, "side": "upper"}
    settings = {"energy": part, "transition": part, "whiteness1_upper": up,
                "whiteness2_lower": part}  # fmt: skip
    d = calibrate_scores(np.arange(100.0), model_sha256="a" * 64).to_dict()
    d["alarm"] = {"settings": settings, "rate_per_1000": 0.1, "episodes": 100}
    d["format_version"] = 2
    (tmp_path / "v2.json").write_text(json.dumps(d))
    with pytest.warns(UserWarning, match="whiteness1_upper, whiteness2_lower .* left out"):
        old = Calibration.load(tmp_path / "v2.json")
    assert sorted(old.alarm["settings"]) == ["energy", "transition"]
    assert old.alarm["rate_per_1000"] == 0.1
    d["format_version"] = 3
    (tmp_path / "v3.json").write_text(json.dumps(d))
    assert Calibration.load(tmp_path / "v3.json").alarm["settings"] == settings


def test_evaluation_intervals_resample_whole_episodes(model_path):
    pytest.importorskip("scipy")
    from uaq_monitor.artifact import load_artifact
    from uaq_monitor.evaluation.calibrate import evaluate_model
    from uaq_monitor.runtime.scoring import score_states

    art = load_artifact(model_path)
    rng = np.random.default_rng(0)
    episode = rng.normal(0.0, 1.0, (50, 4)).astype(np.float32)
    ood = rng.normal(0.0, 3.0, (400, 4)).astype(np.float32)
    cal = calibrate_scores(
        score_states(art, np.tile(episode, (4, 1))), model_sha256=art.sha256, confidence=0.5
    )

    # ten copies of one episode: every episode resample is the same ID set, so the TPR at
    # the threshold has no spread; the OOD states are resampled one by one
    same = evaluate_model(art, cal, np.tile(episode, (10, 1)), ood, episode_lengths=[50] * 10,
                          reps=200)  # fmt: skip
    lo, hi = same["interval"]["tpr_at_threshold"]
    assert lo == hi == same["tpr_at_threshold"]
    lo, hi = same["interval"]["fpr_at_threshold"]
    assert lo < same["fpr_at_threshold"] < hi

    # ten different episodes: the TPR interval is a real interval around the estimate
    ids = rng.normal(0.0, 1.0, (500, 4)).astype(np.float32)
    res = evaluate_model(art, cal, ids, ood, episode_lengths=[50] * 10, reps=200)
    for key in ("fpr95", "auroc", "tpr_at_threshold", "fpr_at_threshold"):
        lo, hi = res["interval"][key]
        assert lo <= res[key] <= hi, key
    assert res["interval"]["tpr_at_threshold"][0] < res["interval"]["tpr_at_threshold"][1]
    assert "interval" not in evaluate_model(art, cal, ids, ood)

    with pytest.raises(CalibrationError, match="at least 2 episodes"):
        evaluate_model(art, cal, ids, ood, episode_lengths=[500])


def test_bounds_read_frames_as_they_are_and_vectors_without_their_non_finite_rows():
    from uaq_monitor.runtime.calibration import BOUNDS_MARGIN, observation_bounds

    frames = np.random.default_rng(0).integers(3, 250, (20, 4, 84, 84), dtype=np.uint8)
    b = observation_bounds(frames)  # one pair for all components, the integers not copied
    assert b == observation_bounds(frames.astype(np.float64))
    span = float(frames.max()) - float(frames.min())
    assert b["low"] < float(frames.min()) - BOUNDS_MARGIN * span + 1e-9 < b["high"]
    vectors = np.array([[0.0, 1.0], [np.nan, 50.0], [2.0, 3.0]])
    v = observation_bounds(vectors)  # per component; the NaN row left out
    assert v["high"][1] < 50.0 and v == observation_bounds(vectors[[0, 2]].astype(np.float32))
    with pytest.raises(Exception, match="at least one finite"):
        observation_bounds(np.full((2, 3), np.nan))

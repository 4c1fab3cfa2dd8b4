import numpy as np
import pytest

from uaq_monitor.runtime.alarm import WindowAlarm, upper_rank


def test_window_alarm_needs_min_ood_of_last_window():
    a = WindowAlarm(window=5, min_ood=3)
    seq = [True, False, True, False, False, True, True, False, False, False]
    out = [a.update(x) for x in seq]
    # windows ending at each step hold (1,1,2,2,2,2,3,2,2,1) OOD states
    assert out == [False, False, False, False, False, False, True, False, False, False]
    a.reset()
    assert [a.update(True) for _ in range(3)] == [False, False, True]
    with pytest.raises(ValueError):
        WindowAlarm(window=3, min_ood=4)


def _nominal(rng, m, length=300):
    return [rng.normal(0.0, 1.0, length) for _ in range(m)]


def test_cusum_alarms_after_a_mean_shift_not_before_at_the_calibrated_rate():
    import numpy as np

    from uaq_monitor.runtime.alarm import CusumAlarm

    rng = np.random.default_rng(0)
    # 0.5 false alarms per 1,000 steps on 300-step episodes: 15% of nominal episodes
    alarm = CusumAlarm.calibrate(_nominal(rng, 400), rate_per_1000=0.5)
    fresh = _nominal(rng, 1000)
    fired = []
    for ep in fresh:
        alarm.reset()
        fired.append(any([alarm.update(float(x)) for x in ep]))
    assert 0.10 <= np.mean(fired) <= 0.20  # Monte Carlo sd ~0.011 around 0.15
    # a drop of 2 nominal sds at step 150: caught soon after, rarely before
    early, delays = 0, []
    for ep in _nominal(rng, 200):
        ep[150:] -= 2.0
        alarm.reset()
        flags = [alarm.update(float(x)) for x in ep]
        first = flags.index(True) if True in flags else None
        if first is not None and first < 150:
            early += 1
        elif first is not None:
            delays.append(first - 150)
    assert early / 200 <= 0.12 and len(delays) >= 0.85 * 200
    assert np.median(delays) <= 15


def test_cusum_latches_treats_nan_as_a_large_step_and_validates():
    import math

    import pytest

    from uaq_monitor.runtime.alarm import CusumAlarm

    a = CusumAlarm(mu=0.0, sigma=1.0, h=10.0, k=0.5, max_z=20.0)
    assert a.update(math.nan) is True  # one NaN: z = max_z = 20 > h + k
    assert a.update(5.0) is True  # latched until reset
    a.reset()
    assert a.update(0.0) is False and a.s == 0.0
    with pytest.raises(ValueError, match="sigma > 0"):
        CusumAlarm(mu=0.0, sigma=0.0, h=1.0)
    with pytest.raises(ValueError, match="h > 0"):
        CusumAlarm(mu=0.0, sigma=1.0, h=-1.0)


def _fires(alarm, episodes) -> int:
    """Episodes on which the alarm fires (fed the same scores to every part)."""
    n = 0
    for parts in zip(*episodes, strict=True):
        alarm.reset()
        n += any(alarm.update(*step) for step in zip(*parts, strict=True))
    return n


def test_shift_alarm_spends_the_budget_on_the_union_of_its_parts_and_reads_older_records():
    import numpy as np

    from uaq_monitor.runtime.alarm import LEAKS, CusumAlarm, ShiftAlarm

    rng = np.random.default_rng(0)

    def nominal(n):
        return [[rng.normal(0, 1, 300) for _ in range(n)] for _ in range(3)]

    cal, fresh = nominal(200), nominal(200)
    lower = ("energy", "transition", "observer")

    def scores(c):
        return dict(zip(("energy", "transition", "observer"), c, strict=False))

    # 0.3 per 1,000 steps of 300-step episodes: 9% of episodes, 18 of 200, may alarm
    three = ShiftAlarm.calibrate(scores(cal), 0.3, parts=lower)
    assert three.part_names == lower
    assert 14 <= _fires(three, cal) <= 18
    assert 0.04 <= _fires(three, fresh) / 200 <= 0.15
    # every part the scores support: the transition score's upper side too, same budget
    four = ShiftAlarm.calibrate(scores(cal), 0.3)
    assert four.part_names == (*lower, "transition_upper", "energy_fast", "transition_fast",
                               "observer_fast")  # fmt: skip
    assert four.energy.leak == 0.0 and four.energy_fast.leak == LEAKS["energy_fast"] > 0
    assert four.transition_upper.side == "upper"
    # one score watched three times: the union is one part, and gets the whole budget
    same = ShiftAlarm.calibrate(scores([cal[0]] * 3), 0.3, parts=lower)
    assert same.energy.h == same.transition.h == CusumAlarm.calibrate(cal[0], 0.3).h
    two = ShiftAlarm.calibrate(scores(cal[:2]), 0.3, parts=lower)
    assert two.observer is None and 14 <= _fires(two, cal[:2]) <= 18
    # any part fires the alarm; a part whose score is None (no transition yet) waits
    a = ShiftAlarm.from_dict(three.to_dict())
    a.reset()
    assert not a.update(0.0, None, None)
    assert a.update(0.0, 0.0, -1e9) and a.observer.fired and not a.transition.fired
    a.reset()
    assert not a.fired
    # a record written before the observer (and the sides) existed loads without them
    old = {k: three.energy.to_dict() if k == "energy" else three.transition.to_dict()
           for k in ("energy", "transition")}  # fmt: skip
    for v in old.values():
        v.pop("side"), v.pop("leak")
    assert ShiftAlarm.from_dict(old).observer is None
    assert ShiftAlarm.from_dict(old).transition.side == "lower"
    assert ShiftAlarm.from_dict(old).transition.leak == 0.0
    with pytest.raises(ValueError, match="malformed alarm settings"):
        ShiftAlarm.from_dict({"transition": None})


def test_cusum_step_is_one_recursion_for_floats_and_arrays():
    import numpy as np

    from uaq_monitor.runtime.alarm import cusum_step

    rng = np.random.default_rng(0)
    scores = np.r_[rng.normal(0, 2, 200), np.nan, np.inf, -np.inf, 1e300]
    params = (0.1, 0.7, 0.5, 50.0)  # mu, sigma, k, max_z
    s_float, s_array = 0.0, np.zeros(1)
    for v in scores:
        s_float = cusum_step(s_float, float(v), params[0], params[1], params[2], params[3])
        s_array = cusum_step(s_array, np.array([v]), params[0], params[1], params[2], params[3])
        assert isinstance(s_float, float) and s_float == pytest.approx(float(s_array[0]))


def test_the_upper_side_alarms_on_a_score_that_runs_high_and_round_trips():
    from uaq_monitor.runtime.alarm import CusumAlarm

    up = CusumAlarm(mu=0.0, sigma=1.0, h=5.0, side="upper")
    assert not any(up.update(-3.0) for _ in range(50))  # low scores: the other side's business
    assert any(up.update(2.0) for _ in range(5)) and up.s > 5.0
    assert CusumAlarm(**up.to_dict()).side == "upper"
    with pytest.raises(ValueError, match="side"):
        CusumAlarm(mu=0.0, sigma=1.0, h=1.0, side="both")


def test_whiteness_is_the_autoregression_likelihood_ratio_and_follows_the_correlation():
    """A lag's mean score is the expected log-likelihood ratio of an autoregression with
    coefficient r at that lag against white noise, -log(1 - r^2) / 2 + r (rho - r) / (1 -
    r^2) for innovations whose correlation at the lag is rho: below 0 for white ones, above
    for correlated ones; large uncorrelated innovations do not read as correlation."""
    import math

    import numpy as np

    from uaq_monitor.runtime.transition import (
        WHITENESS_LAGS,
        WHITENESS_RHO,
        push_innovation,
        whiteness,
    )

    rng = np.random.default_rng(0)
    lags = max(WHITENESS_LAGS)
    r = WHITENESS_RHO

    def expected(rho):
        return -0.5 * math.log(1 - r * r) + r * (rho - r) / (1 - r * r)

    def mean_scores(z):  # z [T, d]: one stream's innovations -> mean score per lag
        hist, out = None, []
        for t in range(len(z)):
            if hist is not None and len(hist) == lags:
                out.append(whiteness(z[t][None], hist[None])[0])
            hist = push_innovation(hist, z[t])
        return np.mean(out, axis=0)

    white = rng.normal(size=(4000, 3))
    ar2 = np.zeros_like(white)  # x_t = 0.9 x_{t-2} + e: lag 1 uncorrelated, lag 2 0.9
    for t in range(2, len(ar2)):
        ar2[t] = 0.9 * ar2[t - 2] + np.sqrt(1 - 0.81) * white[t]
    np.testing.assert_allclose(mean_scores(white), expected(0.0), atol=0.05)
    lag1, lag2 = mean_scores(ar2)
    assert lag1 == pytest.approx(expected(0.0), abs=0.1)
    assert lag2 == pytest.approx(expected(0.9), abs=0.1) and lag2 > 0 > lag1
    # one large innovation after a small one: the bare product is 0.9 (all of the
    # correlation score), the ratio says the pair is less likely correlated than white
    big = whiteness(np.full((1, 3), 3.0), np.full((1, lags, 3), 0.3))[0, 0]
    assert big < expected(0.0)
    missing = np.full((1, lags, 3), np.nan)
    missing[0, 0] = 1.0  # only the lag-1 innovation is known yet
    w = whiteness(white[:1], missing)[0]
    assert np.isfinite(w[0]) and np.isnan(w[1])


def test_the_change_scores_shrink_when_white_observation_noise_becomes_correlated():
    """Strong white noise on a still state: the one- and two-step differences have twice the
    noise's variance; AR(1) noise (0.95) shrinks the one-step change, AR(2) noise with only a
    lag-2 coefficient the two-step one and not the one-step one, a frozen sensor both; the
    first step of a stream has no lag-2 score."""
    import numpy as np

    from uaq_monitor.runtime.transition import change_scores, difference_scale

    rng = np.random.default_rng(0)
    n, d = 4000, 3

    def ar(coeffs):
        x, e = np.zeros((n, d)), rng.normal(size=(n, d))
        for t in range(2, n):
            x[t] = sum(c * x[t - 1 - i] for i, c in enumerate(coeffs)) + e[t]
        return x / x.std(axis=0)

    nominal = rng.normal(size=(n, d))
    scale = difference_scale(nominal[:-1], nominal[1:])
    np.testing.assert_allclose(scale, np.sqrt(2), rtol=0.1)

    def mean_scores(obs):
        diff = np.diff(obs, axis=0)
        return change_scores(diff[1:], diff[:-1], scale).mean(axis=0)

    base1, base2 = mean_scores(nominal)
    lag1, lag2 = mean_scores(ar([0.95]))
    assert lag1 < 0.3 * base1 and lag2 < 0.5 * base2
    lag1, lag2 = mean_scores(ar([0.0, 0.95]))
    assert lag1 == pytest.approx(base1, rel=0.2) and lag2 < 0.3 * base2
    assert np.allclose(mean_scores(np.ones((n, d))), 0.0)
    first = change_scores(nominal[1:2] - nominal[:1], np.full((1, d), np.nan), scale)[0]
    assert np.isfinite(first[0]) and np.isnan(first[1])
    # a dimension that never moves (a contact flag): its std, else 1, never a 0 scale
    still = np.c_[nominal, np.zeros(n), np.r_[np.zeros(n - 1), 1.0]]
    assert (difference_scale(still[:-1], still[1:]) > 0).all()


def test_a_diverged_estimate_restarts():
    import numpy as np

    from uaq_monitor.runtime.transition import bound_estimate

    bounds = (np.array([-1.0, -1.0], np.float32), np.array([1.0, 1.0], np.float32))
    est, bad = bound_estimate(np.array([[0.5, 0.5], [0.5, 3.0], [np.inf, 0.0]]), bounds)
    assert bad.tolist() == [False, True, True]
    assert np.isnan(est[1:]).all() and est[0].tolist() == [0.5, 0.5]


def test_the_noise_structure_parts_get_their_share_and_the_episode_count_resolves_it():
    import numpy as np

    from uaq_monitor.evaluation.calibrate import alarm_episodes_needed
    from uaq_monitor.runtime.alarm import (
        TEMPORAL,
        TEMPORAL_SHARE,
        ShiftAlarm,
        budget_groups,
        cusum_step,
    )

    rng = np.random.default_rng(1)
    m = 1500  # 0.1 per 1,000 on 200-step episodes: 2% may alarm; the temporal parts 0.4%
    eps = {k: [rng.normal(0, 1, 200) for _ in range(m)]
           for k in ("energy", "transition", "whiteness1")}  # fmt: skip
    notes: list[str] = []
    a = ShiftAlarm.calibrate(eps, 0.1, notes=notes)
    assert [share for _, share in budget_groups(a.part_names)] == [0.8, TEMPORAL_SHARE]
    assert not notes  # 1,500 episodes resolve both groups
    fresh = {k: [rng.normal(0, 1, 200) for _ in range(m)] for k in eps}

    score = {"energy": "energy", "transition": "transition", "transition_upper": "transition"}

    def fires(names):  # the share of fresh episodes on which any of the parts fires
        hit = np.zeros(m, bool)
        for p in names:  # each part's CUSUM, all episodes at once (cusum_step's arrays)
            c, x = a.parts[p], np.stack(fresh[score.get(p, "whiteness1")])
            s = np.zeros(m)
            for t in range(x.shape[1]):
                s = cusum_step(s, x[:, t], c.mu, c.signed_sigma, c.k, c.max_z, c.leak)
                hit |= s > c.h
        return hit.mean()

    temporal = [p for p in a.part_names if p not in ("energy", "transition")]
    assert fires(temporal) <= 0.02 * TEMPORAL_SHARE * 2.5  # about 0.4%, not 2%
    assert 0.01 <= fires(list(a.part_names)) <= 0.03
    # the three temporal parts share 0.4% of the episodes: 3 + 2 episodes of it need 1,250;
    # the four others, 1.6%, need 375
    assert sum(p in TEMPORAL for p in a.part_names) == 3
    assert alarm_episodes_needed(0.1, 200.0, a.part_names) == 1250
    assert alarm_episodes_needed(0.1, 200.0, a.part_names[:1]) == 150
    assert alarm_episodes_needed(0.1, 5000.0) == 100  # at least MIN_ALARM_EPISODES


def _correlated_maxima(rng, parts: int, m: int, rho: float = 0.3):
    common = rng.standard_normal((1, m))
    return np.exp(np.sqrt(rho) * common + np.sqrt(1 - rho) * rng.standard_normal((parts, m)))


def test_joint_thresholds_hold_the_rate_on_fresh_episodes_and_say_when_they_cannot():
    """Eight parts with correlated episode maxima, 200 calibration episodes, 4% allowed: a
    fresh episode fires some part on at most 4% on average over 200 calibrations. Taking the
    episodes *above* the common rank (a union of per-part quantiles, the rule before)
    gave 5.0% here: the episodes at the rank, up to one per part, were not counted. At 1%
    the 200 episodes cannot resolve eight parts (each part's largest maximum may be in an
    episode of its own): thresholds at the largest maxima, flagged unresolved, and
    :func:`resolving_episodes` episodes resolve it."""
    from uaq_monitor.runtime.alarm import _joint_thresholds, resolving_episodes

    rng = np.random.default_rng(0)
    rates = []
    for _ in range(200):
        hs, resolved = _joint_thresholds(_correlated_maxima(rng, 8, 200), 0.04)
        assert resolved
        fresh = _correlated_maxima(rng, 8, 2000)
        rates.append(np.mean((fresh > np.array(hs)[:, None]).any(axis=0)))
    assert np.mean(rates) <= 0.04
    # one part: the exchangeable order statistic of upper_rank
    one = _correlated_maxima(rng, 1, 99)
    assert _joint_thresholds(one, 0.05)[0] == [upper_rank(one[0], 0.05)]
    cal = _correlated_maxima(rng, 8, 200)
    hs, resolved = _joint_thresholds(cal, 0.01)
    assert not resolved and hs == cal.max(axis=1).tolist()
    m = resolving_episodes(0.01, 8)
    assert m == 1000 and _joint_thresholds(_correlated_maxima(rng, 8, m), 0.01)[1]


def test_with_a_confidence_the_rate_holds_for_most_calibrations_not_only_on_average():
    """The average rule lets one calibration's rate run well above the asked 4% (about half
    the calibrations do; on LunarLander one calibration's realised rate was 0.148 per 1,000
    steps for 0.1 asked); with confidence 0.95 at least 95% of the calibrations hold it,
    for one part exactly (the rate of a threshold is known here: 1 - the normal cdf) and for
    eight correlated parts, the same count of calibration episodes reaching the rank. It
    costs higher thresholds, and more episodes to resolve a budget."""
    from scipy.stats import norm

    from uaq_monitor.runtime.alarm import _joint_thresholds, allowed_episodes, resolving_episodes

    rng = np.random.default_rng(5)
    m, p = 400, 0.04
    held = {None: [], 0.95: []}
    for _ in range(400):
        one = rng.standard_normal((1, m))
        for c in held:
            (h,), resolved = _joint_thresholds(one, p, c)
            held[c].append(resolved and norm.sf(h) <= p)
    assert np.mean(held[0.95]) >= 0.93  # 0.95 up to the draws' noise (sd 0.011)
    assert 0.3 <= np.mean(held[None]) <= 0.7  # the average rule: about half
    several = []
    for _ in range(100):
        hs, resolved = _joint_thresholds(_correlated_maxima(rng, 8, 2000), p, 0.95)
        fresh = _correlated_maxima(rng, 8, 20_000)
        several.append(resolved and np.mean((fresh > np.array(hs)[:, None]).any(axis=0)) <= p)
    assert np.mean(several) >= 0.9
    # the count: a binomial lower quantile, below the average rule's p (m + 1)
    assert allowed_episodes(400, 0.04, None) == pytest.approx(16.04)
    assert 9 <= allowed_episodes(400, 0.04, 0.95) < 16
    assert allowed_episodes(10, 0.01, 0.95) == 0.0  # no count holds that: unresolved
    need = resolving_episodes(0.01, 8, 0.95)
    assert need > resolving_episodes(0.01, 8) == 1000
    assert allowed_episodes(need, 0.01, 0.95) >= 10 > allowed_episodes(need - 1, 0.01, 0.95)
    assert _joint_thresholds(_correlated_maxima(rng, 8, need), 0.01, 0.95)[1]


def test_a_block_of_equal_maxima_does_not_use_up_the_budget():
    """A leaking sum stops at its ceiling, (max_z - k) / leak: in a deployment whose
    fallback drives some nominal episodes far off (the bundled CartPole agent with the
    fallback on every flag: about one in eight), those episodes' fast part all have the
    same maximum. Ranked with ties at their highest rank they all reached the top rank and
    the group was unresolved (thresholds at the largest maxima, no false alarm in 1,200
    fresh episodes where 5% were asked); ranked with ties broken at random they spread
    over their ranks, the rate holds and some fresh episodes alarm (here 1.3%: conservative,
    as the tied episodes' ranks spend budget on a part that cannot fire above its
    ceiling)."""
    from uaq_monitor.runtime.alarm import _joint_thresholds

    rng = np.random.default_rng(3)

    def draw(m):
        off = rng.random(m) < 0.12  # episodes the fallback drove off
        slow = np.where(off, 1e4 * (1 + rng.random(m)), rng.exponential(50, m))
        fast = np.where(off, 247.5, rng.exponential(20, m))  # at its ceiling when off
        return np.stack([slow, fast])

    hs, resolved = _joint_thresholds(draw(900), 0.04)
    assert resolved and hs[1] == 247.5  # the fast part's threshold is its ceiling
    fresh = draw(20_000)
    rate = np.mean((fresh > np.array(hs)[:, None]).any(axis=0))
    assert 0.005 <= rate <= 0.04 + 1 / 901


def test_an_unresolved_budget_is_a_warning_that_names_the_episodes_needed():
    from uaq_monitor.runtime.alarm import ShiftAlarm

    rng = np.random.default_rng(2)
    eps = {k: [rng.normal(0, 1, 100) for _ in range(120)]
           for k in ("energy", "transition", "whiteness1")}  # fmt: skip
    notes: list[str] = []
    # 1% of 100-step episodes: the four main parts get 0.8% (750 episodes resolve it), the
    # three temporal ones 0.2% (2,500)
    ShiftAlarm.calibrate(eps, 0.1, notes=notes)
    main, temporal = notes
    assert main.startswith("warning: 120 nominal episodes do not resolve 0.80%")
    assert "(energy, transition, energy_fast, transition_fast)" in main
    assert "calibrate on 750 or more" in main
    assert "0.20%" in temporal and "transition_upper" in temporal
    assert "calibrate on 2500 or more" in temporal


def test_short_episodes_without_a_part_score_keep_the_other_parts_calibrated():
    """A 2-step episode has no lag-2 whiteness: that part's sum never moves there (maximum 0);
    the episode still counts for the energy, and a part with no score anywhere is left out."""
    import numpy as np

    from uaq_monitor.runtime.alarm import ShiftAlarm

    rng = np.random.default_rng(5)
    lengths = rng.integers(2, 12, 300)
    energy = [rng.normal(0, 1, n) for n in lengths]
    whiteness2 = [rng.normal(0, 0.3, max(n - 3, 0)) for n in lengths]  # empty when short
    notes: list[str] = []
    alarm = ShiftAlarm.calibrate({"energy": energy, "whiteness2": whiteness2}, 5.0, notes=notes)
    assert {"energy", "whiteness2_lower", "whiteness2_upper"} <= set(alarm.part_names)
    assert any(n == 0 for n in map(len, whiteness2))
    # every episode is one of the energy's: its threshold is that of all 300
    alone = ShiftAlarm.calibrate({"energy": energy}, 5.0)
    assert alarm.energy.mu == alone.energy.mu and alarm.energy.sigma == alone.energy.sigma
    never = [np.array([])] * len(energy)
    alarm = ShiftAlarm.calibrate({"energy": energy, "whiteness2": never}, 5.0, notes=notes)
    assert alarm.part_names == ("energy", "energy_fast")
    assert any("whiteness2_lower" in n and "at least 2" in n for n in notes)


def test_fast_parts_forget_a_long_nominal_stretch_and_catch_a_short_shift():
    """Nominal episodes of which one in ten holds a 400-step stretch that runs 1 sigma low
    (a regime the dynamics model fits less well: LunarLander's leg contacts): Page's sum
    builds up over it and its threshold passes a 3-sigma shift of 25 steps in most short
    episodes; the fast parts (a leaking sum, memory of about 5 steps) catch it in every one,
    and the alarm with them stays within its budget on fresh nominal episodes."""
    import numpy as np

    from uaq_monitor.runtime.alarm import CusumAlarm, ShiftAlarm, cusum_step

    # the leaking sum is bounded: a constant step z - k settles at (z - k) / leak
    s = 0.0
    for _ in range(200):
        s = cusum_step(s, -1.0, 0.0, 1.0, 0.5, 50.0, 0.2)
    assert s == pytest.approx(0.5 / 0.2)
    with pytest.raises(ValueError, match="leak"):
        CusumAlarm(mu=0.0, sigma=1.0, h=1.0, leak=1.0)

    rng = np.random.default_rng(1)

    def episode(long: bool) -> np.ndarray:
        x = rng.normal(0, 1, 600 if long else 100)
        if long:
            x[100:500] -= 1.0
        return x

    def nominal(n):
        eps = [episode(i % 10 == 0) for i in range(n)]
        return {"energy": eps, "transition": [e + rng.normal(0, 0.1, len(e)) for e in eps]}

    cal, fresh = nominal(1000), nominal(1000)
    parts = ("energy", "transition")
    slow = ShiftAlarm.calibrate(cal, 0.2, parts=parts)
    both = ShiftAlarm.calibrate(cal, 0.2, parts=(*parts, "energy_fast", "transition_fast"))

    def shifted():
        x = rng.normal(0, 1, 100)
        x[50:75] -= 3.0
        return x[:75], x[:75] + rng.normal(0, 0.1, 75)

    def caught(alarm, eps) -> int:
        n = 0
        for e, t in eps:
            alarm.reset()
            n += any(alarm.update(a, b) for a, b in zip(e, t, strict=True))
        return n

    shifts = [shifted() for _ in range(50)]
    assert caught(slow, shifts) <= 25 and caught(both, shifts) == 50
    steps = sum(len(e) for e in fresh["energy"])
    fresh_pairs = list(zip(fresh["energy"], fresh["transition"], strict=True))
    assert 1000 * caught(both, fresh_pairs) / steps <= 0.2 * 1.5

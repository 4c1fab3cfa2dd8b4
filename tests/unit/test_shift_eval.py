"""Replaying a calibrated alarm on recorded steps: the benchmarks' alarm outcomes."""

from types import SimpleNamespace

import numpy as np

from uaq_monitor.evaluation.shift_eval import (
    alarm_outcome,
    alarm_trace,
    columns_auroc,
    false_alarm_check,
    first_alarm,
    matched_columns_auroc,
)
from uaq_monitor.runtime.alarm import CusumAlarm, ShiftAlarm


def record(energy, transition=None):
    return SimpleNamespace(energy=energy, transition_score=transition, observer_score=None,
                           whiteness=None, change=None)  # fmt: skip


def test_the_replay_fires_where_the_statistic_crosses_one_and_keeps_missing_scores_out():
    settings = ShiftAlarm(CusumAlarm(0.0, 1.0, h=3.0), CusumAlarm(0.0, 1.0, h=2.0)).to_dict()
    # energy steps of z = 1.5 (its sum +1 a step past k = 0.5, to 3 = its h: not over it);
    # the transition is missing until step 3 (its sum stays 0), then runs low by z = 3
    # (+2.5: over its h = 2 at once)
    recs = [record(-1.5)] * 3 + [record(-0.5, -3.0)] + [record(0.0, 0.0)] * 2
    trace = alarm_trace(settings, SimpleNamespace(records=recs))
    stat = trace.statistic
    np.testing.assert_allclose(stat[:4], [1 / 3, 2 / 3, 1.0, 2.5 / 2.0])
    assert len(stat) == len(recs) and trace.parts == ("energy", "transition")
    np.testing.assert_allclose(trace.ratios[:4, 1], [0.0, 0.0, 0.0, 2.5 / 2.0])  # missing: 0
    assert first_alarm(settings, recs) == 3 == trace.first == int(np.argmax(stat > 1.0))
    assert first_alarm(settings, recs[:3]) is None  # at h, not over it
    assert alarm_trace(settings, SimpleNamespace(records=recs[:3])).first is None
    # the outcome from the replayed first alarms equals the one that replays them itself
    eps, onsets = [SimpleNamespace(records=recs), SimpleNamespace(records=recs[:3])], [2, 0]
    outcome = alarm_outcome(settings, eps, onsets)
    assert outcome == alarm_outcome(settings, eps, onsets, [3, None])
    assert outcome == {"detected": 1, "early": 0, "n": 2, "median_delay": 1.0}


def test_columns_auroc_counts_the_steps_from_each_onset_as_positives():
    nominal_then_low = [np.r_[np.zeros(5), -np.ones(5)], np.r_[np.zeros(3), -np.ones(2)]]
    both, oriented = columns_auroc(nominal_then_low, [5, 3])
    assert both == 1.0 and oriented == 1.0
    flipped = columns_auroc([-c for c in nominal_then_low], [5, 3])
    assert flipped[0] == 1.0 and flipped[1] == 0.0
    assert columns_auroc([np.zeros(4)], [0]) is None  # one class only


def test_the_matched_auroc_reads_no_shift_where_the_nominal_level_moves_along_an_episode():
    # a score whose nominal level falls as an episode goes on (a world's descent, then its
    # landing): steps before an onset score 0, later ones -1 in every episode, shifted or not
    rng = np.random.default_rng(0)
    onsets = [int(t) for t in rng.integers(3, 6, 20)]
    phase = [np.where(np.arange(12) < 4, 0.0, -1.0) + 0.01 * rng.standard_normal(12)
             for _ in onsets]  # fmt: skip
    nominal = [np.where(np.arange(12) < 4, 0.0, -1.0) + 0.01 * rng.standard_normal(12)
               for _ in onsets]  # fmt: skip
    # against the episodes' own early steps, a world with no shift reads as one...
    assert columns_auroc(nominal, onsets)[1] > 0.8
    # ...against the nominal steps of the same phase it reads as none
    assert abs(matched_columns_auroc(phase, onsets, nominal, onsets)[1] - 0.5) < 0.1
    # and a real shift on top of the phase still reads as one
    shifted = [c - 0.5 * (np.arange(12) >= t) for c, t in zip(phase, onsets, strict=True)]
    assert matched_columns_auroc(shifted, onsets, nominal, onsets)[1] > 0.95
    assert matched_columns_auroc(shifted, onsets, nominal, [12] * len(onsets)) is None


def test_false_alarm_check_counts_an_episode_once_from_its_records_or_a_replayed_alarm():
    from uaq_monitor.envs.rollouts import GuardedEpisode

    settings = ShiftAlarm(CusumAlarm(0.0, 1.0, h=2.0)).to_dict()

    def episode(energies, alarm_at=None):
        recs = [SimpleNamespace(**vars(record(e)), alarm=t == alarm_at)
                for t, e in enumerate(energies)]  # fmt: skip
        return GuardedEpisode(recs, 0.0)

    # one episode runs low for long (over h = 2 at step 1, latched: counted once), one stays
    # nominal; the records say the stream that played them alarmed in the second one only
    played = [episode([-3.0] * 50), episode([0.0] * 150, alarm_at=7)]
    replayed = false_alarm_check(played, 0.1, [0, 1], settings)
    recorded = false_alarm_check(played, 0.1, [0, 1])
    assert replayed["alarmed"] == recorded["alarmed"] == 1 and replayed["steps"] == 200
    assert replayed["per_1000"] == 5.0
    low, high = replayed["interval_per_1000"]
    assert 0.0 < low < 5.0 < high  # one of two episodes, 100 steps each on average
    assert false_alarm_check(played[1:], 0.1, [1, 1], settings)["alarmed"] == 0
    assert false_alarm_check(played[:1], 0.1, [0, 0])["alarmed"] == 0


def test_false_alarm_check_counts_the_alarms_among_the_lowest_return_episodes_apart():
    from uaq_monitor.envs.rollouts import GuardedEpisode

    def episode(ret, alarmed):
        recs = [SimpleNamespace(**vars(record(0.0)), alarm=alarmed and t == 3) for t in range(10)]
        return GuardedEpisode(recs, float(ret))

    # 20 episodes: the two with the lowest return (10%) alarmed, and one other
    played = [episode(-100.0 - i, True) for i in range(2)] + [
        episode(200.0 + i, i == 5) for i in range(18)
    ]
    check = false_alarm_check(played, 0.1, [0, 19])
    assert check["alarmed"] == 3
    assert check["low_return"] == {"share": 0.1, "episodes": 2, "alarmed": 2}
    assert false_alarm_check(played[2:3], 0.1, [2, 2])["low_return"]["episodes"] == 1

import pytest

from uaq_monitor.runtime.alarm import WindowAlarm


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

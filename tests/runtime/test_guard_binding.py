"""The single-observation fast path (an IOBinding per thread) decides exactly as the plain
session call does, from any number of threads at once."""

import threading

import numpy as np

from uaq_monitor import Guard
from uaq_monitor.runtime.guard import OneBinding


def test_one_binding_matches_the_session_and_keeps_threads_apart():
    guard = Guard.load("cartpole-energy-dqn", fallback_action=0)
    rng = np.random.default_rng(0)
    obs = (rng.normal(size=(64, 4)) * rng.choice([0.01, 0.5], (64, 1))).astype(np.float32)
    action, energy = guard.artifact.session.run(["action", "energy"], {"obs": obs})
    got: dict[int, list] = {}

    def decide(worker: int) -> None:
        got[worker] = [guard.decide(x) for x in obs]

    threads = [threading.Thread(target=decide, args=(w,)) for w in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    for decisions in got.values():
        assert [d.requested_action for d in decisions] == action.tolist()
        np.testing.assert_array_equal([d.energy for d in decisions], energy)


def test_outputs_that_are_not_one_number_each_fall_back_to_the_session():
    guard = Guard.load("cartpole-energy-dqn", fallback_action=0)
    assert OneBinding.for_session(guard.artifact.session, ["action", "q_values"], (4,)) is False
    assert isinstance(
        OneBinding.for_session(guard.artifact.session, ["action", "energy"], (4,)), OneBinding
    )

"""The single-observation fast path (an IOBinding per thread) decides exactly as the plain
session call does, from any number of threads at once."""

import functools
import pickle
import threading

import numpy as np

from uaq_monitor import Guard
from uaq_monitor.runtime.guard import OneBinding


def in_threads(fn, n: int) -> None:
    """``fn(worker)`` for workers 0..n-1, each in its own thread, all at once."""
    threads = [threading.Thread(target=fn, args=(w,)) for w in range(n)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()


def test_one_binding_matches_the_session_and_keeps_threads_apart():
    guard = Guard.load("cartpole-energy-dqn", fallback_action=0)
    rng = np.random.default_rng(0)
    obs = (rng.normal(size=(64, 4)) * rng.choice([0.01, 0.5], (64, 1))).astype(np.float32)
    action, energy = guard.artifact.session.run(["action", "energy"], {"obs": obs})
    got: dict[int, list] = {}

    def decide(worker: int) -> None:
        got[worker] = [guard.decide(x) for x in obs]

    in_threads(decide, 4)
    for decisions in got.values():
        assert [d.requested_action for d in decisions] == action.tolist()
        np.testing.assert_array_equal([d.energy for d in decisions], energy)


def test_outputs_that_are_not_one_number_each_fall_back_to_the_session():
    guard = Guard.load("cartpole-energy-dqn", fallback_action=0)
    assert OneBinding.for_session(guard.artifact.session, ["action", "q_values"], (4,)) is False
    assert isinstance(
        OneBinding.for_session(guard.artifact.session, ["action", "energy"], (4,)), OneBinding
    )


def test_the_direct_and_the_public_binding_calls_give_the_same_outputs():
    guard = Guard.load("cartpole-energy-dqn", fallback_action=0)
    session = guard.artifact.session
    obs = np.random.default_rng(1).normal(0, 0.3, (32, 4)).astype(np.float32)
    direct = OneBinding(session, ["action", "energy"], (4,))
    public = OneBinding(session, ["action", "energy"], (4,))
    public._go = functools.partial(session.run_with_iobinding, public.binding)
    assert direct._go.func is not session.run_with_iobinding  # the direct call was taken
    assert [direct.run(x) for x in obs] == [public.run(x) for x in obs]


def test_a_session_without_the_inner_objects_gets_the_public_call():
    guard = Guard.load("cartpole-energy-dqn", fallback_action=0)
    session = guard.artifact.session

    class Wrapped:  # what a future onnxruntime without ``_sess`` would look like
        def __init__(self, inner):
            self.inner = inner

        def __getattr__(self, name):
            if name == "_sess":
                raise AttributeError(name)
            return getattr(self.inner, name)

    one = OneBinding(Wrapped(session), ["action", "energy"], (4,))
    assert one._go.func == session.run_with_iobinding
    x = np.array([0.01, 0.02, -0.01, 0.0], np.float32)
    action, energy = session.run(["action", "energy"], {"obs": x[None]})
    assert one.run(x) == (action.item(0), energy.item(0))


def test_counts_from_many_threads_add_up_exactly_and_survive_a_pickle():
    guard = Guard.load("cartpole-energy-dqn", fallback_action=0)
    obs = np.random.default_rng(2).normal(0, 0.3, (200, 4)).astype(np.float32)
    expected = {r: 0 for r in guard.counts}
    for d in (guard.decide(x) for x in obs):
        expected[d.reason] += 1
    batch = guard.decide_batch(obs)
    for r in batch.reason.tolist():
        expected[r] += 1

    def decide(worker: int) -> None:
        for x in obs:
            guard.decide(x)
        guard.decide_batch(obs)

    in_threads(decide, 4)
    assert guard.counts == {r: 5 * n for r, n in expected.items()}
    again = pickle.loads(pickle.dumps(guard))
    assert again.counts == guard.counts
    again.decide(obs[0])
    assert sum(again.counts.values()) == sum(guard.counts.values()) + 1


def test_the_lanes_of_ended_threads_are_folded_and_their_counts_kept():
    guard = Guard.load("cartpole-energy-dqn", fallback_action=0)
    x = np.array([0.01, 0.02, -0.01, 0.0], np.float32)
    for _ in range(20):  # a thread per task, as some programs do
        in_threads(lambda w: guard.decide(x), 1)
    assert sum(guard.counts.values()) == 20
    assert len(guard._lanes) <= 3  # folded: not one lane per thread that ever ran

"""The transition monitor for frames: the inverse-dynamics model learns which action a frame
pair shows, its ONNX export scores as the torch model does, and a transition whose frames
show another action than the one executed scores low (sticky actions)."""

import numpy as np
import pytest
import torch

from uaq_monitor.errors import ConfigError
from uaq_monitor.runtime.transition import TransitionMonitor
from uaq_monitor.train.inverse import export_inverse, fit_inverse, frame_shape, last_frames

SIDE, STACK, N_ACTIONS = 40, 4, 3
#: how far each action moves the block: stay, left, right
MOVES = (0, -4, 4)


def _frame(x: int, y: int) -> np.ndarray:
    f = np.zeros((SIDE, SIDE), np.uint8)
    f[y : y + 5, x : x + 5] = 200
    return f


def block_world(rng, n: int, sticky: float = 0.0):
    """n transitions of a block moved by the actions (frame stacks of STACK): ``(obs [n, 4,
    40, 40], asked [n], next_obs)``. With ``sticky``, that share of the steps executes the
    previous action instead of the one asked (the frames show it; ``asked`` does not)."""
    x, y, prev = SIDE // 2, int(rng.integers(5, SIDE - 10)), 0
    stack = [_frame(x, y)] * STACK
    obs, asked, nxt = [], [], []
    for _ in range(n):
        a = int(rng.integers(N_ACTIONS))
        done = prev if rng.random() < sticky else a
        x = int(np.clip(x + MOVES[done], 0, SIDE - 5))
        if x in (0, SIDE - 5):  # a wall: start again in the middle, on another row
            x, y = SIDE // 2, int(rng.integers(5, SIDE - 10))
        new = stack[1:] + [_frame(x, y)]
        obs.append(np.stack(stack))
        nxt.append(np.stack(new))
        asked.append(a)
        stack, prev = new, done
    return np.array(obs), np.array(asked, np.int64), np.array(nxt)


@pytest.fixture(scope="module")
def fitted(tmp_path_factory):
    rng = np.random.default_rng(0)
    obs, a, nxt = block_world(rng, 3000)
    keep = [np.array([last_frames(o) for o in v]) for v in (obs, nxt)]
    model, record = fit_inverse(keep[0], a, keep[1], obs.shape[1:], N_ACTIONS, seed=0)
    path = tmp_path_factory.mktemp("inverse") / "inverse.onnx"
    meta = export_inverse(model, path, env_id="blocks", fit=record)
    return model, record, meta, TransitionMonitor.load(path)


def test_it_learns_which_action_the_frames_show(fitted):
    _, record, meta, monitor = fitted
    assert record["kind"] == meta["kind"] == "inverse" and meta["obs_shape"] == [4, SIDE, SIDE]
    assert record["n_heldout"] == 300
    # a uniform guess is log(1/3) = -1.10; the block's move tells the action
    assert record["heldout_accuracy"] > 0.9 and record["heldout_loglik"] > -0.3
    assert monitor.obs_dim == STACK * SIDE * SIDE and monitor.observer_gain is None
    assert not monitor.has_innovation and monitor.change_scale is None


def test_the_onnx_graph_scores_as_the_model_does(fitted):
    model, _, _, monitor = fitted
    obs, a, nxt = block_world(np.random.default_rng(1), 64)
    flat = [v.reshape(len(v), -1).astype(np.float32) for v in (obs, nxt)]
    got = monitor.score_batch(flat[0], a, flat[1])
    with torch.no_grad():
        want = model(torch.from_numpy(flat[0]), torch.from_numpy(a), torch.from_numpy(flat[1]))
    np.testing.assert_allclose(got, want.numpy(), atol=1e-4)
    assert monitor.score(obs[0], int(a[0]), nxt[0]) == pytest.approx(got[0], abs=1e-5)
    with pytest.raises(Exception, match="expected obs"):
        monitor.score_batch(flat[0][:, :100], a, flat[1][:, :100])


def test_sticky_actions_score_low(fitted):
    _, _, _, monitor = fitted

    def mean_score(sticky: float) -> float:
        obs, a, nxt = block_world(np.random.default_rng(2), 600, sticky)
        flat = [v.reshape(len(v), -1).astype(np.float32) for v in (obs, nxt)]
        return float(monitor.score_batch(flat[0], a, flat[1]).mean())

    nominal, sticky = mean_score(0.0), mean_score(0.25)
    # a quarter of the steps show the previous action: two thirds of those another one
    assert nominal > -0.3 and sticky < nominal - 0.5


@pytest.mark.parametrize("shape", [(84, 84), (1, 84, 84), (4, 20, 20), (84, 84, 4, 1)])
def test_observations_it_cannot_read_are_refused_in_one_line(shape):
    with pytest.raises(ConfigError, match="needs stacked frames") as exc:
        frame_shape(shape)
    assert "\n" not in str(exc.value)
    assert frame_shape((4, 84, 84)) == (4, 84, 84)

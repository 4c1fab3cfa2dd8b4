"""The transition monitor's model for frame observations: an inverse-dynamics classifier.

A one-step dynamics model of pixels is out of reach at calibrate time, and the energy and the
frames' change score barely see a game whose controls changed (ALE's sticky actions repeat
the previous action a quarter of the time: energy AUROC 0.59, change 0.49,
``docs/results/atari-shifts-Pong.md``). What the frames do tell is which action was
executed: the model learns ``p(action | s_t, s_t+1)`` from the agent's own play, and a
transition's score is ``log p(executed action | frames)``, higher = nominal: low where the
frames show another action than the one the stream executed (a repeated action, a paddle
that moves otherwise). On Pong's sticky actions it reads AUROC 0.70 a step and 0.99 over
100-step windows (``benchmarks/atari_inverse.py``, ``docs/results/atari-inverse-Pong.md``):
what a CUSUM adds up.

The input is the last two frames of ``s_t`` and of ``s_t+1`` (channels first, the stack on
the first axis) and their two differences, 6 channels; a Nature-like CNN (16 8x8/4, 32 4x4/2,
32 3x3/1, 128) with a softmax over the actions; cross-entropy on transitions of the agent
playing with half of its actions drawn uniformly (every action seen in the agent's own
states: :data:`~uaq_monitor.evaluation.calibrate.FRAME_FIT_TRANSITIONS`), Adam :data:`LR`,
:data:`EPOCHS` epochs.

Exported as the dynamics model's graph, read at run time by
:class:`uaq_monitor.runtime.transition.TransitionMonitor` (onnxruntime only): inputs ``obs``
[B, d] float32 (the frame stack flattened, grey levels 0..255), ``action`` [B] int64,
``next_obs`` [B, d]; output ``transition_score`` [B]; metadata ``kind`` "inverse" and the
``obs_shape``. It has no observer, innovations or change scale: a frame stream's change
score stays the model-free one (:func:`~uaq_monitor.runtime.transition.frame_change`).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from uaq_monitor.errors import ConfigError
from uaq_monitor.runtime.transition import SCORE_OUTPUT
from uaq_monitor.train.dynamics import export_graph

#: Adam's learning rate, the epochs and the batch: at 1e-3 or without the difference
#: channels the classifier learned nothing in 3 epochs on Pong (the probe's runs).
LR = 3e-4
EPOCHS = 8
BATCH = 128
#: The last share of the transitions (the last episodes) kept out of the fit: the held-out
#: log-likelihood and accuracy the record reports.
HELDOUT = 0.1
#: The frames the model reads of each stack: the last two.
FRAMES = 2
#: The CNN's receptive field needs at least this many pixels a side.
MIN_SIDE = 36


def frame_shape(obs_shape) -> tuple[int, int, int]:
    """``obs_shape`` as ``(k, H, W)``, refused unless it is a stack of at least
    :data:`FRAMES` frames of at least :data:`MIN_SIDE` pixels a side, channels first."""
    shape = tuple(int(n) for n in obs_shape)
    if len(shape) != 3 or shape[0] < FRAMES or min(shape[1:]) < MIN_SIDE:
        raise ConfigError(
            f"the inverse-dynamics model needs stacked frames [k >= {FRAMES}, H >= {MIN_SIDE}, "
            f"W >= {MIN_SIDE}] (the stack first); got {list(shape)}"
        )
    return shape  # type: ignore[return-value]


def last_frames(obs: np.ndarray) -> np.ndarray:
    """The frames of one observation the model reads, copied (what a fit's rollout keeps
    of each observation: a tenth of Pong's stack, not the whole)."""
    return np.array(np.asarray(obs)[-FRAMES:])


class InverseDynamics(nn.Module):
    """``forward(obs [B, d], action [B], next_obs [B, d]) -> log p(action | frames)`` [B]
    (the stacks flattened, grey levels 0..255); :meth:`logits` of the kept frames."""

    KIND = "inverse"

    def __init__(self, obs_shape, n_actions: int) -> None:
        super().__init__()
        self.obs_shape = frame_shape(obs_shape)
        self.n_actions = int(n_actions)
        _, h, w = self.obs_shape
        conv = nn.Sequential(
            nn.Conv2d(3 * FRAMES, 16, 8, 4), nn.ReLU(), nn.Conv2d(16, 32, 4, 2), nn.ReLU(),
            nn.Conv2d(32, 32, 3, 1), nn.ReLU(), nn.Flatten(),
        )  # fmt: skip
        with torch.no_grad():
            flat = conv(torch.zeros(1, 3 * FRAMES, h, w)).shape[1]
        self.net = nn.Sequential(conv, nn.Linear(flat, 128), nn.ReLU(), nn.Linear(128, n_actions))

    @property
    def obs_dim(self) -> int:
        return int(np.prod(self.obs_shape))

    def logits(self, frames: torch.Tensor, next_frames: torch.Tensor) -> torch.Tensor:
        """The action logits [n, A] from the kept frames of ``s_t`` and ``s_t+1`` ([n, 2,
        H, W] each, 0..255, any dtype)."""
        x = torch.cat([frames, next_frames], 1).float() / 255.0
        return self.net(torch.cat([x, x[:, FRAMES:] - x[:, :FRAMES]], 1))

    def forward(self, obs, action, next_obs):
        k, h, w = self.obs_shape
        s = obs.reshape(-1, k, h, w)[:, k - FRAMES :]
        t = next_obs.reshape(-1, k, h, w)[:, k - FRAMES :]
        logp = torch.log_softmax(self.logits(s, t), 1)
        return logp.gather(1, action.reshape(-1, 1)).reshape(-1)


def _loglik(model: InverseDynamics, s, a, t) -> tuple[float, float]:
    """Mean log p(action) and accuracy of ``model`` on transitions (numpy arrays)."""
    total, hits = 0.0, 0
    with torch.no_grad():
        for idx in torch.arange(len(a)).split(1024):
            out = torch.log_softmax(model.logits(torch.from_numpy(s[idx]),
                                                 torch.from_numpy(t[idx])), 1)  # fmt: skip
            y = torch.from_numpy(a[idx])
            total += float(out.gather(1, y[:, None]).sum())
            hits += int((out.argmax(1) == y).sum())
    return total / len(a), hits / len(a)


def fit_inverse(
    frames: np.ndarray, actions: np.ndarray, next_frames: np.ndarray, obs_shape, n_actions: int,
    *, seed: int = 0, epochs: int = EPOCHS,
) -> tuple[InverseDynamics, dict[str, Any]]:  # fmt: skip
    """Fit the classifier on transitions in the order they were played: ``frames`` and
    ``next_frames`` the kept frames of each observation and of the next ([n, 2, H, W],
    :func:`last_frames`), ``actions`` [n] the actions executed; the last :data:`HELDOUT` of
    them held out. Returns the model and a record of the fit (held-out log-likelihood per
    transition against a uniform guess's, accuracy)."""
    s, t = np.asarray(frames), np.asarray(next_frames)
    a = np.asarray(actions, np.int64).reshape(-1)
    k, h, w = frame_shape(obs_shape)
    if s.shape[1:] != (FRAMES, h, w) or t.shape != s.shape or len(a) != len(s):
        raise ConfigError(f"transitions must be frames [n, {FRAMES}, {h}, {w}], actions [n], "
                          f"next frames alike; got {list(s.shape)}, {list(a.shape)}, "
                          f"{list(t.shape)}")  # fmt: skip
    if len(a) < 100:
        raise ConfigError(f"the inverse-dynamics model needs at least 100 transitions, got "
                          f"{len(a)}")  # fmt: skip
    if a.min() < 0 or a.max() >= n_actions:
        raise ConfigError(f"actions must be in 0..{n_actions - 1}")
    if epochs < 1:
        raise ConfigError(f"epochs must be at least 1, got {epochs}")
    n_fit = len(a) - max(1, int(HELDOUT * len(a)))
    torch.manual_seed(seed)
    model = InverseDynamics((k, h, w), n_actions)
    opt = torch.optim.Adam(model.parameters(), LR)
    xs, xt, y = torch.from_numpy(s[:n_fit]), torch.from_numpy(t[:n_fit]), torch.from_numpy(a)
    for _ in range(epochs):
        for idx in torch.randperm(n_fit).split(BATCH):
            loss = nn.functional.cross_entropy(model.logits(xs[idx], xt[idx]), y[idx])
            opt.zero_grad()
            loss.backward()
            opt.step()
    model.eval()
    fit_lik, fit_acc = _loglik(model, s[:n_fit], a[:n_fit], t[:n_fit])
    held_lik, held_acc = _loglik(model, s[n_fit:], a[n_fit:], t[n_fit:])
    record = {"kind": InverseDynamics.KIND, "n_transitions": int(len(a)),
              "n_heldout": int(len(a) - n_fit), "epochs": int(epochs), "lr": LR,
              "batch": BATCH, "seed": seed, "frames": FRAMES,
              "heldout_loglik": round(held_lik, 4), "heldout_accuracy": round(held_acc, 4),
              "fit_loglik": round(fit_lik, 4), "fit_accuracy": round(fit_acc, 4),
              "uniform_loglik": round(-math.log(n_actions), 4)}  # fmt: skip
    return model, record


def fit_text(record: dict[str, Any]) -> str:
    """The fit in words: ``"inverse dynamics (held-out log p -1.05 a transition against a
    uniform guess's -1.79, accuracy 0.47)"``."""
    return (f"inverse dynamics (held-out log p {record['heldout_loglik']:.2f} a transition "
            f"against a uniform guess's {record['uniform_loglik']:.2f}, accuracy "
            f"{record['heldout_accuracy']:.2f})")  # fmt: skip


def export_inverse(model: InverseDynamics, out: str | Path, *, env_id: str | None,
                   fit: dict[str, Any]) -> dict[str, Any]:  # fmt: skip
    """Write ``model`` as the transition monitor's ONNX graph with its metadata; returns the
    metadata."""
    meta = {"kind": model.KIND, "env_id": env_id, "obs_shape": list(model.obs_shape),
            "n_actions": model.n_actions, "fit": fit}  # fmt: skip
    return export_graph(model, out, model.obs_dim, [SCORE_OUTPUT], meta)

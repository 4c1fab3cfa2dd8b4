"""The Q-kinds as heads: how a network's output becomes Q-values, TD targets and a TD loss.

One small object per kind replaces ``if q_kind`` branches across the trainer (d3rlpy's way:
the Q-function kind is an option of one DQN). Output layouts (B batch, A actions, N quantiles,
K ensemble members):

* :class:`ExpectedValueHead` (DQN): ``[B, A]``;
* :class:`QuantileHead` (QR-DQN): ``[B, N, A]``, Q = mean over N;
* :class:`EnsembleHead` (Bootstrapped DQN with priors): ``[B, K, A]``, Q = mean over K, and
  each member bootstraps from its own target.
"""

from __future__ import annotations

import torch

from uaq_monitor.train.losses import dqn_td_loss, masked_ensemble_td_loss, quantile_huber_loss
from uaq_monitor.train.replay import ReplayBatch


def _td_target(b: ReplayBatch, gamma: float, next_value: torch.Tensor) -> torch.Tensor:
    """``r + gamma * (1 - terminated) * next_value``; next_value [B] or [B, M] -> same shape."""
    not_done = 1.0 - b.terminated  # [B]
    if next_value.dim() == 1:
        return b.rewards + not_done * gamma * next_value
    return b.rewards.unsqueeze(1) + (not_done * gamma).unsqueeze(1) * next_value


def _chosen(out: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
    """out [B, M, A], actions [B] -> out[b, :, actions[b]], [B, M]."""
    idx = actions.view(-1, 1, 1).expand(-1, out.shape[1], 1)
    return out.gather(2, idx).squeeze(2)


class ExpectedValueHead:
    """DQN: the network outputs Q(s, .) [B, A]."""

    kind = "dqn"

    def __init__(self, td_loss: str = "huber") -> None:
        self.td_loss_kind = td_loss

    def q_values(self, out: torch.Tensor) -> torch.Tensor:
        return out  # [B, A]

    def next_actions(self, online_out: torch.Tensor) -> torch.Tensor:
        """The greedy next action [B] (double DQN: from the online network's output)."""
        return self.q_values(online_out).argmax(dim=1)

    def targets(self, next_out, b: ReplayBatch, gamma: float, next_a=None) -> torch.Tensor:
        """``r + gamma * Q_target(s', a*)`` [B]; a* = ``next_a`` or the target's argmax."""
        if next_a is None:
            next_a = next_out.argmax(dim=1)
        next_q = next_out.gather(1, next_a.unsqueeze(1)).squeeze(1)  # [B]
        return _td_target(b, gamma, next_q)

    def td_loss(self, out: torch.Tensor, b: ReplayBatch, target: torch.Tensor) -> torch.Tensor:
        q_sa = out.gather(1, b.actions.unsqueeze(1)).squeeze(1)  # [B]
        return dqn_td_loss(q_sa, target, self.td_loss_kind)


class QuantileHead:
    """QR-DQN: the network outputs quantiles Z(s, .) [B, N, A]; Q = mean over N."""

    kind = "qrdqn"

    def q_values(self, out: torch.Tensor) -> torch.Tensor:
        return out.mean(dim=1)  # [B, A]

    def next_actions(self, online_out: torch.Tensor) -> torch.Tensor:
        return self.q_values(online_out).argmax(dim=1)  # [B]

    def targets(self, next_out, b: ReplayBatch, gamma: float, next_a=None) -> torch.Tensor:
        """Target quantiles ``r + gamma * Z_target(s', a*)`` [B, N]."""
        if next_a is None:
            next_a = next_out.mean(dim=1).argmax(dim=1)
        return _td_target(b, gamma, _chosen(next_out, next_a))  # [B, N]

    def td_loss(self, out: torch.Tensor, b: ReplayBatch, target: torch.Tensor) -> torch.Tensor:
        return quantile_huber_loss(_chosen(out, b.actions), target)  # [B, N] vs [B, N]


class EnsembleHead:
    """Bootstrapped DQN: per-member Q-values [B, K, A]; Q = mean over K. Each member
    bootstraps from its own target network member and trains on its bootstrap mask."""

    kind = "ensemble"

    def __init__(self, td_loss: str = "huber") -> None:
        self.td_loss_kind = td_loss

    def q_values(self, out: torch.Tensor) -> torch.Tensor:
        return out.mean(dim=1)  # [B, A]

    def next_actions(self, online_out: torch.Tensor) -> torch.Tensor:
        """Each member's own greedy next action, [B, K]."""
        return online_out.argmax(dim=2)

    def targets(self, next_out, b: ReplayBatch, gamma: float, next_a=None) -> torch.Tensor:
        """Per-member targets [B, K]."""
        if next_a is None:
            next_q = next_out.max(dim=2).values  # [B, K]
        else:
            next_q = next_out.gather(2, next_a.unsqueeze(2)).squeeze(2)  # [B, K]
        return _td_target(b, gamma, next_q)

    def td_loss(self, out: torch.Tensor, b: ReplayBatch, target: torch.Tensor) -> torch.Tensor:
        return masked_ensemble_td_loss(_chosen(out, b.actions), target, b.masks, self.td_loss_kind)


HEADS = {"dqn": ExpectedValueHead, "qrdqn": QuantileHead, "ensemble": EnsembleHead}


def make_head(q_kind: str, td_loss: str = "huber"):
    """The head of a Q-kind ('dqn', 'qrdqn', 'ensemble')."""
    if q_kind == "qrdqn":
        return QuantileHead()
    return HEADS[q_kind](td_loss)

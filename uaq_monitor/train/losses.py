"""Losses of the trainer. Every function checks tensor ranks first and comments its shapes.

The paper's objective (eq. 7):

    L = E_{(s,a,r,s') ~ H}[TD(s,a,r,s')^2]
        + lambda * E_{s~ ~ U}[ max(logsumexp_a Q(s~, a) - E_out, 0)^2 ]

``energy`` is the negative free energy ``E_neg(s) = logsumexp_a Q(s, a)``: higher = more
in-distribution. ``energy_regularizer`` is the second term without lambda.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F


def _check_rank(name: str, t: torch.Tensor, rank: int) -> None:
    if t.dim() != rank:
        raise ValueError(f"{name} must have rank {rank}, got shape {tuple(t.shape)}")


def energy(q_values: torch.Tensor) -> torch.Tensor:
    """Negative free energy ``logsumexp_a Q(s, a)``: [B, A] -> [B]. Higher = in-distribution."""
    _check_rank("q_values", q_values, 2)
    return torch.logsumexp(q_values, dim=1)


def energy_regularizer(q_ood: torch.Tensor, e_out: float) -> torch.Tensor:
    """Eq. 7's regulariser (without lambda): ``mean_s~ max(E_neg(s~) - E_out, 0)^2``.

    Args:
        q_ood: Q-values of the OOD training states, [B_ood, A] (QR-DQN: mean over quantiles).
        e_out: the energy margin E_out.

    Its gradient w.r.t. ``Q(s~, a)`` is ``2 * max(E_neg - E_out, 0) * softmax(Q(s~))_a / B_ood``
    (eq. 10 with P{s~ in U} = 1 / B_ood): zero once every OOD energy is at or below E_out.
    """
    e = energy(q_ood)  # [B_ood]
    excess = torch.relu(e - e_out if e_out != 0.0 else e)  # x - 0 is exact: skip the op
    return (excess * excess).mean()


def unknown_aware_loss(
    td: torch.Tensor, q_ood: torch.Tensor | None, reg_weight: float, e_out: float
) -> tuple[torch.Tensor, torch.Tensor | None]:
    """Eq. 7, the whole objective of one gradient step:

        L = TD  +  lambda * mean_s~ max(logsumexp_a Q(s~, a) - E_out, 0)^2

    Args:
        td: the head's TD loss on the replay batch (scalar; eq. 6, or its Huber / quantile
            Huber form).
        q_ood: Q-values of the batch's OOD training states [B_ood, A]; None without the
            regulariser (vanilla DQN / QR-DQN, the ensemble).
        reg_weight: lambda. e_out: the energy margin E_out.

    Returns ``(L, regulariser)``; the regulariser (without lambda) is None without OOD states.
    """
    _check_rank("td", td, 0)
    if q_ood is None:
        return td, None
    reg = energy_regularizer(q_ood, e_out)
    return td + reg_weight * reg, reg


def dqn_td_loss(q_sa: torch.Tensor, target: torch.Tensor, kind: str = "huber") -> torch.Tensor:
    """TD loss of the expected-value head. q_sa [B], target [B] (no grad) -> scalar.

    'huber' is SB3's ``smooth_l1_loss`` (the paper's training code); 'squared' is eq. 6.
    """
    _check_rank("q_sa", q_sa, 1)
    _check_rank("target", target, 1)
    if kind == "huber":
        return F.smooth_l1_loss(q_sa, target)
    if kind == "squared":
        return F.mse_loss(q_sa, target)
    raise ValueError(f"td loss must be 'huber' or 'squared', got {kind!r}")


def quantile_huber_loss(
    current: torch.Tensor, target: torch.Tensor, kappa: float = 1.0
) -> torch.Tensor:
    """Quantile Huber loss of QR-DQN (Dabney et al., 2018, eq. 10), summed over quantiles.

    Args:
        current: predicted quantiles of Q(s, a), [B, N], at fractions tau_i = (i + 0.5) / N.
        target: target quantiles r + gamma * Z(s', a*), [B, N'] (no grad).
        kappa: Huber threshold.

    Returns the scalar ``mean_b sum_i mean_j rho^kappa_{tau_i}(target_j - current_i)``.
    """
    _check_rank("current", current, 2)
    _check_rank("target", target, 2)
    if current.shape[0] != target.shape[0]:
        raise ValueError(
            f"batch sizes differ: current {tuple(current.shape)}, target {tuple(target.shape)}"
        )
    n = current.shape[1]
    tau = (torch.arange(n, dtype=current.dtype, device=current.device) + 0.5) / n  # [N]
    delta = target.unsqueeze(1) - current.unsqueeze(2)  # [B, N, N'], delta[b,i,j] = t_j - c_i
    abs_delta = delta.abs()
    huber = torch.where(
        abs_delta <= kappa, 0.5 * delta.pow(2), kappa * (abs_delta - 0.5 * kappa)
    )  # [B, N, N']
    weight = (tau.view(1, -1, 1) - (delta.detach() < 0).to(current.dtype)).abs()  # [B, N, N']
    return (weight * huber / kappa).mean(dim=2).sum(dim=1).mean()


def masked_ensemble_td_loss(
    q_sa: torch.Tensor, target: torch.Tensor, mask: torch.Tensor, kind: str = "huber"
) -> torch.Tensor:
    """Bootstrapped TD loss: mean over members of each member's masked mean TD loss.

    q_sa [B, K], target [B, K] (no grad), mask [B, K] float in {0, 1} -> scalar.
    """
    for name, t in (("q_sa", q_sa), ("target", target), ("mask", mask)):
        _check_rank(name, t, 2)
    if kind == "huber":
        per = F.smooth_l1_loss(q_sa, target, reduction="none")  # [B, K]
    elif kind == "squared":
        per = (q_sa - target).pow(2)
    else:
        raise ValueError(f"td loss must be 'huber' or 'squared', got {kind!r}")
    used = mask.sum(dim=0).clamp_min(1.0)  # [K]
    return ((per * mask).sum(dim=0) / used).mean()

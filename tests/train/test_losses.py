import math

import pytest
import torch

from uaq_monitor.train.losses import (
    dqn_td_loss,
    energy,
    energy_regularizer,
    masked_ensemble_td_loss,
    quantile_huber_loss,
)


def test_energy_is_logsumexp_over_actions():
    q = torch.tensor([[0.0, 0.0], [1.0, 2.0]])
    assert torch.allclose(energy(q), torch.tensor([math.log(2.0), math.log(math.e + math.e**2)]))
    with pytest.raises(ValueError, match="rank 2"):
        energy(torch.zeros(3))


def test_regularizer_equals_eq7_by_hand():
    q = torch.tensor([[0.0, 0.0], [1.0, 2.0], [-5.0, -6.0]])
    e = [math.log(2.0), math.log(math.e + math.e**2), math.log(math.exp(-5) + math.exp(-6))]
    for e_out in (0.0, 1.0, -2.0):
        expected = sum(max(x - e_out, 0.0) ** 2 for x in e) / 3
        assert energy_regularizer(q, e_out).item() == pytest.approx(expected, rel=1e-6)


def test_regularizer_gradient_is_eq10():
    torch.manual_seed(0)
    q = (torch.randn(8, 3) * 2).requires_grad_()
    lam, e_out = 0.01, 0.5
    (lam * energy_regularizer(q, e_out)).backward()
    with torch.no_grad():
        excess = torch.relu(torch.logsumexp(q, 1) - e_out)  # [B]
        p = torch.softmax(q, dim=1)  # p(a|s) of eq. 4
        # eq. 10 with P{s~ in U} = 1 / B
        eq10 = 2 * lam * (1.0 / q.shape[0]) * excess.unsqueeze(1) * p
    assert torch.allclose(q.grad, eq10, atol=1e-7)
    assert (excess > 0).any() and (excess == 0).any()  # both branches exercised


def test_regularizer_is_zero_with_zero_gradient_below_margin():
    q = torch.tensor([[-3.0, -4.0], [-10.0, -10.0]], requires_grad=True)
    loss = energy_regularizer(q, e_out=0.0)
    loss.backward()
    assert loss.item() == 0.0
    assert torch.count_nonzero(q.grad) == 0


def test_quantile_huber_by_hand():
    # N = 2, tau = (0.25, 0.75). See the docstring for the formula.
    current = torch.tensor([[0.0, 1.0]])
    target = torch.tensor([[0.5, 3.0]])
    # i=0: deltas (0.5, 3) -> huber (0.125, 2.5), weights (0.25, 0.25) -> mean 0.328125
    # i=1: deltas (-0.5, 2) -> huber (0.125, 1.5), weights (0.25, 0.75) -> mean 0.578125
    assert quantile_huber_loss(current, target).item() == pytest.approx(0.90625)


def test_quantile_huber_shapes_and_zero_at_target():
    c = torch.randn(5, 7)
    # moving the target distribution away from the quantiles raises the loss
    near, far = quantile_huber_loss(c, c.clone()), quantile_huber_loss(c, c + 5.0)
    assert far.item() > near.item() + 1.0
    same = torch.full((4, 3), 2.0)
    assert quantile_huber_loss(same, same).item() == 0.0
    assert quantile_huber_loss(torch.randn(4, 3), torch.randn(4, 9)).dim() == 0  # N != N'
    with pytest.raises(ValueError, match="rank 2"):
        quantile_huber_loss(torch.randn(4, 3, 1), torch.randn(4, 3))
    with pytest.raises(ValueError, match="batch sizes"):
        quantile_huber_loss(torch.randn(4, 3), torch.randn(5, 3))


def test_quantile_huber_matches_sb3_contrib():
    utils = pytest.importorskip("sb3_contrib.common.utils")
    torch.manual_seed(1)
    c, t = torch.randn(16, 25), torch.randn(16, 25)
    ref = utils.quantile_huber_loss(c, t, sum_over_quantiles=True)
    assert quantile_huber_loss(c, t).item() == pytest.approx(ref.item(), rel=1e-6)


def test_td_losses():
    q, t = torch.tensor([0.0, 0.0]), torch.tensor([0.5, 3.0])
    assert dqn_td_loss(q, t, "squared").item() == pytest.approx((0.25 + 9.0) / 2)
    assert dqn_td_loss(q, t, "huber").item() == pytest.approx((0.125 + 2.5) / 2)
    with pytest.raises(ValueError):
        dqn_td_loss(q, t, "l1")


def test_masked_ensemble_loss_ignores_masked_transitions():
    q = torch.tensor([[0.0, 0.0], [0.0, 0.0]])
    t = torch.tensor([[1.0, 1.0], [100.0, 1.0]])
    mask = torch.tensor([[1.0, 1.0], [0.0, 1.0]])  # member 0 never sees transition 1
    loss = masked_ensemble_td_loss(q, t, mask, "squared")
    assert loss.item() == pytest.approx((1.0 + 1.0) / 2)

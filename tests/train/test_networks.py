import numpy as np
import torch

from uaq_monitor.train.networks import (
    EnsembleQNetwork,
    QNetwork,
    ensemble_score,
    numpy_actor,
)


def test_output_shapes():
    x = torch.randn(5, 4)
    assert QNetwork((4,), np.float32, 3)(x).shape == (5, 3)
    qr = QNetwork((4,), np.float32, 3, n_quantiles=25)
    assert qr(x).shape == (5, 25, 3)
    assert torch.allclose(qr.q_values(x), qr(x).mean(dim=1))
    ens = EnsembleQNetwork((4,), np.float32, 3, n_heads=10)
    assert ens(x).shape == (5, 10, 3) and ens.q_values(x).shape == (5, 3)


def test_ensemble_members_differ_and_prior_is_frozen():
    torch.manual_seed(0)
    ens = EnsembleQNetwork((4,), np.float32, 2, n_heads=4, prior_scale=10.0)
    out = ens(torch.randn(8, 4))
    assert out.std(dim=1).min() > 0  # members disagree
    assert all(not p.requires_grad for p in ens.priors.parameters())
    before = [p.clone() for p in ens.priors.parameters()]
    trainable = [p for p in ens.parameters() if p.requires_grad]
    opt = torch.optim.Adam(trainable, lr=0.1)
    ens(torch.randn(8, 4)).sum().backward()
    opt.step()
    assert all(torch.equal(a, b) for a, b in zip(before, ens.priors.parameters(), strict=True))


def test_ensemble_score_is_negative_variance_at_greedy_action():
    q = torch.tensor([[[1.0, 0.0], [3.0, 0.0]]])  # [B=1, K=2, A=2]; a_max = 0
    assert ensemble_score(q).item() == -1.0  # var of (1, 3), population
    same = torch.ones(3, 4, 2)
    assert torch.all(ensemble_score(same) == 0)


def test_image_network_scales_uint8_inside():
    torch.manual_seed(0)
    net = QNetwork((4, 36, 36), np.uint8, 3)
    frames = torch.randint(0, 256, (2, 4, 36, 36), dtype=torch.uint8)
    out = net(frames)
    assert out.shape == (2, 3)
    convs = net.torso[1]
    assert isinstance(convs[0], torch.nn.Conv2d)  # Nature CNN chosen for images
    scaled = net.head(net.torso[2:](convs(frames.float() / 255.0)))
    assert torch.allclose(out, scaled)


def test_numpy_actor_matches_torch_greedy():
    torch.manual_seed(0)
    for n_q in (1, 25):
        net = QNetwork((4,), np.float32, 2, n_quantiles=n_q)
        act = numpy_actor(net)
        obs = np.random.default_rng(0).normal(size=(200, 4)).astype(np.float32)
        want = net.q_values(torch.from_numpy(obs)).argmax(1).numpy()
        assert [act(o) for o in obs] == want.tolist()
    assert numpy_actor(QNetwork((4, 36, 36), np.uint8, 3)) is None


def test_clip_grad_norm_equals_torch():
    from uaq_monitor.train.trainer import clip_grad_norm

    torch.manual_seed(0)
    for scale in (0.01, 100.0):  # below and above the clip
        a = [torch.randn(5, 3, requires_grad=True), torch.randn(7, requires_grad=True)]
        b = [t.detach().clone().requires_grad_() for t in a]
        for x, y in zip(a, b, strict=True):
            x.grad = torch.randn_like(x) * scale
            y.grad = x.grad.clone()
        clip_grad_norm(a, 10.0)
        torch.nn.utils.clip_grad_norm_(b, 10.0)
        assert all(torch.equal(x.grad, y.grad) for x, y in zip(a, b, strict=True))


def test_direct_mlp_path_equals_the_modules():
    torch.manual_seed(0)
    net = QNetwork((4,), np.float32, 2)
    x = torch.randn(9, 4)
    assert torch.equal(net(x), net.head(net.torso(x)))

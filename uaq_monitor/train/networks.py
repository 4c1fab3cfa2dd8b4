"""Q-networks: an MLP or Nature-CNN torso with an expected-value, quantile or ensemble head.

Output layouts (B = batch, A = actions, N = quantiles, K = ensemble members):

* ``QNetwork`` with ``n_quantiles == 1`` (DQN): ``forward(obs) -> [B, A]``.
* ``QNetwork`` with ``n_quantiles > 1`` (QR-DQN): ``forward(obs) -> [B, N, A]``;
  ``q_values`` is the mean over quantiles, ``[B, A]``.
* ``EnsembleQNetwork``: ``forward(obs) -> [B, K, A]``, member k's Q plus ``prior_scale`` times
  its fixed random prior network; ``q_values`` is the mean over members.

Image observations (uint8) are scaled to [0, 1] inside the network, so the replay buffer stores
uint8 and an exported graph takes raw frames.
"""

from __future__ import annotations

import math
from itertools import pairwise
from typing import TYPE_CHECKING

import numpy as np
import torch
from torch import nn

from uaq_monitor.train.losses import energy

if TYPE_CHECKING:
    from uaq_monitor.train.config import TrainConfig


def input_dtype(space_dtype) -> np.dtype:
    """Network input dtype for an observation dtype: uint8 frames stay uint8 (scaled in the
    network), everything else is float32."""
    return np.dtype(np.uint8) if np.dtype(space_dtype) == np.uint8 else np.dtype(np.float32)


def is_image_space(shape: tuple[int, ...], dtype: np.dtype) -> bool:
    """Channel-first uint8 images [C, H, W] are treated as images; everything else as vectors."""
    return len(shape) == 3 and np.dtype(dtype) == np.uint8


class ScaleImage(nn.Module):
    """uint8 [0, 255] -> float32 [0, 1]."""

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return obs.float() / 255.0


def nature_cnn(in_channels: int, height: int, width: int) -> tuple[nn.Module, int]:
    """The torso of Mnih et al. (2015); returns the module and its feature width (512)."""
    convs = nn.Sequential(
        nn.Conv2d(in_channels, 32, kernel_size=8, stride=4),
        nn.ReLU(),
        nn.Conv2d(32, 64, kernel_size=4, stride=2),
        nn.ReLU(),
        nn.Conv2d(64, 64, kernel_size=3, stride=1),
        nn.ReLU(),
        nn.Flatten(),
    )
    with torch.no_grad():
        n_flat = convs(torch.zeros(1, in_channels, height, width)).shape[1]
    return nn.Sequential(ScaleImage(), convs, nn.Linear(n_flat, 512), nn.ReLU()), 512


def mlp(in_features: int, hidden_sizes: tuple[int, ...]) -> tuple[nn.Module, int]:
    layers: list[nn.Module] = [nn.Flatten()]
    width = in_features
    for h in hidden_sizes:
        layers += [nn.Linear(width, h), nn.ReLU()]
        width = h
    return nn.Sequential(*layers), width


def make_torso(
    obs_shape: tuple[int, ...], obs_dtype: np.dtype, net: str, hidden_sizes: tuple[int, ...]
) -> tuple[nn.Module, int]:
    """Build the feature extractor: 'nature_cnn', 'mlp', or 'auto' (CNN iff image space)."""
    if net == "auto":
        net = "nature_cnn" if is_image_space(obs_shape, obs_dtype) else "mlp"
    if net == "nature_cnn":
        if len(obs_shape) != 3:
            raise ValueError(f"nature_cnn needs [C, H, W] observations, got shape {obs_shape}")
        torso, width = nature_cnn(*obs_shape)
        return torso, width
    if np.dtype(obs_dtype) == np.uint8:
        flat, width = mlp(int(np.prod(obs_shape)), hidden_sizes)
        return nn.Sequential(ScaleImage(), flat), width
    return mlp(int(np.prod(obs_shape)), hidden_sizes)


class QNetwork(nn.Module):
    """Torso + linear head with ``n_actions * n_quantiles`` outputs."""

    def __init__(
        self,
        obs_shape: tuple[int, ...],
        obs_dtype: np.dtype,
        n_actions: int,
        *,
        net: str = "auto",
        hidden_sizes: tuple[int, ...] = (256, 256),
        n_quantiles: int = 1,
    ) -> None:
        super().__init__()
        self.n_actions = int(n_actions)
        self.n_quantiles = int(n_quantiles)
        self.torso, width = make_torso(tuple(obs_shape), obs_dtype, net, hidden_sizes)
        self.head = nn.Linear(width, self.n_actions * self.n_quantiles)
        # A float vector MLP runs its layers directly (F.linear / relu on the same weights):
        # the training step is small enough that module-call overhead shows.
        self._plain_mlp = len(obs_shape) == 1 and all(
            isinstance(m, (nn.Flatten, nn.Linear, nn.ReLU)) for m in self.torso
        )

    def _features(self, obs: torch.Tensor) -> torch.Tensor:
        if not self._plain_mlp or obs.dim() != 2:
            return self.torso(obs)
        h = obs
        for m in self.torso:
            if isinstance(m, nn.Linear):
                h = torch.nn.functional.linear(h, m.weight, m.bias)
            elif isinstance(m, nn.ReLU):
                h = torch.relu(h)
        return h

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        out = self.head(self._features(obs))
        if self.n_quantiles == 1:
            return out  # [B, A]
        return out.view(-1, self.n_quantiles, self.n_actions)  # [B, N, A]

    def q_values(self, obs: torch.Tensor) -> torch.Tensor:
        """Q(s, .) [B, A]; for QR-DQN the mean over quantiles."""
        return q_from_output(self(obs))


def q_from_output(out: torch.Tensor) -> torch.Tensor:
    """[B, A] from a network output: identity for [B, A], mean over dim 1 for [B, N|K, A]."""
    return out if out.dim() == 2 else out.mean(dim=1)


class EnsembleLinear(nn.Module):
    """K independent linear layers applied in one batched matmul: [K, B, in] -> [K, B, out]."""

    def __init__(self, k: int, in_features: int, out_features: int) -> None:
        super().__init__()
        self.weight = nn.Parameter(torch.empty(k, in_features, out_features))
        self.bias = nn.Parameter(torch.empty(k, 1, out_features))
        bound = 1.0 / math.sqrt(in_features)
        # nn.Linear's default initialisation, member by member.
        nn.init.uniform_(self.weight, -bound, bound)
        nn.init.uniform_(self.bias, -bound, bound)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.baddbmm(self.bias, x, self.weight)


class _EnsembleMLP(nn.Module):
    def __init__(self, k: int, in_features: int, hidden: tuple[int, ...], out: int) -> None:
        super().__init__()
        self.k = k
        widths = (in_features, *hidden)
        self.hidden = nn.ModuleList(EnsembleLinear(k, a, b) for a, b in pairwise(widths))
        self.out = EnsembleLinear(k, widths[-1], out)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x [B, F] (shared input) or [K, B, F] -> [B, K, out]."""
        h = x.unsqueeze(0).expand(self.k, -1, -1) if x.dim() == 2 else x
        for layer in self.hidden:
            h = torch.relu(layer(h))
        return self.out(h).transpose(0, 1)


class EnsembleQNetwork(nn.Module):
    """Bootstrapped DQN with randomized prior functions (Osband et al., 2016; 2018).

    Vector observations: K independent MLPs (the paper's "10 NNs"), run as batched matmuls.
    Image observations: a shared Nature-CNN torso with K MLP heads (Osband et al., 2016).
    Each member has a fixed, randomly initialised prior network of the same shape, added with
    weight ``prior_scale``; the prior never trains.
    """

    def __init__(
        self,
        obs_shape: tuple[int, ...],
        obs_dtype: np.dtype,
        n_actions: int,
        *,
        n_heads: int = 10,
        prior_scale: float = 10.0,
        net: str = "auto",
        hidden_sizes: tuple[int, ...] = (256, 256),
    ) -> None:
        super().__init__()
        self.n_actions = int(n_actions)
        self.n_heads = int(n_heads)
        self.prior_scale = float(prior_scale)
        image = net == "nature_cnn" or (net == "auto" and is_image_space(obs_shape, obs_dtype))
        if image:
            self.torso, width = make_torso(obs_shape, obs_dtype, "nature_cnn", hidden_sizes)
            self.prior_torso, _ = make_torso(obs_shape, obs_dtype, "nature_cnn", hidden_sizes)
            heads_hidden: tuple[int, ...] = ()
        else:
            self.torso, width = make_torso(obs_shape, obs_dtype, "mlp", ())
            self.prior_torso = self.torso  # a flatten (and scale) only: nothing to train
            heads_hidden = tuple(hidden_sizes)
        self.members = _EnsembleMLP(self.n_heads, width, heads_hidden, self.n_actions)
        self.priors = _EnsembleMLP(self.n_heads, width, heads_hidden, self.n_actions)
        for p in list(self.priors.parameters()) + (
            list(self.prior_torso.parameters()) if image else []
        ):
            p.requires_grad_(False)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        """Per-member Q-values [B, K, A]."""
        q = self.members(self.torso(obs))
        with torch.no_grad():
            prior = self.priors(self.prior_torso(obs))
        return q + self.prior_scale * prior

    def q_values(self, obs: torch.Tensor) -> torch.Tensor:
        """Mean over members, [B, A]."""
        return self(obs).mean(dim=1)


def ensemble_score(member_q: torch.Tensor) -> torch.Tensor:
    """The ensemble's OOD score, ``-Var_k[Q_k(s, a_max)]`` with ``a_max = argmax_a mean_k Q_k``.

    Higher = more in-distribution (low disagreement). member_q [B, K, A] -> [B].
    """
    a_max = member_q.mean(dim=1).argmax(dim=1)  # [B]
    idx = a_max.view(-1, 1, 1).expand(-1, member_q.shape[1], 1)
    q_amax = member_q.gather(2, idx).squeeze(2)  # [B, K]
    return -q_amax.var(dim=1, unbiased=False)


def numpy_actor(q_net: nn.Module):
    """A greedy actor ``obs [*obs_shape] -> action`` in numpy for MLP Q-networks, else None.

    One observation through a 256x256 MLP costs a few microseconds in numpy against tens in
    torch's eager dispatch; acting happens every env step, so this is the trainer's fast path.
    The arrays are views of the parameters, so the actor follows every optimiser step.
    """
    if not isinstance(q_net, QNetwork):
        return None
    mods = [m for m in q_net.torso if not isinstance(m, nn.Flatten)] + [q_net.head]
    if not all(isinstance(m, (nn.Linear, nn.ReLU)) for m in mods):
        return None  # image scaling or a CNN: keep torch
    layers = [
        (m.weight.detach().numpy().T, m.bias.detach().numpy())
        for m in mods
        if isinstance(m, nn.Linear)
    ]
    n_q, n_a = q_net.n_quantiles, q_net.n_actions

    def act(obs: np.ndarray) -> int:
        x = np.asarray(obs, dtype=np.float32).reshape(1, -1)
        for i, (w, b) in enumerate(layers):
            x = x @ w + b
            if i < len(layers) - 1:
                np.maximum(x, 0.0, out=x)
        q = x.reshape(n_q, n_a).mean(axis=0)
        return int(q.argmax())

    return act


def build_q_network(config: TrainConfig, obs_shape, obs_dtype, n_actions: int) -> torch.nn.Module:
    """The network the config describes (weights from torch's global RNG)."""
    if config.q_kind == "ensemble":
        return EnsembleQNetwork(
            obs_shape,
            obs_dtype,
            n_actions,
            n_heads=config.n_heads,
            prior_scale=config.prior_scale,
            net=config.net,
            hidden_sizes=config.hidden_sizes,
        )
    return QNetwork(
        obs_shape,
        obs_dtype,
        n_actions,
        net=config.net,
        hidden_sizes=config.hidden_sizes,
        n_quantiles=config.n_quantiles if config.q_kind == "qrdqn" else 1,
    )


def to_input(obs) -> torch.Tensor:
    """Observations as the network's input tensor (uint8 frames stay uint8, else float32)."""
    arr = np.asarray(obs)
    return torch.from_numpy(np.ascontiguousarray(arr, dtype=input_dtype(arr.dtype)))


def ood_score(q_net: torch.nn.Module, states: np.ndarray, batch_size: int = 4096) -> np.ndarray:
    """The OOD score of each state, higher = in-distribution, float64 [n].

    Energy-based networks (DQN, QR-DQN, ours): ``logsumexp_a Q(s, a)``. The ensemble:
    ``-Var_k[Q_k(s, a_max)]``.
    """
    out = []
    with torch.inference_mode():
        for i in range(0, len(states), batch_size):
            x = to_input(states[i : i + batch_size])
            raw = q_net(x)
            if isinstance(q_net, EnsembleQNetwork):
                out.append(ensemble_score(raw))
            else:
                out.append(energy(q_from_output(raw)))
    return torch.cat(out).double().numpy()


def greedy_policy(q_net: torch.nn.Module):
    """obs [B, *obs_shape] -> greedy actions [B] (ensemble: argmax of the mean over members)."""

    def act(obs: np.ndarray) -> np.ndarray:
        with torch.inference_mode():
            return q_net.q_values(to_input(obs)).argmax(dim=1).numpy()

    return act

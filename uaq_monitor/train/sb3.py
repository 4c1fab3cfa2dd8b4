"""Bring your own agent: Stable-Baselines3 / sb3-contrib zips to our ONNX contract, unpickled.

An SB3 zip holds ``data`` (JSON; what SB3 could not write as JSON is cloudpickled inside it,
next to a readable summary of the same object) and ``policy.pth`` (the policy's state dict,
written by ``torch.save``). This module reads

* the policy class from the readable ``__module__`` and ``__init__`` entries of
  ``policy_class`` (only the classes in :data:`POLICIES` are accepted),
* the observation and action spaces from their readable fields (``_shape``, ``dtype``,
  ``low``, ``high``, ``n``), or from ``--env`` where the zip's summary is not enough,
* the readable fields of ``policy_kwargs`` (``net_arch``, ``activation_fn``), refusing any
  keyword that changes the network in a way we do not rebuild,
* the weights with ``torch.load(..., weights_only=True)``, whose unpickler builds tensors and
  plain containers only;

and never unpickles anything else: a zip whose policy is a custom class is refused by name.
The layer sizes come from the weights themselves, so ``net_arch`` is a cross-check.

Supported: ``DQN`` and sb3-contrib ``QRDQN`` with ``MlpPolicy`` or ``CnnPolicy`` (exported
like ``uaq export``: ``q_values``, ``energy``, ``action``), and ``A2C`` / ``PPO`` with
``MlpPolicy`` or ``CnnPolicy`` and a discrete action space (exported with ``logits``,
``action``, ``value`` = V(s) and ``neg_entropy`` = -H(pi(.|s)), the paper's baselines;
``value`` is the default score). ``CnnPolicy`` is SB3's NatureCNN on channel-first uint8 frame
stacks (what SB3's ``VecTransposeImage`` feeds it, and what our Atari pipeline makes: ``[4,
84, 84]``); the graph takes the frames as numbers 0..255 and divides by 255 inside, as SB3's
``normalize_images`` does. Not supported: dict observations (``MultiInputPolicy``), custom
feature extractors, actor-critic CNNs without a shared extractor, recurrent policies,
continuous actions, and ``VecNormalize`` statistics (they live outside the zip; the graph takes
raw observations).
"""

from __future__ import annotations

import hashlib
import io
import json
import re
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from uaq_monitor import __version__
from uaq_monitor.artifact import ACTOR_CRITIC, SCHEMA_VERSION, SCORE_DIRECTION
from uaq_monitor.errors import ArtifactError, require
from uaq_monitor.train.export import (
    PARITY_TOLERANCE,
    ExportGraph,
    observation_metadata,
    output_names,
    weights_sha256,
    write_onnx,
)

#: (module, class) of the policies we rebuild -> the kind of network.
POLICIES: dict[tuple[str, str], str] = {
    ("stable_baselines3.dqn.policies", "DQNPolicy"): "dqn",
    ("sb3_contrib.qrdqn.policies", "QRDQNPolicy"): "qrdqn",
    ("stable_baselines3.common.policies", "ActorCriticPolicy"): ACTOR_CRITIC,
    ("stable_baselines3.dqn.policies", "CnnPolicy"): "dqn",
    ("sb3_contrib.qrdqn.policies", "CnnPolicy"): "qrdqn",
    ("stable_baselines3.common.policies", "ActorCriticCnnPolicy"): ACTOR_CRITIC,
}
#: The policies above that see images through SB3's NatureCNN.
CNN_POLICIES = {"CnnPolicy", "ActorCriticCnnPolicy"}
#: NatureCNN's convolutions (kernel, stride), fixed in SB3; the kernels are checked against
#: the weights, the strides are not stored.
NATURE_CNN = ((8, 4), (4, 2), (3, 1))
#: Activation classes SB3 records as ``<class 'torch.nn.modules.activation.NAME'>``.
ACTIVATIONS: dict[str, type[nn.Module]] = {
    name: getattr(nn, name)
    for name in ("ReLU", "Tanh", "ELU", "LeakyReLU", "GELU", "SiLU", "Sigmoid", "Softplus")
}
#: Each algorithm's default activation (what SB3 uses when policy_kwargs names none).
DEFAULT_ACTIVATION = {"dqn": "ReLU", "qrdqn": "ReLU", ACTOR_CRITIC: "Tanh"}
#: policy_kwargs that do not change the forward pass of a vector MlpPolicy.
HARMLESS_KWARGS = {
    "net_arch", "activation_fn", "optimizer_class", "optimizer_kwargs", "normalize_images",
    "ortho_init", "share_features_extractor", "n_quantiles",
}  # fmt: skip
FLATTEN_EXTRACTOR = "<class 'stable_baselines3.common.torch_layers.FlattenExtractor'>"
NATURE_EXTRACTOR = "<class 'stable_baselines3.common.torch_layers.NatureCNN'>"
#: Where each kind keeps its online network in the state dict.
PREFIX = {"dqn": "q_net.q_net.", "qrdqn": "quantile_net.quantile_net."}
#: The zip's hyperparameters a finetune run takes over (SB3 name -> TrainConfig field).
HYPERPARAMETERS = {
    "learning_rate": "learning_rate",
    "batch_size": "batch_size",
    "gamma": "gamma",
    "buffer_size": "buffer_size",
    "learning_starts": "learning_starts",
    "target_update_interval": "target_update_interval",
    "gradient_steps": "gradient_steps",
    "exploration_final_eps": "exploration_final_eps",
    "max_grad_norm": "max_grad_norm",
    "n_quantiles": "n_quantiles",
}


@dataclass
class Sb3Agent:
    """What an SB3 zip says about its agent, read without unpickling."""

    path: Path
    sha256: str
    algorithm: str  #: 'dqn' | 'qrdqn' | 'a2c' | 'ppo'
    kind: str  #: 'dqn' | 'qrdqn' | 'actor_critic'
    observation_space: Any  #: gymnasium Box
    action_space: Any  #: gymnasium Discrete
    activation: str  #: name in ACTIVATIONS
    state_dict: dict[str, torch.Tensor] = field(repr=False)
    data: dict[str, Any] = field(repr=False)
    n_quantiles: int = 1
    sb3_version: str = ""
    image: bool = False  #: a CnnPolicy: NatureCNN on uint8 frames
    normalize_images: bool = True  #: SB3 divides the frames by 255 before the CNN

    @property
    def n_actions(self) -> int:
        return int(self.action_space.n)

    def hyperparameters(self) -> dict[str, Any]:
        """The zip's readable hyperparameters that map onto :class:`TrainConfig` fields."""
        out = {}
        for sb3_name, ours in HYPERPARAMETERS.items():
            v = self.data.get(sb3_name)
            if isinstance(v, (int, float)) and not isinstance(v, bool):
                out[ours] = v
            elif sb3_name == "max_grad_norm" and sb3_name in self.data and v is None:
                out[ours] = None
        return out


def _readable(entry: Any, key: str) -> Any:
    return entry.get(key) if isinstance(entry, dict) else None


def _class_name(entry: dict) -> str:
    """The class whose ``__init__`` SB3 summarised as ``<function NAME.__init__ at ...>``."""
    m = re.match(r"<function (\w+)\.__init__", str(entry.get("__init__", "")))
    return m.group(1) if m else "?"


def _floats(text: Any, shape: tuple[int, ...]) -> np.ndarray | None:
    """A numpy repr like ``[-4.8 -inf 0.4 inf]`` (or a scalar) as float64 of ``shape``;
    None where it was summarised (``...``) or does not fit."""
    if isinstance(text, (int, float)):
        return np.full(shape, float(text))
    if not isinstance(text, str) or "..." in text:
        return None
    try:
        flat = np.array([float(t) for t in text.replace("[", " ").replace("]", " ").split()])
    except ValueError:
        return None
    if flat.size == 1:
        return np.full(shape, flat[0])
    return flat.reshape(shape) if flat.size == int(np.prod(shape)) else None


def _spaces(data: dict, path: Path, env_id: str | None, image: bool = False):
    gym = require("gymnasium", "train")
    obs, act = data.get("observation_space"), data.get("action_space")
    obs_type, act_type = str(_readable(obs, ":type:")), str(_readable(act, ":type:"))
    if not obs_type.endswith(".Box'>"):
        what = "dict observations (MultiInputPolicy)" if "Dict" in obs_type else obs_type
        raise ArtifactError(f"{path}: {what} are not supported; need a Box observation space")
    if not act_type.endswith(".Discrete'>"):
        raise ArtifactError(f"{path}: action space {act_type} is not supported; need Discrete")
    shape = tuple(int(d) for d in obs.get("_shape") or ())
    dtype = np.dtype(str(obs.get("dtype", "float32")))
    if image and (dtype != np.uint8 or len(shape) != 3):
        raise ArtifactError(
            f"{path}: a CnnPolicy on {list(shape)} {dtype} observations; NatureCNN takes "
            "channel-first uint8 frames [C, H, W]"
        )
    if not image and (dtype == np.uint8 or len(shape) == 3):
        raise ArtifactError(
            f"{path}: image observations {list(shape)} {dtype} with an MLP policy are not "
            "supported (a CnnPolicy is)"
        )
    n, start = int(str(act.get("n"))), int(str(act.get("start", "0")))
    if start != 0:
        raise ArtifactError(f"{path}: Discrete action spaces must start at 0, got start={start}")
    if env_id is not None:
        from uaq_monitor.envs import make_env

        env = make_env(env_id)
        try:
            o_space, a_space = env.observation_space, env.action_space
        finally:
            env.close()
        if not isinstance(o_space, gym.spaces.Box) or tuple(o_space.shape) != shape:
            hint = (" (SB3 feeds its CNN channel-first frames: VecFrameStack(n_stack=4) of "
                    "AtariWrapper gives [4, 84, 84])" if image else "")  # fmt: skip
            raise ArtifactError(
                f"{env_id} observes {o_space}; the agent was trained on {shape}{hint}"
            )
        if not isinstance(a_space, gym.spaces.Discrete) or int(a_space.n) != n:
            raise ArtifactError(f"{env_id} acts in {a_space}; the agent has {n} actions")
        return o_space, gym.spaces.Discrete(n)
    if image:  # uint8 frames: the bounds are the dtype's
        return gym.spaces.Box(0, 255, shape, np.uint8), gym.spaces.Discrete(n)
    low, high = _floats(obs.get("low"), shape), _floats(obs.get("high"), shape)
    if low is None or high is None:
        raise ArtifactError(
            f"{path}: the zip summarises the observation bounds; name the env with --env"
        )
    box = gym.spaces.Box(low.astype(np.float32), high.astype(np.float32), shape, np.float32)
    return box, gym.spaces.Discrete(n)


def read_sb3_zip(path: str | Path, env_id: str | None = None) -> Sb3Agent:
    """Read an SB3 / sb3-contrib zip without unpickling; raises :class:`ArtifactError` on
    anything we would not rebuild exactly. ``env_id`` supplies the exact observation bounds
    (and is checked against the zip's spaces)."""
    p = Path(path)
    try:
        raw = p.read_bytes()
        with zipfile.ZipFile(io.BytesIO(raw)) as z:
            names = set(z.namelist())
            if "data" not in names or "policy.pth" not in names:
                raise ArtifactError(f"{p} is not a Stable-Baselines3 zip (no data / policy.pth)")
            data = json.loads(z.read("data").decode("utf-8"))
            weights = z.read("policy.pth")
            version = (
                z.read("_stable_baselines3_version").decode("utf-8", "replace").strip()
                if "_stable_baselines3_version" in names
                else ""
            )
    except (OSError, zipfile.BadZipFile, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ArtifactError(f"cannot read {p} as a Stable-Baselines3 zip: {exc}") from exc
    if not isinstance(data, dict):
        raise ArtifactError(f"{p}: 'data' is not a JSON object")

    pc = data.get("policy_class")
    module, cls = str(_readable(pc, "__module__")), _class_name(pc or {})
    kind = POLICIES.get((module, cls))
    if kind is None:
        hint = (
            "dict observations are not supported"
            if "MultiInput" in cls
            else "custom policy classes are not unpickled"
        )
        known = ", ".join(f"{m}.{c}" for m, c in POLICIES)
        raise ArtifactError(f"{p}: policy {module}.{cls} is not supported ({hint}); known: {known}")

    kwargs = data.get("policy_kwargs") or {}
    kwargs = {k: v for k, v in kwargs.items() if k not in (":type:", ":serialized:")}
    image = cls in CNN_POLICIES
    expected = NATURE_EXTRACTOR if image else FLATTEN_EXTRACTOR
    extractor = kwargs.pop("features_extractor_class", expected)
    if extractor != expected:
        raise ArtifactError(f"{p}: features extractor {extractor} cannot be rebuilt")
    extractor_kwargs = kwargs.pop("features_extractor_kwargs", None) or {}
    if isinstance(extractor_kwargs, dict):
        extractor_kwargs = {k: v for k, v in extractor_kwargs.items() if k != ":type:"}
    # NatureCNN's features_dim is read off the weights; nothing else can be rebuilt
    if not isinstance(extractor_kwargs, dict) or set(extractor_kwargs) - (
        {"features_dim"} if image else set()
    ):
        raise ArtifactError(f"{p}: features_extractor_kwargs {extractor_kwargs} cannot be rebuilt")
    normalize_images = kwargs.get("normalize_images", True)
    if not isinstance(normalize_images, bool):
        raise ArtifactError(f"{p}: normalize_images {normalize_images!r} is not readable")
    unknown = sorted(set(kwargs) - HARMLESS_KWARGS)
    if unknown:
        raise ArtifactError(f"{p}: policy_kwargs {unknown} are not supported")
    activation = DEFAULT_ACTIVATION[kind]
    if "activation_fn" in kwargs:
        m = re.fullmatch(
            r"<class 'torch\.nn\.modules\.activation\.(\w+)'>", str(kwargs["activation_fn"])
        )
        if m is None or m.group(1) not in ACTIVATIONS:
            raise ArtifactError(
                f"{p}: activation {kwargs['activation_fn']} is not supported; "
                f"known: {sorted(ACTIVATIONS)}"
            )
        activation = m.group(1)

    obs_space, act_space = _spaces(data, p, env_id, image=image)
    try:
        state = torch.load(io.BytesIO(weights), map_location="cpu", weights_only=True)
    except Exception as exc:  # the safe unpickler raises UnpicklingError or RuntimeError
        raise ArtifactError(
            f"{p}: policy.pth holds more than tensors and is refused unread: {exc}"
        ) from exc
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise ArtifactError(f"{p}: policy.pth is not a state dict of tensors")
    algorithm = ("ppo" if "n_epochs" in data else "a2c") if kind == ACTOR_CRITIC else kind
    n_q = int(data.get("n_quantiles") or 1) if kind == "qrdqn" else 1
    return Sb3Agent(
        path=p,
        sha256=hashlib.sha256(raw).hexdigest(),
        algorithm=algorithm,
        kind=kind,
        observation_space=obs_space,
        action_space=act_space,
        activation=activation,
        state_dict=state,
        data=data,
        n_quantiles=n_q,
        sb3_version=version,
        image=image,
        normalize_images=normalize_images,
    )


# --- the networks, rebuilt --------------------------------------------------------------


def _linear_layers(state: dict[str, torch.Tensor], prefix: str, path: Path) -> list[nn.Linear]:
    """The Linear layers SB3's ``create_mlp`` stores under ``prefix`` at indices 0, 2, 4, ...
    (its activations, which have no weights, sit between them), sized from the weights."""
    idx = sorted({int(k[len(prefix) :].split(".")[0]) for k in state if k.startswith(prefix)})
    if idx != list(range(0, 2 * len(idx), 2)):
        raise ArtifactError(f"{path}: {prefix}* is not an MLP of Linear layers (indices {idx})")
    layers = []
    for i in idx:
        w = state[f"{prefix}{i}.weight"]
        if w.dim() != 2 or f"{prefix}{i}.bias" not in state:
            raise ArtifactError(f"{path}: {prefix}{i} is not a Linear layer with a bias")
        layers.append(nn.Linear(w.shape[1], w.shape[0]))
    return layers


def _mlp(state: dict[str, torch.Tensor], prefix: str, activation: str, path: Path) -> nn.Sequential:
    """SB3's ``create_mlp`` layout under ``prefix``: the Linear layers with the activation
    between them (none after the last), at the same indices as in the state dict."""
    layers: list[nn.Module] = []
    for linear in _linear_layers(state, prefix, path):
        if layers:
            layers.append(ACTIVATIONS[activation]())
        layers.append(linear)
    return nn.Sequential(*layers)


def _load(module: nn.Module, state: dict[str, torch.Tensor], prefix: str, path: Path) -> None:
    sub = {k[len(prefix) :]: v for k, v in state.items() if k.startswith(prefix)}
    try:
        module.load_state_dict(sub, strict=True)
    except RuntimeError as exc:
        raise ArtifactError(f"{path}: weights under {prefix!r} do not fit: {exc}") from exc


class Sb3NatureCNN(nn.Module):
    """SB3's ``NatureCNN`` (``cnn``: three convolutions with ReLU, flattened; ``linear``: one
    Linear and ReLU), sized from the weights, with SB3's image scaling in front: uint8 frames
    as numbers 0..255 -> / 255 (``normalize_images``)."""

    def __init__(self, state: dict[str, torch.Tensor], prefix: str, normalize: bool,
                 path: Path) -> None:  # fmt: skip
        super().__init__()
        layers: list[nn.Module] = []
        for i, (kernel, stride) in zip((0, 2, 4), NATURE_CNN, strict=True):
            w = state.get(f"{prefix}cnn.{i}.weight")
            if w is None or w.dim() != 4 or tuple(w.shape[2:]) != (kernel, kernel):
                got = None if w is None else tuple(w.shape)
                raise ArtifactError(f"{path}: {prefix}cnn.{i} is not NatureCNN's {kernel}x"
                                    f"{kernel} convolution (weights {got})")  # fmt: skip
            layers += [nn.Conv2d(w.shape[1], w.shape[0], kernel, stride), nn.ReLU()]
        self.cnn = nn.Sequential(*layers, nn.Flatten())
        w = state.get(f"{prefix}linear.0.weight")
        if w is None or w.dim() != 2:
            raise ArtifactError(f"{path}: {prefix}linear.0 is not NatureCNN's Linear layer")
        self.linear = nn.Sequential(nn.Linear(w.shape[1], w.shape[0]), nn.ReLU())
        self.scale = 1.0 / 255.0 if normalize else 1.0
        _load(self, state, prefix, path)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.linear(self.cnn(obs.float() * self.scale))


class Sb3QNetwork(nn.Module):
    """SB3's ``QNetwork`` / sb3-contrib's ``QuantileNetwork``: the features extractor
    (flatten, or :class:`Sb3NatureCNN`), then the MLP head.

    obs [B, *shape] -> Q-values [B, A], or quantiles [B, N, A] for QR-DQN (the layout of
    sb3-contrib's ``view(-1, n_quantiles, n_actions)``).
    """

    def __init__(self, net: nn.Sequential, n_actions: int, n_quantiles: int = 1,
                 features: nn.Module | None = None) -> None:  # fmt: skip
        super().__init__()
        self.features = features if features is not None else nn.Flatten()
        self.net = net
        self.n_actions, self.n_quantiles = int(n_actions), int(n_quantiles)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        out = self.net(self.features(obs.float()))
        return out if self.n_quantiles == 1 else out.view(-1, self.n_quantiles, self.n_actions)


class Sb3ActorCriticGraph(nn.Module):
    """SB3's ``ActorCriticPolicy`` (MlpPolicy, Categorical actions), exported outputs:

    obs [B, *shape] -> ``logits`` [B, A], ``action`` [B] = argmax (SB3's deterministic
    predict), ``value`` [B] = V(s), ``neg_entropy`` [B] = sum_a pi(a|s) log pi(a|s).
    Both scores: higher = in-distribution.
    """

    names = ["logits", "action", "value", "neg_entropy"]

    def __init__(self, pi: nn.Sequential, vf: nn.Sequential, action_net, value_net, act: str,
                 features: nn.Module | None = None):  # fmt: skip
        super().__init__()
        self.features = features if features is not None else nn.Flatten()
        self.pi, self.vf = pi, vf
        self.action_net, self.value_net = action_net, value_net
        self.act = ACTIVATIONS[act]()

    def _latent(self, body: nn.Sequential, x: torch.Tensor) -> torch.Tensor:
        for layer in body:  # SB3's mlp_extractor: an activation after every layer
            x = self.act(layer(x))
        return x

    def forward(self, obs: torch.Tensor):
        x = self.features(obs.float())
        logits = self.action_net(self._latent(self.pi, x))
        value = self.value_net(self._latent(self.vf, x)).squeeze(-1)
        logp = torch.log_softmax(logits, dim=1)
        neg_entropy = (logp.exp() * logp).sum(dim=1)
        return logits, logits.argmax(dim=1), value, neg_entropy


def _linears(state: dict, prefix: str, path: Path) -> nn.Sequential:
    """The Linear layers of an SB3 mlp_extractor branch (Linear, act, Linear, act, ...)."""
    return nn.Sequential(*_linear_layers(state, prefix, path))


def build_network(agent: Sb3Agent) -> nn.Module:
    """The agent's online network as a torch module with its weights loaded: an
    :class:`Sb3QNetwork` (DQN, QR-DQN) or an :class:`Sb3ActorCriticGraph` (A2C, PPO)."""
    s, p = agent.state_dict, agent.path
    if agent.kind == ACTOR_CRITIC:
        if any(k.startswith("mlp_extractor.shared_net.") for k in s):
            raise ArtifactError(f"{p}: shared mlp_extractor layers (SB3 < 1.8) are not supported")
        if "action_net.weight" not in s or "value_net.weight" not in s:
            raise ArtifactError(f"{p}: no action_net / value_net: not a discrete ActorCriticPolicy")
        pi = _linears(s, "mlp_extractor.policy_net.", p)
        vf = _linears(s, "mlp_extractor.value_net.", p)
        a_w, v_w = s["action_net.weight"], s["value_net.weight"]
        features = _shared_cnn(agent) if agent.image else None
        graph = Sb3ActorCriticGraph(
            pi, vf, nn.Linear(a_w.shape[1], a_w.shape[0]), nn.Linear(v_w.shape[1], 1),
            agent.activation, features,
        )  # fmt: skip
        extractors = ("features_extractor.", "pi_features_extractor.", "vf_features_extractor.")
        used = ("mlp_extractor.", "action_net.", "value_net.")
        _check_used(s, used + (extractors if agent.image else ()), p)
        sub = {_ac_key(k): v for k, v in s.items() if k.startswith(used)}
        if features is not None:
            sub |= {f"features.{k}": v for k, v in features.state_dict().items()}
        try:
            graph.load_state_dict(sub, strict=True)
        except RuntimeError as exc:
            raise ArtifactError(f"{p}: weights do not fit the policy: {exc}") from exc
        if graph.action_net.out_features != agent.n_actions:
            raise ArtifactError(f"{p}: action_net has {graph.action_net.out_features} outputs")
        return graph.eval()
    prefix = PREFIX[agent.kind]
    online = prefix.rsplit(".", 2)[0] + "."  # q_net. / quantile_net.
    target = online.replace("net.", "net_target.", 1)
    if agent.image:
        _check_used(s, (prefix, online + "features_extractor.", target), p)
        features = Sb3NatureCNN(s, online + "features_extractor.", agent.normalize_images, p)
        n_in = features.linear[0].out_features
    else:
        _check_used(s, (prefix, target), p)
        features, n_in = None, int(np.prod(agent.observation_space.shape))
    net = _mlp(s, prefix, agent.activation, p)
    _load(net, s, prefix, p)
    want = agent.n_actions * agent.n_quantiles
    if net[-1].out_features != want:
        raise ArtifactError(
            f"{p}: the last layer has {net[-1].out_features} outputs, expected {want} "
            f"({agent.n_actions} actions x {agent.n_quantiles} quantiles)"
        )
    if net[0].in_features != n_in:
        raise ArtifactError(f"{p}: the first layer takes {net[0].in_features} inputs, not {n_in}")
    return Sb3QNetwork(net, agent.n_actions, agent.n_quantiles, features).eval()


def _shared_cnn(agent: Sb3Agent) -> Sb3NatureCNN:
    """An actor-critic CnnPolicy's one NatureCNN (``share_features_extractor``, SB3's
    default, which also saves it as ``pi_`` / ``vf_features_extractor``: checked equal)."""
    s, p = agent.state_dict, agent.path
    if "features_extractor.cnn.0.weight" not in s:
        raise ArtifactError(f"{p}: an actor-critic CNN without a shared features extractor "
                            "(share_features_extractor=False) is not supported")  # fmt: skip
    for copy in ("pi_features_extractor.", "vf_features_extractor."):
        for k, v in s.items():
            if k.startswith(copy) and not torch.equal(v, s["features_extractor." + k[len(copy) :]]):
                raise ArtifactError(f"{p}: {copy[:-1]} differs from features_extractor: "
                                    "separate extractors (share_features_extractor=False) are not "
                                    "supported")  # fmt: skip
    return Sb3NatureCNN(s, "features_extractor.", agent.normalize_images, p)


def _ac_key(k: str) -> str:
    """SB3's mlp_extractor keys (Linear at 0, 2, 4 ...) -> ours (a Sequential of Linears)."""
    for src, dst in (("mlp_extractor.policy_net.", "pi."), ("mlp_extractor.value_net.", "vf.")):
        if k.startswith(src):
            i, rest = k[len(src) :].split(".", 1)
            return f"{dst}{int(i) // 2}.{rest}"
    return k


def _check_used(state: dict, prefixes: tuple[str, ...], path: Path) -> None:
    extra = sorted(k for k in state if not k.startswith(prefixes))
    if extra:
        raise ArtifactError(f"{path}: weights {extra[:4]} belong to layers we do not rebuild")


# --- import -----------------------------------------------------------------------------


def _sample_space(space, n: int, seed: int) -> np.ndarray:
    """States for the parity check when no env is named: N(0, 1) clipped to the bounds
    (uint8 frames: uniform 0..255)."""
    rng = np.random.default_rng(seed)
    if space.dtype == np.uint8:
        return rng.integers(0, 256, (n, *space.shape)).astype(np.float32)
    x = rng.normal(0.0, 1.0, (n, *space.shape))
    return np.clip(x, space.low, space.high).astype(np.float32)


#: Parity states of an image agent (frame stacks are large: 500 of Atari's are 56 MB)
IMAGE_PARITY_STATES = 500


def _graph_and_names(agent: Sb3Agent, net: nn.Module) -> tuple[nn.Module, list[str]]:
    if agent.kind == ACTOR_CRITIC:
        return net, list(Sb3ActorCriticGraph.names)
    return ExportGraph(net), output_names(False)


def import_sb3(
    path: str | Path,
    out: str | Path,
    *,
    env_id: str | None = None,
    episodes: int = 5,
    seed: int = 0,
    tolerance: float = PARITY_TOLERANCE,
    check_sb3: bool = True,
) -> dict[str, Any]:
    """Import an SB3 zip into an ONNX artifact at ``out``; returns its metadata.

    The parity states are ``episodes`` greedy episodes of ``env_id`` (else 1,000 samples of
    the observation space) plus 512 random inputs. With ``check_sb3`` and stable-baselines3
    installed, SB3's own policy class (built from the same readable settings, nothing
    unpickled) is compared too: see :func:`sb3_parity`; the result is in ``metadata["source"]
    ["sb3_parity"]``.
    """
    agent = read_sb3_zip(path, env_id)
    net = build_network(agent)
    graph, names = _graph_and_names(agent, net)
    if env_id is not None:
        from uaq_monitor.envs.rollouts import rollout

        def act(obs: np.ndarray) -> np.ndarray:
            with torch.no_grad():
                return graph(torch.as_tensor(obs, dtype=torch.float32))[names.index("action")]

        n_ep = 1 if agent.image else episodes
        states = rollout(lambda o: act(o).numpy(), env_id, n_ep, seed).states
        if agent.image:
            states = states[:IMAGE_PARITY_STATES]
    else:
        n = IMAGE_PARITY_STATES if agent.image else 1000
        states = _sample_space(agent.observation_space, n, seed)
    parity = sb3_parity(agent, graph, states) if check_sb3 else None
    actor_critic = agent.kind == ACTOR_CRITIC
    metadata = {
        "schema_version": SCHEMA_VERSION,
        "algorithm": f"sb3-{agent.algorithm}",
        "q_kind": agent.kind,
        "env_id": env_id,
        "observation": observation_metadata(agent.observation_space),
        "n_actions": agent.n_actions,
        "reg_weight": 0.0,
        "e_out": None,
        "training_steps": agent.data.get("num_timesteps"),
        "seed": agent.data.get("seed"),
        "eval_return": None,
        "package_version": __version__,
        "weights_sha256": weights_sha256(net),
        "score_output": "value" if actor_critic else "energy",
        "score_outputs": ["value", "neg_entropy"] if actor_critic else ["energy"],
        "score_direction": SCORE_DIRECTION,
        "source": {
            "kind": "stable-baselines3",
            "file": agent.path.name,
            "sha256": agent.sha256,
            "sb3_version": agent.sb3_version,
            "activation": agent.activation,
            "features_extractor": "NatureCNN" if agent.image else "Flatten",
            "sb3_parity": parity,
        },
    }
    if actor_critic:
        metadata["score_note"] = (
            "baseline scores of the paper (Table 1: V(s); Appendix G: policy entropy), not "
            "energy-regularised; higher = in-distribution for both"
        )
    write_onnx(graph, names, metadata, out, id_states=states, tolerance=tolerance, seed=seed,
               image=agent.image)  # fmt: skip
    return metadata


def sb3_parity(agent: Sb3Agent, graph: nn.Module, states: np.ndarray) -> dict[str, Any] | None:
    """Compare our rebuilt network with SB3's own policy class on ``states``.

    The SB3 policy is constructed from the readable settings (spaces, layer sizes,
    activation) and loaded with the same state dict; nothing is unpickled. Returns the
    number of states, action mismatches and the largest absolute difference of the per-action
    values (Q-values; logits' log-probabilities for actor-critic) and of the value / entropy;
    raises :class:`ArtifactError` on any action mismatch or a value off by more than 1e-5
    (relative to max(1, |value|)). None where stable-baselines3 is not installed.
    """
    try:
        from stable_baselines3.common.policies import ActorCriticCnnPolicy, ActorCriticPolicy
        from stable_baselines3.dqn.policies import CnnPolicy, DQNPolicy
    except ImportError:
        return None
    act_cls = ACTIVATIONS[agent.activation]
    common = dict(
        observation_space=agent.observation_space,
        action_space=agent.action_space,
        lr_schedule=lambda _: 0.0,
        activation_fn=act_cls,
    )
    if agent.image:  # NatureCNN of the weights' width, the zip's image scaling
        dim = graph.features.linear[0].out_features if agent.kind == ACTOR_CRITIC else (
            graph.q_net.features.linear[0].out_features)  # fmt: skip
        common |= dict(features_extractor_kwargs={"features_dim": dim},
                       normalize_images=agent.normalize_images)  # fmt: skip
    x = torch.as_tensor(np.asarray(states, dtype=np.float32))
    with torch.no_grad():
        ours = graph(x)
    if agent.kind == ACTOR_CRITIC:
        pi = [m.out_features for m in graph.pi]
        vf = [m.out_features for m in graph.vf]
        policy_cls = ActorCriticCnnPolicy if agent.image else ActorCriticPolicy
        policy = policy_cls(net_arch={"pi": pi, "vf": vf}, **common)
        policy.load_state_dict(agent.state_dict, strict=True)
        policy.set_training_mode(False)
        with torch.no_grad():
            dist = policy.get_distribution(x)
            theirs = {
                "per_action": dist.distribution.logits,
                "value": policy.predict_values(x).squeeze(-1),
                "neg_entropy": -dist.entropy(),
            }
        mine = {
            "per_action": torch.log_softmax(ours[0], dim=1),
            "value": ours[2],
            "neg_entropy": ours[3],
        }
        our_action = ours[1].numpy()
    else:
        hidden = [m.out_features for m in graph.q_net.net if isinstance(m, nn.Linear)][:-1]
        if agent.kind == "qrdqn":
            from sb3_contrib.qrdqn.policies import CnnPolicy as QRCnnPolicy
            from sb3_contrib.qrdqn.policies import QRDQNPolicy

            policy_cls = QRCnnPolicy if agent.image else QRDQNPolicy
            policy = policy_cls(net_arch=hidden, n_quantiles=agent.n_quantiles, **common)
            net_q = lambda t: policy.quantile_net(t).mean(dim=1)  # noqa: E731
        else:
            policy = (CnnPolicy if agent.image else DQNPolicy)(net_arch=hidden, **common)
            net_q = policy.q_net
        policy.load_state_dict(agent.state_dict, strict=True)
        policy.set_training_mode(False)
        with torch.no_grad():
            theirs = {"per_action": net_q(x)}
        mine = {"per_action": ours[0]}
        our_action = ours[2].numpy()
    sb3_action, _ = policy.predict(np.asarray(states, dtype=np.float32), deterministic=True)
    errors = {}
    for key, want in theirs.items():
        got = mine[key].double()
        want = want.double()
        errors[key] = float((got - want).abs().max()) if len(x) else 0.0
        rel = ((got - want).abs() / want.abs().clamp(min=1.0)).max() if len(x) else 0.0
        if not float(rel) <= 1e-5:
            raise ArtifactError(
                f"parity with SB3 failed: {key} differs by {errors[key]:.3g} (relative "
                f"{float(rel):.3g} > 1e-5)"
            )
    mismatches = int((np.asarray(sb3_action) != our_action).sum())
    if mismatches:
        raise ArtifactError(f"parity with SB3 failed: {mismatches} of {len(x)} actions differ")
    return {"n_states": len(x), "action_mismatches": 0, "max_abs_error": errors}


# --- finetune ---------------------------------------------------------------------------


def to_q_network_state(agent: Sb3Agent) -> tuple[dict[str, torch.Tensor], tuple[int, ...]]:
    """The agent's online weights in :class:`~uaq_monitor.train.networks.QNetwork`'s layout
    (torso ``Flatten, Linear, ReLU, ...`` then ``head``), and its hidden sizes.

    Only DQN / QR-DQN with ReLU (our trainer's network) can be finetuned."""
    if agent.kind not in PREFIX:
        raise ArtifactError(
            f"{agent.path}: only DQN / QR-DQN agents can be finetuned with eq. 7, "
            f"not {agent.algorithm}"
        )
    if agent.image:
        raise ArtifactError(
            f"{agent.path}: finetuning a CnnPolicy agent with eq. 7 is not written yet; "
            "`uaq import sb3` guards it as it is, or train with `uaq train` on the Atari pipeline"
        )
    if agent.activation != "ReLU":
        raise ArtifactError(
            f"{agent.path}: finetuning needs ReLU layers (our trainer's network), "
            f"got {agent.activation}"
        )
    net = build_network(agent).net
    linears = [m for m in net if isinstance(m, nn.Linear)]
    state: dict[str, torch.Tensor] = {}
    for i, m in enumerate(linears[:-1]):
        state[f"torso.{2 * i + 1}.weight"] = m.weight.detach().clone()
        state[f"torso.{2 * i + 1}.bias"] = m.bias.detach().clone()
    state["head.weight"] = linears[-1].weight.detach().clone()
    state["head.bias"] = linears[-1].bias.detach().clone()
    return state, tuple(m.out_features for m in linears[:-1])

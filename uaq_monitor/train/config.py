"""Training configuration: one dataclass, its presets, and the paper's defaults.

Defaults are the paper's Table 3 (CartPole column), which follows the RL Baselines3 Zoo
configuration of Stable-Baselines3; steps are counted the way SB3 counts them (see
:mod:`uaq_monitor.train.trainer`).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

from uaq_monitor.envs import is_atari
from uaq_monitor.envs import peers as _peers
from uaq_monitor.errors import ConfigError

Q_KINDS = ("dqn", "qrdqn", "ensemble")
TD_LOSSES = ("huber", "squared")
NETS = ("auto", "mlp", "nature_cnn")
OOD_SOURCES = ("auto", "gaussian", "uniform", "anchored", "mixed", "box", "noise_square", "chain",
               "none")  # fmt: skip
#: Where the noise square of the 'noise_square' source goes: anywhere (the paper's default) or
#: at a fixed place (the paper's Table 7).
NOISE_LOCATIONS = ("random", "upper-left", "upper-right", "lower-left", "lower-right", "middle")


@dataclass
class TrainConfig:
    """Everything a training run depends on. Two runs with equal configs give equal weights."""

    env_id: str = "uaq/Chain-v0"
    """gymnasium env id (the package's own envs are registered on import of the trainer)."""
    algo: str = "energy-dqn"
    """Name of the preset this config came from (informational; q_kind and reg_weight rule)."""
    q_kind: str = "dqn"
    """Q-head: 'dqn' (expected values), 'qrdqn' (quantiles) or 'ensemble' (bootstrapped)."""
    total_steps: int = 100_000
    """Environment steps of the run (SB3's total_timesteps)."""
    seed: int = 0
    """Seeds torch, numpy, the env and its action space."""

    # --- Table 3 (CartPole) ---
    buffer_size: int = 100_000
    """Replay capacity in transitions."""
    learning_rate: float = 2.3e-3
    """Adam learning rate (constant)."""
    batch_size: int = 64
    """Replay transitions per gradient step."""
    learning_starts: int = 1000
    """Env steps of uniform random actions before the first gradient step."""
    target_update_interval: int = 10
    """Env steps between copies of the online network into the target network."""
    train_freq: int = 256
    """Env steps between training phases."""
    gradient_steps: int = 128
    """Gradient steps in each training phase."""
    exploration_fraction: float = 0.16
    """Fraction of total_steps over which epsilon decays linearly."""
    exploration_initial_eps: float = 1.0
    """Epsilon at step 0."""
    exploration_final_eps: float = 0.04
    """Epsilon after the decay."""
    gamma: float = 0.99
    """Discount factor."""
    td_loss: str = "huber"
    """TD loss of the DQN head: 'huber' (SB3's smooth L1) or 'squared' (eq. 6)."""
    double_dqn: bool = False
    """Select the next action with the online network (double DQN)."""
    max_grad_norm: float | None = 10.0
    """Gradient-norm clip (SB3 DQN: 10; sb3-contrib QR-DQN: none)."""
    adam_eps: float = 1e-8
    """Adam epsilon (sb3-contrib QR-DQN uses 0.01 / batch_size)."""

    # --- network ---
    net: str = "auto"
    """'mlp', 'nature_cnn', or 'auto' (CNN for image observations, MLP otherwise)."""
    hidden_sizes: tuple[int, ...] = (256, 256)
    """MLP hidden layer widths (Table 3 footnotes 5 and 6)."""
    n_quantiles: int = 25
    """Quantiles of the QR-DQN head (Table 3 footnote 6)."""
    init_weights: str | None = None
    """safetensors file of the online network's starting weights (finetuning an imported
    agent, see ``uaq finetune``); None = torch's initialisation from ``seed``."""

    # --- energy regularisation (eq. 7) ---
    reg_weight: float = 0.0
    """lambda of eq. 7; 0 turns the regulariser off (vanilla DQN / QR-DQN)."""
    e_out: float = 0.0
    """Energy margin E_out of eq. 7: OOD training energies are pushed below it."""
    ood_source: str = "auto"
    """Training OOD states: 'gaussian', 'uniform' (same std), 'anchored' (replay states with
    a random subset of dimensions replaced by the Gaussian noise or scaled), 'mixed' (half
    'gaussian', half 'anchored'), 'box', 'noise_square', 'chain', 'none' or 'auto'
    (``uaq_monitor.train.ood``)."""
    ood_fraction: float = 1.0
    """OOD states per gradient step as a fraction of the replay batch (1 = as many)."""
    ood_std: tuple[float, ...] | None = None
    """Per-dimension std of the 'gaussian' source (CartPole: the paper's 2, 5, 0.2, 5)."""
    noise_alpha: float = 0.25
    """'noise_square': the square's side is drawn from [alpha * W, W]."""
    noise_kind: str = "uniform"
    """'noise_square': 'uniform' in [0, 255] or 'gaussian' (N(0, 1) on the [0, 1] image)."""
    noise_location: str = "random"
    """'noise_square': where the square goes, 'random' or fixed: 'upper-left', 'upper-right',
    'lower-left', 'lower-right', 'middle' (the paper's Table 7)."""

    # --- ensemble baseline (Bootstrapped DQN with randomized prior functions) ---
    n_heads: int = 10
    """Ensemble members."""
    prior_scale: float = 10.0
    """beta: weight of each member's fixed random prior network."""
    bootstrap_prob: float = 0.9
    """Probability that a transition trains a given member (bootstrap mask)."""

    # --- evaluation and logging ---
    eval_episodes: int = 10
    """Greedy episodes for the final return and the in-distribution evaluation states."""
    select_every: int = 0
    """Env steps between greedy evaluations of the online network on ``select_episodes``
    episodes (seeds from ``SELECT_SEED_OFFSET`` + seed, apart from the final evaluation's):
    the weights with the best mean return are the ones kept and exported, as SB3's
    EvalCallback keeps its best model (a DQN's last weights are not always its best); the
    checkpoint's ``extra`` says which step won. 0 = the last weights."""
    select_episodes: int = 5
    """Greedy episodes of each ``select_every`` evaluation."""
    log_interval: int = 1000
    """Env steps between rows of the metrics log."""
    torch_threads: int = 1
    """torch intra-op threads (small MLPs run fastest on one)."""
    device: str = "cpu"
    """torch device of the networks and the gradient steps ('cpu', 'cuda', 'cuda:1', ...)."""
    checkpoint_every: int = 0
    """Env steps between resume states in ``<out_dir>/resume`` (``--resume`` continues from
    the last one); 0 = none."""

    extra: dict[str, Any] = field(default_factory=dict)
    """Free-form notes carried into the checkpoint (never read by the trainer)."""

    def __post_init__(self) -> None:
        self.hidden_sizes = tuple(int(h) for h in self.hidden_sizes)
        if self.ood_std is not None:
            self.ood_std = tuple(float(s) for s in self.ood_std)
        self.validate()

    def validate(self) -> None:
        """Raise :class:`ConfigError` naming the first field out of its allowed range."""
        choices = {
            "q_kind": Q_KINDS,
            "td_loss": TD_LOSSES,
            "net": NETS,
            "ood_source": OOD_SOURCES,
            "noise_kind": ("uniform", "gaussian"),
            "noise_location": NOISE_LOCATIONS,
        }
        for name, allowed in choices.items():
            if getattr(self, name) not in allowed:
                raise ConfigError(f"{name} must be one of {allowed}, got {getattr(self, name)!r}")
        positive = (
            "total_steps",
            "buffer_size",
            "batch_size",
            "train_freq",
            "gradient_steps",
            "target_update_interval",
            "n_quantiles",
            "n_heads",
            "eval_episodes",
            "select_episodes",
            "log_interval",
            "torch_threads",
        )
        for name in positive:
            if int(getattr(self, name)) < 1:
                raise ConfigError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.checkpoint_every < 0:
            raise ConfigError(f"checkpoint_every must be >= 0, got {self.checkpoint_every}")
        if self.select_every < 0:
            raise ConfigError(f"select_every must be >= 0, got {self.select_every}")
        if self.select_every and self.checkpoint_every:
            raise ConfigError("select_every cannot be combined with checkpoint_every: the "
                              "selected weights are not part of the resume state")  # fmt: skip
        if self.device.split(":")[0] not in ("cpu", "cuda", "mps"):
            raise ConfigError(f"device must be 'cpu', 'cuda[:N]' or 'mps', got {self.device!r}")
        if self.learning_starts < 0:
            raise ConfigError(f"learning_starts must be >= 0, got {self.learning_starts}")
        if not 0.0 < self.gamma <= 1.0:
            raise ConfigError(f"gamma must be in (0, 1], got {self.gamma}")
        if self.reg_weight < 0:
            raise ConfigError(f"reg_weight (lambda) must be >= 0, got {self.reg_weight}")
        if not 0.0 <= self.exploration_fraction <= 1.0:
            raise ConfigError(
                f"exploration_fraction must be in [0, 1], got {self.exploration_fraction}"
            )
        if not 0.0 < self.bootstrap_prob <= 1.0:
            raise ConfigError(f"bootstrap_prob must be in (0, 1], got {self.bootstrap_prob}")
        if not 0.0 < self.noise_alpha <= 1.0:
            raise ConfigError(f"noise_alpha must be in (0, 1], got {self.noise_alpha}")
        if not 0.0 < self.ood_fraction <= 1.0:
            raise ConfigError(f"ood_fraction must be in (0, 1], got {self.ood_fraction}")
        if not self.hidden_sizes or min(self.hidden_sizes) < 1:
            raise ConfigError(f"hidden_sizes must be positive widths, got {self.hidden_sizes}")
        if self.q_kind == "ensemble" and self.reg_weight > 0:
            raise ConfigError("the ensemble baseline is trained without energy regularisation")

    #: Fields that say how a run is executed, not what it computes: a run may resume under
    #: other values of these.
    MECHANICS = ("device", "torch_threads", "checkpoint_every", "log_interval", "extra")

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["hidden_sizes"] = list(self.hidden_sizes)
        d["ood_std"] = None if self.ood_std is None else list(self.ood_std)
        return d

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> TrainConfig:
        """Build from a dict (e.g. a checkpoint's config.json); unknown keys are an error."""
        check_fields(data)
        kwargs = dict(data)
        if kwargs.get("hidden_sizes") is not None:
            kwargs["hidden_sizes"] = tuple(kwargs["hidden_sizes"])
        if kwargs.get("ood_std") is not None:
            kwargs["ood_std"] = tuple(kwargs["ood_std"])
        return cls(**kwargs)


def _is_int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _is_float(v: Any) -> bool:
    return (isinstance(v, (int, float)) and not isinstance(v, bool)) and v == v


#: What each field's annotation admits: the checker and the words for the error.
_TYPES: dict[str, tuple[Any, str]] = {
    "int": (_is_int, "an integer"),
    "float": (_is_float, "a number"),
    "bool": (lambda v: isinstance(v, bool), "true or false"),
    "str": (lambda v: isinstance(v, str), "a string"),
    "str | None": (lambda v: v is None or isinstance(v, str), "a string or null"),
    "float | None": (lambda v: v is None or _is_float(v), "a number or null"),
    "tuple[int, ...]": (lambda v: isinstance(v, (list, tuple)) and all(map(_is_int, v)),
                        "a JSON list of integers, e.g. [64,64]"),
    "tuple[float, ...] | None": (
        lambda v: v is None or (isinstance(v, (list, tuple)) and all(map(_is_float, v))),
        "a JSON list of numbers, e.g. [2.0,5.0], or null"),
    "dict[str, Any]": (lambda v: isinstance(v, dict), "a JSON object"),
}  # fmt: skip


def check_types(values: dict[str, Any]) -> None:
    """Raise :class:`ConfigError` naming the first field whose value does not have the
    field's type (``--set`` values are JSON: ``--set batch_size=64``,
    ``--set "hidden_sizes=[64,64]"``, ``--set double_dqn=true``)."""
    types = {f.name: str(f.type) for f in dataclasses.fields(TrainConfig)}
    for name, value in values.items():
        check, words = _TYPES.get(types.get(name, ""), (lambda v: True, ""))
        if not check(value):
            raise ConfigError(f"{name} must be {words}, got {value!r} ({types[name]})")


def check_fields(names) -> None:
    """Raise :class:`ConfigError` naming the valid fields if ``names`` holds an unknown one."""
    known = {f.name for f in dataclasses.fields(TrainConfig)}
    unknown = sorted(set(names) - known)
    if unknown:
        raise ConfigError(f"unknown config fields {unknown}; known: {', '.join(sorted(known))}")


#: The paper's methods. Ours = energy regularisation, lambda 0.01 (DQN) / 0.001 (QR-DQN), E_out 0.
ALGORITHMS: dict[str, dict[str, Any]] = {
    "dqn": {"q_kind": "dqn", "reg_weight": 0.0},
    "energy-dqn": {"q_kind": "dqn", "reg_weight": 0.01, "e_out": 0.0},
    "qrdqn": {"q_kind": "qrdqn", "reg_weight": 0.0},
    "energy-qrdqn": {"q_kind": "qrdqn", "reg_weight": 0.001, "e_out": 0.0},
    "ensemble": {"q_kind": "ensemble", "reg_weight": 0.0},
}

# sb3-contrib's QR-DQN differs from SB3's DQN in two optimiser details: no gradient clip, and
# Adam's eps = 0.01 / batch_size (set in preset(), after the overrides).
_QRDQN_OPTIM = {"max_grad_norm": None}

#: Per-env settings on top of the Table 3 defaults.
ENV_PRESETS: dict[str, dict[str, Any]] = {
    # The paper's CartPole training OOD states (Appendix F, footnote 9).
    "CartPole-v0": {"ood_source": "gaussian", "ood_std": (2.0, 5.0, 0.2, 5.0)},
    "CartPole-v1": {"ood_source": "gaussian", "ood_std": (2.0, 5.0, 0.2, 5.0)},
    # Seconds on a laptop: the default `uaq train` run.
    "uaq/Chain-v0": {"ood_source": "chain", "total_steps": 10_000},
    # The RL Baselines3 Zoo's DQN hyperparameters (hyperparams/dqn.yml; "gradient_steps: -1"
    # is one gradient step per env step, i.e. train_freq; the zoo's default MLP is [64, 64]).
    # Acrobot-v1: none. The zoo's (lr 2.5e-4, batch 512, train_freq 16, gradient_steps 4,
    # target every 5000, [64, 64], 150k steps) left our energy-DQN at -500 (seed 0); a user
    # reported -78 with Table 3's CartPole settings: it keeps those, and `uaq train` says so.
    "LunarLander-v3": {
        "total_steps": 150_000, "learning_rate": 8.8e-4, "batch_size": 32,
        "buffer_size": 1_000_000, "learning_starts": 0, "gamma": 0.99,
        "target_update_interval": 10_000, "train_freq": 16, "gradient_steps": 16,
        "exploration_fraction": 0.2, "exploration_final_eps": 0.1, "hidden_sizes": (256, 256),
    },
    "MountainCar-v0": {
        "total_steps": 120_000, "learning_rate": 4e-3, "batch_size": 128,
        "buffer_size": 10_000, "learning_starts": 1000, "gamma": 0.98,
        "target_update_interval": 5000, "train_freq": 16, "gradient_steps": 8,
        "exploration_fraction": 0.2, "exploration_final_eps": 0.07, "hidden_sizes": (256, 256),
    },
}  # fmt: skip
ENV_PRESETS["LunarLander-v2"] = ENV_PRESETS["LunarLander-v3"]
# DEXTER's noisy CartPoles (uaq_monitor.envs.peers): CartPole's settings
ENV_PRESETS.update({_peers.env_id(kind, level): ENV_PRESETS["CartPole-v1"]
                    for kind, levels in _peers.STRENGTHS.items() for level in levels})  # fmt: skip


def preset_source(env_id: str) -> str:
    """Which hyperparameters :func:`preset` uses for ``env_id``, in words (``uaq train``
    prints it)."""
    if is_atari(env_id):
        return "the paper's Table 3 Atari settings"
    if ENV_PRESETS.get(env_id) == ENV_PRESETS["CartPole-v1"]:
        return "the paper's Table 3 CartPole settings"
    if env_id == "uaq/Chain-v0":
        return "the chain world's preset"
    if env_id in ENV_PRESETS:
        return f"the {env_id} preset (the RL Baselines3 Zoo's DQN hyperparameters)"
    return (f"the paper's Table 3 CartPole settings: {env_id} has no preset of its own; "
            "set its hyperparameters with --set")  # fmt: skip


#: Table 3, Atari columns (image observations, Nature CNN).
ATARI_PRESET: dict[str, Any] = {
    "buffer_size": 10_000,
    "learning_rate": 1e-4,
    "batch_size": 32,
    "learning_starts": 100_000,
    "target_update_interval": 1000,
    "train_freq": 4,
    "gradient_steps": 1,
    "exploration_fraction": 0.1,
    "exploration_final_eps": 0.01,
    "total_steps": 10_000_000,
    "net": "nature_cnn",
    "ood_source": "noise_square",
}


def preset(algo: str, env_id: str = "uaq/Chain-v0", **overrides: Any) -> TrainConfig:
    """The paper's configuration of ``algo`` on ``env_id``, with ``overrides`` applied last.

    >>> preset("energy-dqn", "CartPole-v0").reg_weight
    0.01
    """
    if algo not in ALGORITHMS:
        raise ConfigError(f"unknown algorithm {algo!r}; known: {sorted(ALGORITHMS)}")
    check_fields(overrides)
    check_types(overrides)
    values: dict[str, Any] = {"env_id": env_id, "algo": algo}
    if is_atari(env_id):
        values.update(ATARI_PRESET)
    values.update(ENV_PRESETS.get(env_id, {}))
    values.update(ALGORITHMS[algo])
    if values["q_kind"] == "qrdqn":
        values.update(_QRDQN_OPTIM)
        if is_atari(env_id):
            values.update({"n_quantiles": 200, "exploration_fraction": 0.025})
    values.update(overrides)
    if values["q_kind"] == "qrdqn" and "adam_eps" not in overrides:
        # sb3-contrib's rule, on the batch size the run uses
        values["adam_eps"] = 0.01 / values.get("batch_size", TrainConfig.batch_size)
    return TrainConfig(**values)

"""Environments and OOD state sets.

``register_envs()`` registers the chain world with gymnasium (imported lazily, so the numpy-only
OOD state sets in :mod:`uaq_monitor.envs.ood_states` stay usable without gymnasium).
``make_env()`` is the one place an env is built from an id: an unknown id or a missing
gymnasium extra becomes a one-line error. Atari ids get the preprocessing of
:mod:`uaq_monitor.envs.atari` (the training or the evaluation variant).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import numpy as np

CHAIN_ENV_ID = "uaq/Chain-v0"


def register_envs() -> None:
    """Register the package's gymnasium envs; safe to call more than once."""
    from uaq_monitor.errors import require

    gym = require("gymnasium", "train")
    if CHAIN_ENV_ID not in gym.registry:
        gym.register(
            id=CHAIN_ENV_ID,
            entry_point="uaq_monitor.envs.chain:ChainEnv",
            max_episode_steps=50,
            reward_threshold=1.0,  # every episode ends at an end of the chain with reward 1
        )
    from uaq_monitor.envs import peers

    peers.register()


def wrapper_rng(seed: int | None, stream: str) -> np.random.Generator:
    """A wrapper's own random stream from ``seed`` (None: fresh entropy), named ``stream``:
    independent of the env's ``np_random``, which gymnasium seeds from the same seed, and of
    every other wrapper's (a wrapper drawing from ``default_rng(seed)`` would replay the
    env's own draws, e.g. LunarLander's engine dispersion, and those of a wrapper stacked on
    it given the same seed)."""
    import zlib

    import numpy as np

    return np.random.default_rng(None if seed is None else [int(seed), zlib.crc32(stream.encode())])


def episode_rng(rng: np.random.Generator, seed: int | None, stream: str) -> np.random.Generator:
    """A wrapper's random stream for the episode that ``reset(seed=seed)`` starts: drawn afresh
    from ``seed`` where one is given (:func:`wrapper_rng`), else ``rng`` continued. An
    episode's noise then follows its seed, not the env's history: episodes played one by
    one, side by side or on a reused env are the same episodes (a calibration's rows on envs
    built alike draw their own)."""
    return rng if seed is None else wrapper_rng(seed, stream)


def is_atari(env_id: str) -> bool:
    """True for ALE ids (``ALE/Pong-v5``, ``PongNoFrameskip-v4``)."""
    return env_id.startswith("ALE/") or "NoFrameskip" in env_id


def make_env(env_id: str, *, training: bool = False, raw: bool = False, **kwargs):
    """``gymnasium.make(env_id, **kwargs)`` with the package's envs registered.

    Atari ids (:func:`is_atari`) are preprocessed: ``training=True`` gives
    :func:`~uaq_monitor.envs.atari.make_train_env`, otherwise
    :func:`~uaq_monitor.envs.atari.make_eval_env`; ``raw=True`` skips the preprocessing.

    Raises :class:`~uaq_monitor.errors.ConfigError` for an id gymnasium does not know, and
    :class:`~uaq_monitor.errors.DependencyNotInstalled` naming the gymnasium extra when the env
    needs one that is not installed (Box2D, MuJoCo, ...).
    """
    from uaq_monitor.errors import ConfigError, DependencyNotInstalled, require

    gym = require("gymnasium", "train")
    register_envs()
    if is_atari(env_id) and not raw:
        from uaq_monitor.envs import atari

        build = atari.make_train_env if training else atari.make_eval_env
        return build(env_id, **kwargs)
    if is_atari(env_id):
        from uaq_monitor.envs.atari import register_atari

        register_atari()
    try:
        return gym.make(env_id, **kwargs)
    except gym.error.DependencyNotInstalled as exc:
        module = getattr(exc, "name", None) or str(exc).split(" ")[0]
        raise DependencyNotInstalled(
            f"{module} (needed by {env_id})", _gymnasium_extra(env_id), package="gymnasium"
        ) from exc
    except gym.error.Error as exc:  # NameNotFound, VersionNotFound, NamespaceNotFound, ...
        raise ConfigError(f"unknown env id {env_id!r}: {exc}") from exc


def _gymnasium_extra(env_id: str) -> str:
    """The pip extra that installs an env's dependencies, as gymnasium names them."""
    from gymnasium.envs.registration import registry

    spec = registry.get(env_id)
    entry = str(getattr(spec, "entry_point", "") or "")
    for family, extra in (("box2d", "box2d"), ("mujoco", "mujoco"), ("toy_text", "toy-text")):
        if f".{family}" in entry:
            return extra
    return "all"

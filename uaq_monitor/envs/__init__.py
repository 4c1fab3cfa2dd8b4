"""Environments and OOD state sets.

``register_envs()`` registers the chain world with gymnasium (imported lazily, so the numpy-only
OOD state sets in :mod:`uaq_monitor.envs.ood_states` stay usable without gymnasium).
"""

from __future__ import annotations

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
        )

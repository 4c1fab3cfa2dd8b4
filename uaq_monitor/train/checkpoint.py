"""Checkpoints: ``weights.safetensors`` (online network) + ``config.json``.

Loading reads tensors with safetensors and JSON with the json module: nothing is unpickled.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file

from uaq_monitor import __version__
from uaq_monitor.artifact import SCORE_DIRECTION
from uaq_monitor.errors import ArtifactError
from uaq_monitor.train.config import TrainConfig
from uaq_monitor.train.networks import build_q_network, input_dtype
from uaq_monitor.versioned import read_versioned

FORMAT = "uaq-checkpoint"
FORMAT_VERSION = 1
WEIGHTS = "weights.safetensors"
CONFIG = "config.json"


def bounds(x) -> list | None:
    if x is None:
        return None
    # JSON has no infinity: write None for unbounded dimensions.
    flat = np.asarray(x, dtype=np.float64).ravel()
    return [float(v) if np.isfinite(v) else None for v in flat]


def save_checkpoint(result, out_dir: Path, *, space, n_actions: int) -> None:
    """Write the result's network and the metadata needed to rebuild and evaluate it."""
    out_dir.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().contiguous().clone() for k, v in result.q_net.state_dict().items()}
    save_file(state, str(out_dir / WEIGHTS))
    digest = hashlib.sha256((out_dir / WEIGHTS).read_bytes()).hexdigest()
    meta: dict[str, Any] = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "package_version": __version__,
        "torch_version": torch.__version__,
        "config": result.config.to_dict(),
        "observation": {
            "shape": list(space.shape),
            "dtype": str(input_dtype(space.dtype)),
            "low": bounds(getattr(space, "low", None)),
            "high": bounds(getattr(space, "high", None)),
        },
        "n_actions": int(n_actions),
        "training_steps": result.config.total_steps,
        "n_updates": result.n_updates,
        "train_time_s": result.train_time_s,
        "eval_return": result.eval_return,
        "eval_returns": result.evaluation.returns,
        "eval_seeds": result.evaluation.seeds,
        "weights_sha256": digest,
        "score_direction": SCORE_DIRECTION,
    }
    (out_dir / CONFIG).write_text(json.dumps(meta, indent=2, sort_keys=True), encoding="utf-8")


def load_checkpoint(path: str | Path) -> tuple[TrainConfig, torch.nn.Module, dict[str, Any]]:
    """Rebuild ``(config, q_net, metadata)`` from a checkpoint directory.

    Raises :class:`ArtifactError` for a missing, corrupt or foreign checkpoint.
    """
    d = Path(path)
    cfg_file, w_file = d / CONFIG, d / WEIGHTS
    if not cfg_file.is_file() or not w_file.is_file():
        raise ArtifactError(f"{d} is not a checkpoint: expected {CONFIG} and {WEIGHTS} in it")
    meta = read_versioned(cfg_file, format=FORMAT, version=FORMAT_VERSION, error=ArtifactError)
    digest = hashlib.sha256(w_file.read_bytes()).hexdigest()
    if digest != meta.get("weights_sha256"):
        raise ArtifactError(f"{w_file} does not match the SHA-256 recorded in {cfg_file}")
    try:
        config = TrainConfig.from_dict(meta["config"])
        obs = meta["observation"]
        q_net = build_q_network(
            config, tuple(obs["shape"]), np.dtype(obs["dtype"]), int(meta["n_actions"])
        )
        state = load_file(str(w_file))
        q_net.load_state_dict(state, strict=True)
    except (KeyError, TypeError, ValueError, RuntimeError, SafetensorError) as exc:
        raise ArtifactError(f"cannot rebuild the network from {d}: {exc}") from exc
    q_net.eval()
    return config, q_net, meta

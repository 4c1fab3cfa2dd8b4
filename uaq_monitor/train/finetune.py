"""Retrofit eq. 7 onto an agent trained elsewhere: continue training an imported SB3 DQN /
QR-DQN with the energy regulariser, then export it (``uaq finetune``).

The online network starts from the zip's weights (rebuilt by :mod:`uaq_monitor.train.sb3`,
nothing unpickled); the target network starts as its copy; the replay buffer starts empty.
Hyperparameters come from the zip where it records them readably (learning rate, batch size,
gamma, buffer size, learning starts, target update interval, gradient steps, final epsilon,
gradient clip, quantiles, Adam's eps), the env's preset otherwise (SB3 pickles ``train_freq``,
so it is the preset's). Exploration stays at the zip's final epsilon: the agent is trained.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from safetensors.torch import save_file

from uaq_monitor.errors import ConfigError
from uaq_monitor.train.config import preset
from uaq_monitor.train.export import export_onnx
from uaq_monitor.train.sb3 import read_sb3_zip, to_q_network_state
from uaq_monitor.train.trainer import TrainResult, train

INIT_WEIGHTS = "init.safetensors"


def finetune_run_dir(zip_path: str | Path, seed: int) -> Path:
    """Where :func:`finetune_sb3` writes its checkpoint by default (the working folder's
    ``runs/``)."""
    return Path("runs") / f"finetune-{Path(zip_path).stem}-s{seed}"


def finetune_sb3(
    zip_path: str | Path,
    env_id: str,
    steps: int,
    out: str | Path,
    *,
    checkpoint: str | Path | None = None,
    seed: int = 0,
    reg_weight: float | None = None,
    e_out: float | None = None,
    overrides: dict[str, Any] | None = None,
    progress: bool = False,
) -> tuple[TrainResult, dict[str, Any]]:
    """Finetune the zip's agent for ``steps`` env steps with eq. 7 and export it to ``out``.

    ``reg_weight`` / ``e_out`` default to the paper's (lambda 0.01 for DQN, 0.001 for
    QR-DQN; E_out 0); ``overrides`` set any other :class:`TrainConfig` field. The checkpoint
    goes to ``checkpoint`` (default ``runs/finetune-<zip name>-s<seed>``). Returns the
    training result and the exported metadata.
    """
    agent = read_sb3_zip(zip_path, env_id)
    state, hidden = to_q_network_state(agent)
    algo = "energy-dqn" if agent.kind == "dqn" else "energy-qrdqn"
    values: dict[str, Any] = dict(agent.hyperparameters())
    values.update(hidden_sizes=hidden, total_steps=int(steps))
    if agent.kind == "qrdqn":
        values["n_quantiles"] = agent.n_quantiles
        eps = ((agent.data.get("policy_kwargs") or {}).get("optimizer_kwargs") or {}).get("eps")
        if isinstance(eps, (int, float)):
            values["adam_eps"] = float(eps)
    if "exploration_final_eps" in values:
        values["exploration_initial_eps"] = values["exploration_final_eps"]
    for key, value in (("reg_weight", reg_weight), ("e_out", e_out)):
        if value is not None:
            values[key] = value
    values.update(overrides or {})
    ckpt = Path(checkpoint or finetune_run_dir(zip_path, seed))
    ckpt.mkdir(parents=True, exist_ok=True)
    save_file(state, str(ckpt / INIT_WEIGHTS))
    values["init_weights"] = str(ckpt / INIT_WEIGHTS)
    values["extra"] = {
        "source": {
            "kind": "stable-baselines3",
            "file": agent.path.name,
            "sha256": agent.sha256,
            "sb3_version": agent.sb3_version,
            "finetuned": True,
        }
    }
    try:
        config = preset(algo, env_id, seed=seed, **values)
    except TypeError as exc:
        raise ConfigError(str(exc)) from exc
    result = train(config, ckpt, progress=progress)
    return result, export_onnx(ckpt, out)

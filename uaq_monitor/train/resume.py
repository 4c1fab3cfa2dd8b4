"""The whole state of a training run, so that a run cut off continues where it stopped.

Every ``checkpoint_every`` env steps the trainer writes ``<out_dir>/resume/``:

* ``state.safetensors``: online and target networks, Adam's moments, torch's RNG state;
* ``replay.npz``: the replay buffer's arrays (uncompressed: frames do not compress fast);
* ``state.json``: the step, counters, numpy's RNG state, the buffer's pointers and the config.

Nothing is pickled. The folder is written next to the old one and renamed into place, so a
run killed while writing keeps its previous state. What is not saved is the emulator: a resumed
run resets its env (seed ``config.seed + step``), so the episode that was running when the run
stopped is dropped, and a resumed run is not bit-identical to an uninterrupted one.
"""

from __future__ import annotations

import json
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors.torch import load_file, save_file

from uaq_monitor.errors import ArtifactError
from uaq_monitor.versioned import read_versioned

FORMAT = "uaq-resume"
FORMAT_VERSION = 1
DIR = "resume"


@dataclass
class Counters:
    """The loop's scalars at the end of env step ``step``."""

    step: int = 0
    episodes: int = 0
    n_updates: int = 0
    dirty: bool = False
    head: int = 0
    train_time_s: float = 0.0
    recent_returns: tuple[float, ...] = ()


def has_state(out_dir: Path) -> bool:
    return (out_dir / DIR / "state.json").is_file()


def save_state(
    out_dir: Path,
    *,
    config: dict[str, Any],
    counters: Counters,
    q_net: torch.nn.Module,
    target_net: torch.nn.Module,
    optimizer: torch.optim.Optimizer,
    buffer,
    rng: np.random.Generator,
) -> None:
    """Write the run's state to ``out_dir/resume`` (atomically, by renaming a new folder)."""
    tmp, final = out_dir / (DIR + ".tmp"), out_dir / DIR
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    tensors = {f"online.{k}": v for k, v in q_net.state_dict().items()}
    tensors |= {f"target.{k}": v for k, v in target_net.state_dict().items()}
    opt = optimizer.state_dict()
    for idx, slots in opt["state"].items():
        for name, value in slots.items():
            tensors[f"adam.{idx}.{name}"] = torch.as_tensor(value)
    tensors["torch_rng"] = torch.get_rng_state()
    save_file({k: v.detach().cpu().contiguous() for k, v in tensors.items()},
              str(tmp / "state.safetensors"))  # fmt: skip
    arrays, position = buffer.state()
    np.savez(tmp / "replay.npz", **arrays)
    meta = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "config": config,
        "counters": {**counters.__dict__, "recent_returns": list(counters.recent_returns)},
        "numpy_rng": rng.bit_generator.state,
        "buffer": position,
        "adam_param_groups": opt["param_groups"],
    }
    (tmp / "state.json").write_text(json.dumps(meta), encoding="utf-8")
    old = out_dir / (DIR + ".old")
    shutil.rmtree(old, ignore_errors=True)
    if final.exists():
        final.rename(old)
    tmp.rename(final)
    shutil.rmtree(old, ignore_errors=True)


def load_state(
    out_dir: Path,
    *,
    config: dict[str, Any],
    defaults: dict[str, Any],
    q_net: torch.nn.Module,
    target_net: torch.nn.Module,
    optimizer: torch.optim.Optimizer,
    buffer,
    rng: np.random.Generator,
) -> Counters:
    """Restore what :func:`save_state` wrote into the given objects; return the counters.

    Raises :class:`ArtifactError` if the state belongs to a different config (resuming it
    would silently mix two runs) or is unreadable. A field the saved config lacks (added to
    the config after the state was written) counts as its value in ``defaults``: a new field's
    default keeps the old behaviour.
    """
    d = out_dir / DIR
    meta = read_versioned(d / "state.json", format=FORMAT, version=FORMAT_VERSION,
                          error=ArtifactError)  # fmt: skip
    saved = {**{k: v for k, v in defaults.items() if k in config}, **meta.get("config", {})}
    if saved != config:
        changed = sorted(k for k in set(config) | set(saved) if config.get(k) != saved.get(k))
        raise ArtifactError(
            f"{d} holds a run with a different config ({', '.join(changed)} differ); "
            "use another output folder or start without --resume"
        )
    try:
        tensors = load_file(str(d / "state.safetensors"))
        q_net.load_state_dict(_prefixed(tensors, "online."), strict=True)
        target_net.load_state_dict(_prefixed(tensors, "target."), strict=True)
        state: dict[int, dict[str, torch.Tensor]] = {}
        for key, value in _prefixed(tensors, "adam.").items():
            idx, name = key.split(".", 1)
            state.setdefault(int(idx), {})[name] = value
        optimizer.load_state_dict({"state": state, "param_groups": meta["adam_param_groups"]})
        torch.set_rng_state(tensors["torch_rng"])
        with np.load(d / "replay.npz", allow_pickle=False) as arrays:
            buffer.restore(arrays, meta["buffer"])
        rng.bit_generator.state = meta["numpy_rng"]
        c = meta["counters"]
        return Counters(**{**c, "recent_returns": tuple(c["recent_returns"])})
    except (KeyError, TypeError, ValueError, RuntimeError, OSError) as exc:
        raise ArtifactError(f"cannot resume from {d}: {exc}") from exc


def discard_state(out_dir: Path) -> None:
    """Remove the resume state of a finished run (the final checkpoint replaces it)."""
    shutil.rmtree(out_dir / DIR, ignore_errors=True)


def _prefixed(tensors: dict[str, torch.Tensor], prefix: str) -> dict[str, torch.Tensor]:
    return {k[len(prefix) :]: v for k, v in tensors.items() if k.startswith(prefix)}

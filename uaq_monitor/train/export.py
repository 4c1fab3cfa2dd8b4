"""Export a checkpoint to ONNX with the energy and the greedy action computed in the graph.

Graph (B = dynamic batch axis):

* input ``obs`` float32 [B, *obs_shape]; raw observations, so image scaling (/255) is inside;
* ``q_values`` float32 [B, A] (QR-DQN: mean over quantiles; ensemble: mean over members);
* ``energy`` float32 [B] = logsumexp_a q_values: higher = in-distribution;
* ``action`` int64 [B] = argmax_a q_values;
* ensemble only: ``ensemble_score`` float32 [B] = -Var_k[Q_k(s, a_max)], higher = ID.

The metadata (one JSON document under the key ``uaq_monitor``) is defined in
:mod:`uaq_monitor.artifact`. Export runs ``onnx.checker`` and compares onnxruntime with torch
on in-distribution and random inputs; any output off by more than ``tolerance`` fails.
"""

from __future__ import annotations

import json
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from uaq_monitor.artifact import METADATA_KEY, SCHEMA_VERSION, score_output_for
from uaq_monitor.errors import ArtifactError, require
from uaq_monitor.train.checkpoint import load_checkpoint, package_version
from uaq_monitor.train.networks import EnsembleQNetwork, ensemble_score, q_from_output

PARITY_TOLERANCE = 1e-4


class ExportGraph(nn.Module):
    """The exported computation: network, then energy and action (and the ensemble score)."""

    def __init__(self, q_net: nn.Module) -> None:
        super().__init__()
        self.q_net = q_net
        self.ensemble = isinstance(q_net, EnsembleQNetwork)

    def forward(self, obs: torch.Tensor):
        raw = self.q_net(obs)
        q = raw.mean(dim=1) if self.ensemble else q_from_output(raw)
        outs = (q, torch.logsumexp(q, dim=1), q.argmax(dim=1))
        if self.ensemble:
            outs = (*outs, ensemble_score(raw))
        return outs


def output_names(ensemble: bool) -> list[str]:
    names = ["q_values", "energy", "action"]
    return [*names, "ensemble_score"] if ensemble else names


def build_metadata(config, meta: dict[str, Any], ensemble: bool) -> dict[str, Any]:
    obs = meta["observation"]
    return {
        "schema_version": SCHEMA_VERSION,
        "algorithm": config.algo,
        "q_kind": config.q_kind,
        "env_id": config.env_id,
        "observation": {
            "shape": obs["shape"],
            "dtype": "float32",
            "stored_dtype": obs["dtype"],
            "low": obs["low"],
            "high": obs["high"],
        },
        "n_actions": meta["n_actions"],
        "reg_weight": config.reg_weight,
        "e_out": config.e_out,
        "training_steps": meta["training_steps"],
        "seed": config.seed,
        "eval_return": meta["eval_return"],
        "package_version": package_version(),
        "weights_sha256": meta["weights_sha256"],
        "score_output": score_output_for(ensemble),
        "score_direction": "higher_is_in_distribution",
    }


def export_onnx(
    checkpoint: str | Path,
    out: str | Path,
    *,
    id_states: np.ndarray | None = None,
    tolerance: float = PARITY_TOLERANCE,
    seed: int = 0,
) -> dict[str, Any]:
    """Export ``checkpoint`` to ``out``; returns the metadata written into the file.

    ``id_states`` [n, *obs_shape] are used for the parity check; by default 5 greedy episodes
    of the checkpoint's env. Random inputs are drawn from N(0, 3^2) (images: U[0, 255]).
    """
    onnx = require("onnx", "train")
    ort = require("onnxruntime", "train")
    config, q_net, meta = load_checkpoint(checkpoint)
    ensemble = isinstance(q_net, EnsembleQNetwork)
    shape = tuple(meta["observation"]["shape"])
    graph = ExportGraph(q_net).eval()
    names = output_names(ensemble)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    example = torch.zeros((1, *shape), dtype=torch.float32)
    # The TorchScript exporter (dynamo=False) is deliberate: the dynamo exporter needs the
    # onnxscript package and these graphs use only standard ops. Its deprecation notice is
    # not actionable for our users.
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        torch.onnx.export(
            graph,
            (example,),
            str(out),
            dynamo=False,
            input_names=["obs"],
            output_names=names,
            dynamic_axes={"obs": {0: "batch"}, **{n: {0: "batch"} for n in names}},
            opset_version=17,
        )
    model = onnx.load(str(out))
    metadata = build_metadata(config, meta, ensemble)
    entry = model.metadata_props.add()
    entry.key, entry.value = METADATA_KEY, json.dumps(metadata, sort_keys=True)
    model.doc_string = f"uaq-monitor {metadata['algorithm']} on {metadata['env_id']}"
    onnx.checker.check_model(model, full_check=True)
    onnx.save(model, str(out))

    if id_states is None:
        from uaq_monitor.evaluation.rollouts import rollout
        from uaq_monitor.train.trainer import greedy_policy

        id_states = rollout(greedy_policy(q_net), config.env_id, 5, seed=seed).states
    rng = np.random.default_rng(seed)
    image = meta["observation"]["dtype"] == "uint8"
    random = rng.uniform(0, 255, (512, *shape)) if image else rng.normal(0.0, 3.0, (512, *shape))
    sess = ort.InferenceSession(str(out), providers=["CPUExecutionProvider"])
    for label, x in (("in-distribution", id_states), ("random", random)):
        x = np.asarray(x, dtype=np.float32)
        got = sess.run(names, {"obs": x})
        with torch.no_grad():
            want = [t.numpy() for t in graph(torch.from_numpy(x))]
        for name, g, w in zip(names, got, want, strict=True):
            if name == "action":
                # argmax may differ only where two Q-values tie within the tolerance
                q = want[0]
                top2 = np.sort(q, axis=1)[:, -2:]
                close = (top2[:, 1] - top2[:, 0]) <= tolerance
                bad = (g != w) & ~close
                if bad.any():
                    out.unlink(missing_ok=True)
                    raise ArtifactError(f"export parity failed: action differs on {label} input")
                continue
            err = float(np.max(np.abs(g.astype(np.float64) - w.astype(np.float64))))
            if not err <= tolerance:
                out.unlink(missing_ok=True)
                raise ArtifactError(
                    f"export parity failed: {name} differs by {err:.3g} > {tolerance} "
                    f"on {label} input"
                )
    return metadata

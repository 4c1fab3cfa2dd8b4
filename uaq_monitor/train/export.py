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

import hashlib
import json
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from uaq_monitor import __version__
from uaq_monitor.artifact import METADATA_KEY, SCHEMA_VERSION, SCORE_DIRECTION, score_output_for
from uaq_monitor.errors import ArtifactError, ConfigError, require
from uaq_monitor.train.checkpoint import bounds, load_checkpoint
from uaq_monitor.train.losses import energy
from uaq_monitor.train.networks import (
    EnsembleQNetwork,
    ensemble_score,
    input_dtype,
    q_from_output,
)

#: The float32 export's parity with torch on any output: PARITY_TOLERANCE plus
#: PARITY_RELATIVE of the output's largest magnitude (as ``numpy.allclose``'s atol + rtol).
#: Two float32 implementations of the same graph round differently, in proportion to the
#: values: a LunarLander DQN's Q-values on random inputs reach a few hundred, where they
#: differed by 4e-4 (1e-6 of them) and an absolute 1e-4 refused the export.
PARITY_TOLERANCE = 1e-4
PARITY_RELATIVE = 1e-5
#: ``weights="float16"``: the largest difference allowed between the float16-weight graph and
#: its float32 twin on any output (the action: outside ties within it): HALF_TOLERANCE plus
#: HALF_RELATIVE of the output's largest magnitude (random frames drive
#: a trained Pong network's Q-values past 100, where rounding each weight to float16, a
#: relative error of 2^-11, moves them by a few hundredths). The arithmetic stays float32.
HALF_TOLERANCE = 0.02
HALF_RELATIVE = 1e-3
#: The weights an exported graph can store.
WEIGHT_DTYPES = ("float32", "float16")
#: Initializers with fewer elements than this stay float32 (biases, constants: no size to win).
HALF_MIN_ELEMENTS = 1024


class ExportGraph(nn.Module):
    """The exported computation: network, then energy and action (and the ensemble score)."""

    def __init__(self, q_net: nn.Module) -> None:
        super().__init__()
        self.q_net = q_net
        self.ensemble = isinstance(q_net, EnsembleQNetwork)

    def forward(self, obs: torch.Tensor):
        raw = self.q_net(obs)
        q = q_from_output(raw)  # [B, A]: the mean over quantiles or members
        outs = (q, energy(q), q.argmax(dim=1))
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
        "package_version": __version__,
        "weights_sha256": meta["weights_sha256"],
        "score_output": score_output_for(ensemble),
        "score_direction": SCORE_DIRECTION,
        **({"source": config.extra["source"]} if "source" in config.extra else {}),
    }


def export_onnx(
    checkpoint: str | Path,
    out: str | Path,
    *,
    id_states: np.ndarray | None = None,
    tolerance: float = PARITY_TOLERANCE,
    seed: int = 0,
    weights: str = "float32",
) -> dict[str, Any]:
    """Export ``checkpoint`` to ``out``; returns the metadata written into the file.

    ``id_states`` [n, *obs_shape] are used for the parity check; by default 5 greedy episodes
    of the checkpoint's env. Random inputs are drawn from N(0, 3^2) (images: U[0, 255]).
    ``weights="float16"`` stores the large weights as float16 (:func:`halve_weights`).
    """
    config, q_net, meta = load_checkpoint(checkpoint)
    ensemble = isinstance(q_net, EnsembleQNetwork)
    if id_states is None:
        from uaq_monitor.envs.rollouts import rollout
        from uaq_monitor.train.networks import greedy_policy

        id_states = rollout(greedy_policy(q_net), config.env_id, 5, seed=seed).states
    metadata = build_metadata(config, meta, ensemble)
    write_onnx(
        ExportGraph(q_net),
        output_names(ensemble),
        metadata,
        out,
        id_states=id_states,
        image=meta["observation"]["dtype"] == "uint8",
        tolerance=tolerance,
        seed=seed,
        weights=weights,
    )
    return metadata


def write_onnx(
    graph: nn.Module,
    names: list[str],
    metadata: dict[str, Any],
    out: str | Path,
    *,
    id_states: np.ndarray,
    image: bool = False,
    tolerance: float = PARITY_TOLERANCE,
    seed: int = 0,
    weights: str = "float32",
) -> None:
    """Trace ``graph`` (input ``obs`` [B, *shape] -> ``names``) into ``out`` with ``metadata``.

    Runs ``onnx.checker`` and compares onnxruntime with torch on ``id_states`` and on 512
    random inputs (N(0, 3^2); images U[0, 255]); any output off by more than ``tolerance``
    (the action: any argmax not explained by a tie within the tolerance) removes the file and
    raises :class:`ArtifactError`. ``weights="float16"``: then :func:`halve_weights` on the
    same inputs (``metadata`` gains its ``weights`` record).
    """
    if weights not in WEIGHT_DTYPES:
        raise ConfigError(f"weights must be one of {', '.join(WEIGHT_DTYPES)}, got {weights!r}")
    onnx = require("onnx", "train")
    ort = require("onnxruntime", "train")
    shape = tuple(metadata["observation"]["shape"])
    graph = graph.eval()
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
    entry = model.metadata_props.add()
    entry.key, entry.value = METADATA_KEY, json.dumps(metadata, sort_keys=True)
    model.doc_string = f"uaq-monitor {metadata['algorithm']} on {metadata['env_id']}"
    onnx.checker.check_model(model, full_check=True)
    onnx.save(model, str(out))

    inputs = parity_inputs(id_states, shape, image, seed)
    sess = ort.InferenceSession(str(out), providers=["CPUExecutionProvider"])
    for label, x in inputs.items():
        got = sess.run(names, {"obs": x})
        with torch.no_grad():
            want = [t.numpy() for t in graph(torch.from_numpy(x))]
        try:
            check_parity(names, got, want, tolerance, label, PARITY_RELATIVE)
        except ArtifactError:
            out.unlink(missing_ok=True)
            raise
    if weights == "float16":
        metadata["weights"] = halve_weights(out, inputs)


def parity_inputs(id_states, shape, image: bool, seed: int) -> dict[str, np.ndarray]:
    """The parity check's inputs: the in-distribution states and 512 random ones (N(0, 3^2);
    images U[0, 255]), float32."""
    rng = np.random.default_rng(seed)
    random = rng.uniform(0, 255, (512, *shape)) if image else rng.normal(0.0, 3.0, (512, *shape))
    return {"in-distribution": np.asarray(id_states, np.float32),
            "random": np.asarray(random, np.float32)}  # fmt: skip


def check_parity(names, got, want, tolerance: float, label: str,
                 relative: float = 0.0) -> dict[str, float]:  # fmt: skip
    """Raise :class:`ArtifactError` where an output of ``got`` is off ``want`` by more than
    ``tolerance`` plus ``relative`` times the output's largest magnitude (the action: an argmax
    not explained by a tie within that of the first output); returns the largest difference
    per output."""
    errors = {}
    for name, g, w in zip(names, got, want, strict=True):
        if name == "action":
            # argmax may differ only where the two best per-action values tie
            top2 = np.sort(want[0], axis=1)[:, -2:]
            tie = tolerance + relative * float(np.max(np.abs(want[0])))
            close = (top2[:, 1] - top2[:, 0]) <= tie
            if ((g != w) & ~close).any():
                raise ArtifactError(f"export parity failed: action differs on {label} input")
            continue
        err = float(np.max(np.abs(g.astype(np.float64) - w.astype(np.float64))))
        allowed = tolerance + relative * float(np.max(np.abs(w)))
        if not err <= allowed:
            raise ArtifactError(
                f"export parity failed: {name} differs by {err:.3g} > {allowed:.3g} on {label} "
                "input"
            )
        errors[name] = err
    return errors


def halve_weights(path: str | Path, inputs: dict[str, np.ndarray],
                  tolerance: float = HALF_TOLERANCE) -> dict[str, Any]:  # fmt: skip
    """Store the large float32 weights of the ONNX file ``path`` as float16, each read back
    through a ``Cast`` to float32 (the arithmetic stays float32; about half the file), after
    checking it against the float32 graph on ``inputs`` (label -> obs batch) within
    ``tolerance`` (plus :data:`HALF_RELATIVE` of each output's magnitude). Rewrites ``path``
    in place, its metadata with a ``weights`` record (the dtype and the largest difference
    per output); returns that record. A file already halved is left as it is."""
    onnx = require("onnx", "train")
    ort = require("onnxruntime", "train")
    from onnx import TensorProto, helper, numpy_helper

    path = Path(path)
    model = onnx.load(str(path))
    meta = json.loads(next(p.value for p in model.metadata_props if p.key == METADATA_KEY))
    if meta.get("weights", {}).get("dtype") == "float16":
        return meta["weights"]
    casts = []
    for init in model.graph.initializer:
        if init.data_type != TensorProto.FLOAT or int(np.prod(init.dims)) < HALF_MIN_ELEMENTS:
            continue
        half = numpy_helper.from_array(numpy_helper.to_array(init).astype(np.float16),
                                       init.name + "__float16")  # fmt: skip
        casts.append(helper.make_node("Cast", [half.name], [init.name], to=TensorProto.FLOAT))
        init.CopyFrom(half)
    rest = list(model.graph.node)
    del model.graph.node[:]
    model.graph.node.extend([*casts, *rest])  # the casts first: the graph stays sorted
    names = [o.name for o in model.graph.output]
    full = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    small = ort.InferenceSession(model.SerializeToString(), providers=["CPUExecutionProvider"])
    errors: dict[str, float] = {}
    same = {}
    for label, x in inputs.items():
        got = small.run(names, {"obs": x})
        want = full.run(names, {"obs": x})
        checked = check_parity(names, got, want, tolerance, f"{label} (float16 weights)",
                               HALF_RELATIVE)  # fmt: skip
        for k, v in checked.items():
            errors[k] = max(errors.get(k, 0.0), v)
        if "action" in names:
            i = names.index("action")
            same[label] = float(np.mean(got[i] == want[i]))
    # near-tied actions may swap: the share of identical greedy actions says how often
    record = {"dtype": "float16", "max_abs_error_vs_float32": errors, "same_action": same,
              "checked_on": {k: len(v) for k, v in inputs.items()}}  # fmt: skip
    meta["weights"] = record
    entry = next(p for p in model.metadata_props if p.key == METADATA_KEY)
    entry.value = json.dumps(meta, sort_keys=True)
    onnx.checker.check_model(model, full_check=True)
    onnx.save(model, str(path))
    return record


def observation_metadata(space) -> dict[str, Any]:
    """The metadata's ``observation`` entry for a gymnasium Box space."""
    return {
        "shape": [int(d) for d in space.shape],
        "dtype": "float32",
        "stored_dtype": str(input_dtype(space.dtype)),
        "low": bounds(getattr(space, "low", None)),
        "high": bounds(getattr(space, "high", None)),
    }


def weights_sha256(module: nn.Module) -> str:
    """SHA-256 over a module's tensors (names, shapes and float32 bytes, in state-dict order)."""
    h = hashlib.sha256()
    for key, t in module.state_dict().items():
        h.update(key.encode())
        h.update(str(tuple(t.shape)).encode())
        h.update(t.detach().to(torch.float32).contiguous().numpy().tobytes())
    return h.hexdigest()


def export_q_network(
    module: nn.Module,
    observation_space,
    out: str | Path,
    *,
    env_id: str,
    algorithm: str = "custom-dqn",
    id_states: np.ndarray | None = None,
    reg_weight: float = 0.0,
    e_out: float | None = None,
    source: dict[str, Any] | None = None,
    tolerance: float = PARITY_TOLERANCE,
    seed: int = 0,
) -> dict[str, Any]:
    """Export any PyTorch module that maps observations to Q-values, with our ONNX contract.

    ``module(obs)`` takes float32 ``obs`` [B, *observation_space.shape] and returns
    Q-values [B, A] (DQN) or quantiles [B, N, A] (QR-DQN: the mean over N is taken). The
    graph adds ``energy = logsumexp_a Q`` (higher = in-distribution) and ``action = argmax_a
    Q``. ``id_states`` (default: 5 greedy episodes of ``env_id``) and random inputs are used
    for the parity check. Returns the metadata written into ``out``.
    """
    gym = require("gymnasium", "train")
    if not isinstance(observation_space, gym.spaces.Box):
        raise ConfigError(
            f"export_q_network needs a Box observation space, got {observation_space}"
        )
    shape = tuple(int(d) for d in observation_space.shape)
    module = module.eval()
    with torch.no_grad():
        probe = module(torch.zeros((2, *shape), dtype=torch.float32))
    if not isinstance(probe, torch.Tensor) or probe.dim() not in (2, 3) or probe.shape[0] != 2:
        got = list(probe.shape) if isinstance(probe, torch.Tensor) else type(probe).__name__
        raise ConfigError(
            f"the module must map obs [B, {', '.join(map(str, shape))}] to Q-values [B, A] "
            f"or quantiles [B, N, A]; got {got}"
        )
    q_kind = "qrdqn" if probe.dim() == 3 else "dqn"
    graph = ExportGraph(module)
    if id_states is None:
        from uaq_monitor.envs.rollouts import rollout

        def act(obs: np.ndarray) -> np.ndarray:
            with torch.no_grad():
                return graph(torch.as_tensor(obs, dtype=torch.float32))[2].numpy()

        id_states = rollout(act, env_id, 5, seed=seed).states
    metadata = {
        "schema_version": SCHEMA_VERSION,
        "algorithm": algorithm,
        "q_kind": q_kind,
        "env_id": env_id,
        "observation": observation_metadata(observation_space),
        "n_actions": int(probe.shape[-1]),
        "reg_weight": float(reg_weight),
        "e_out": e_out,
        "training_steps": None,
        "seed": None,
        "eval_return": None,
        "package_version": __version__,
        "weights_sha256": weights_sha256(module),
        "score_output": score_output_for(False),
        "score_direction": SCORE_DIRECTION,
        **({"source": source} if source else {}),
    }
    write_onnx(graph, output_names(False), metadata, out, id_states=id_states,
               tolerance=tolerance, seed=seed)  # fmt: skip
    return metadata

"""Tiny ONNX models built with onnx.helper (no torch), carrying uaq-monitor metadata."""

import json

import numpy as np
import pytest

onnx = pytest.importorskip("onnx")
from onnx import TensorProto, helper, numpy_helper  # noqa: E402

from uaq_monitor.artifact import METADATA_KEY, SCHEMA_VERSION  # noqa: E402

W = np.array([[1.0, -1.0], [0.5, 0.5], [0.0, 2.0], [-1.0, 0.0]], np.float32)  # obs 4 -> 2 actions


def metadata(**over):
    m = {
        "schema_version": SCHEMA_VERSION,
        "algorithm": "energy-dqn",
        "q_kind": "dqn",
        "env_id": "CartPole-v1",
        "observation": {"shape": [4], "dtype": "float32", "low": None, "high": None},
        "n_actions": 2,
        "score_output": "energy",
        "score_direction": "higher_is_in_distribution",
    }
    m.update(over)
    return m


def linear_model(path, meta=None, reshape_to=None, log_energy=False):
    """q = obs @ W; energy = logsumexp(q) (or log(energy), NaN for negative); action = argmax."""
    nodes, inits = [], [numpy_helper.from_array(W, "W")]
    src = "obs"
    if reshape_to is not None:  # makes inference fail for some batch sizes
        inits.append(numpy_helper.from_array(np.array(reshape_to, np.int64), "shape"))
        nodes.append(helper.make_node("Reshape", ["obs", "shape"], ["obs_r"]))
        src = "obs_r"
    nodes += [
        helper.make_node("MatMul", [src, "W"], ["q_values"]),
        helper.make_node("ReduceLogSumExp", ["q_values"], ["lse"], axes=[1], keepdims=0),
        helper.make_node("ArgMax", ["q_values"], ["action"], axis=1, keepdims=0),
    ]
    if log_energy:
        nodes.append(helper.make_node("Log", ["lse"], ["energy"]))
    else:
        nodes.append(helper.make_node("Identity", ["lse"], ["energy"]))
    graph = helper.make_graph(
        nodes,
        "tiny",
        [helper.make_tensor_value_info("obs", TensorProto.FLOAT, ["batch", 4])],
        [
            helper.make_tensor_value_info("q_values", TensorProto.FLOAT, ["batch", 2]),
            helper.make_tensor_value_info("energy", TensorProto.FLOAT, ["batch"]),
            helper.make_tensor_value_info("action", TensorProto.INT64, ["batch"]),
        ],
        inits,
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    if meta is not False:
        entry = model.metadata_props.add()
        entry.key, entry.value = METADATA_KEY, json.dumps(meta or metadata())
    onnx.save(model, str(path))
    return path


def energy_of(obs):
    q = np.asarray(obs, np.float64) @ W.astype(np.float64)
    return np.log(np.exp(q).sum(axis=-1))

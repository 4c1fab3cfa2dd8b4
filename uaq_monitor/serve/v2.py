"""/v2: the subset of the Open Inference Protocol (KServe V2) that KServe and Triton clients use.

Server and model health, server and model metadata, and ``POST /v2/models/{name}/infer`` with:

* a JSON body whatever its Content-Type (tritonclient sends none), ``data`` flat or nested;
* the binary tensor data extension, which tritonclient uses by default: with the header
  ``Inference-Header-Content-Length: n`` the first n bytes are the JSON header and each input
  with ``parameters.binary_data_size`` takes its bytes (little-endian, row-major) from the
  rest, in order; requested outputs with ``parameters.binary_data`` (or the request's
  ``parameters.binary_data_output``) come back the same way;
* the ``outputs`` list honoured (only those outputs, in that order; an unknown name is a 400);
* errors as ``{"error": "..."}`` (the protocol's error body) with 400 for bad requests.

The input is ``obs`` [B, *obs_shape] in any numeric datatype (cast to float32: uint8 frames
may be sent as UINT8); as in Triton, JSON data must fit its datatype (0.5 is no INT64, 256
no UINT8), an input is given by ``data`` or ``binary_data_size``, not both, and the binary
section holds the inputs' bytes and nothing more. The outputs are the action values
(``q_values``, or ``logits`` for actor-critic models), ``energy`` (the served score, higher
= in-distribution), ``action`` (the executed action: the fallback on OOD states, -1 for
abstain) and ``in_distribution``.
The token is checked before the body is read.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import orjson
from fastapi import APIRouter, HTTPException, Request
from fastapi.responses import JSONResponse, Response
from starlette.concurrency import run_in_threadpool

from uaq_monitor import __version__
from uaq_monitor.runtime.guard import Guard
from uaq_monitor.serve import schemas as S
from uaq_monitor.serve.asgi import THREAD_BYTES

PREFIX = "/v2"
HEADER_LENGTH = "inference-header-content-length"
#: The protocol's tensor datatypes that carry numbers, as little-endian numpy dtypes.
DATATYPES: dict[str, np.dtype] = {
    name: np.dtype(code).newbyteorder("<")
    for name, code in {
        "BOOL": "?", "UINT8": "u1", "UINT16": "u2", "UINT32": "u4", "UINT64": "u8",
        "INT8": "i1", "INT16": "i2", "INT32": "i4", "INT64": "i8",
        "FP16": "f2", "FP32": "f4", "FP64": "f8",
    }.items()
}  # fmt: skip
EXTENSIONS = ["binary_tensor_data"]


def bad(message: str) -> HTTPException:
    return HTTPException(400, message)


def parse_body(raw: bytes, header_length: str | None) -> tuple[dict[str, Any], memoryview]:
    """(the JSON header, the binary section) of an infer body."""
    binary = memoryview(b"")
    if header_length is not None:
        if not header_length.isdigit() or int(header_length) > len(raw):
            raise bad(f"Inference-Header-Content-Length {header_length!r} is not a length "
                      f"within the body of {len(raw)} bytes")  # fmt: skip
        n = int(header_length)
        raw, binary = raw[:n], memoryview(raw)[n:]
    try:
        obj = json.loads(raw)
    except (ValueError, RecursionError) as exc:
        raise bad(f"malformed JSON: {exc}") from exc
    if not isinstance(obj, dict) or not isinstance(obj.get("inputs"), list) or not obj["inputs"]:
        raise bad('the body must be a JSON object with a non-empty "inputs" list')
    return obj, binary


def _shape(tensor: dict[str, Any]) -> tuple[int, ...]:
    shape = tensor.get("shape")
    if not isinstance(shape, list) or not all(
        isinstance(d, int) and not isinstance(d, bool) and d >= 0 for d in shape
    ):
        raise bad(f"input {tensor.get('name')!r}: shape must be a list of non-negative integers")
    return tuple(shape)


def input_array(tensor: dict[str, Any], binary: memoryview, offset: int) -> tuple[np.ndarray, int]:
    """One input tensor as a numpy array of its shape and datatype, and the binary offset
    after it."""
    name, shape = tensor.get("name"), _shape(tensor)
    dtype = DATATYPES.get(tensor.get("datatype"))
    if dtype is None:
        raise bad(f"input {name!r}: datatype must be one of {sorted(DATATYPES)}, "
                  f"got {tensor.get('datatype')!r}")  # fmt: skip
    count = math.prod(shape)
    size = (tensor.get("parameters") or {}).get("binary_data_size")
    if size is not None:
        if "data" in tensor:
            raise bad(f"input {name!r}: give 'data' or parameters.binary_data_size, not both")
        if not isinstance(size, int) or size != count * dtype.itemsize:
            raise bad(f"input {name!r}: binary_data_size {size!r} is not {count} x "
                      f"{dtype.itemsize} bytes")  # fmt: skip
        if offset + size > len(binary):
            raise bad(f"input {name!r}: the body has {len(binary) - offset} binary bytes "
                      f"left, binary_data_size says {size}")  # fmt: skip
        arr = np.frombuffer(binary[offset : offset + size], dtype=dtype).reshape(shape)
        return arr, offset + size
    if "data" not in tensor:
        raise bad(f"input {name!r}: give 'data' or parameters.binary_data_size")
    try:
        arr = np.asarray(tensor["data"], dtype=np.float64)
    except (TypeError, ValueError, OverflowError) as exc:
        raise bad(f"input {name!r}: data is not a flat or nested list of numbers ({exc})") from exc
    if dtype.kind != "f":
        # as Triton does: the values must be what the datatype can hold, never truncated
        with np.errstate(invalid="ignore"):
            fits = np.isfinite(arr) & (arr == np.round(arr))
            if dtype.kind in "iub":
                lo, hi = (0, 1) if dtype.kind == "b" else (np.iinfo(dtype).min, np.iinfo(dtype).max)
                fits &= (arr >= lo) & (arr <= hi)
        if not fits.all():
            bad_value = float(arr.reshape(-1)[np.flatnonzero(~fits.reshape(-1))[0]])
            raise bad(f"input {name!r}: datatype {tensor.get('datatype')} cannot hold "
                      f"{bad_value:g}")  # fmt: skip
        arr = arr.astype(dtype)
    if arr.size != count:
        raise bad(f"input {name!r}: {arr.size} values for shape {list(shape)}")
    return arr.reshape(shape), offset


def requested_outputs(obj: dict[str, Any], available: list[str]) -> list[tuple[str, bool]]:
    """(name, binary) of each output to return: the request's ``outputs`` in its order, or all
    of them; binary from each output's ``binary_data`` or the request's
    ``binary_data_output``."""
    default = bool((obj.get("parameters") or {}).get("binary_data_output", False))
    wanted = obj.get("outputs")
    if wanted is None:
        return [(n, default) for n in available]
    if not isinstance(wanted, list) or not all(isinstance(o, dict) for o in wanted):
        raise bad('"outputs" must be a list of {"name": ...} objects')
    out = []
    for o in wanted:
        if o.get("name") not in available:
            raise bad(f"unknown output {o.get('name')!r}; this model has {available}")
        out.append((o["name"], bool((o.get("parameters") or {}).get("binary_data", default))))
    return out


def encode_response(head: dict[str, Any], tensors: list[tuple[str, str, np.ndarray, bool]]):
    """The infer response: JSON, or JSON + binary sections with the header length."""
    outputs, chunks = [], []
    for name, datatype, arr, binary in tensors:
        t: dict[str, Any] = {"name": name, "datatype": datatype, "shape": list(arr.shape)}
        if binary:
            raw = np.ascontiguousarray(arr, dtype=DATATYPES[datatype]).tobytes()
            t["parameters"] = {"binary_data_size": len(raw)}
            chunks.append(raw)
        else:
            t["data"] = [None if isinstance(v, float) and not math.isfinite(v) else v
                         for v in arr.reshape(-1).tolist()]  # fmt: skip
        outputs.append(t)
    body = orjson.dumps({**head, "outputs": outputs})
    if not chunks:
        return Response(body, media_type="application/json")
    return Response(body + b"".join(chunks), media_type="application/octet-stream",
                    headers={"Inference-Header-Content-Length": str(len(body))})  # fmt: skip


def router(
    *,
    current_guard: Callable[[], Guard],
    draining: Callable[[], bool],
    max_batch: int,
    metrics: Callable[[], Any],
) -> APIRouter:
    v2 = APIRouter(prefix=PREFIX, tags=["v2"])
    problems = {status: {"model": S.ErrorBody} for status in (400, 401, 404, 413)}

    @v2.get("")
    def server_metadata() -> dict:
        return {"name": "uaq-monitor", "version": __version__, "extensions": EXTENSIONS}

    @v2.get("/health/live")
    def live() -> dict:
        return {"live": True}

    @v2.get("/health/ready")
    def ready() -> Response:
        ok = not draining()
        return JSONResponse({"ready": ok}, status_code=200 if ok else 503)

    def named(name: str) -> Guard:
        guard = current_guard()
        if name != guard.artifact.name:
            raise HTTPException(404, f"model {name!r} not found; serving {guard.artifact.name!r}")
        return guard

    def output_names(guard: Guard) -> list[str]:
        return [guard.artifact.action_values_output, "energy", "action", "in_distribution"]

    @v2.get("/models/{name}", responses=problems)
    def model_metadata(name: str) -> dict:
        guard = named(name)
        a = guard.artifact.action_values_output
        shapes = {a: [-1, guard.artifact.n_actions], "energy": [-1], "action": [-1],
                  "in_distribution": [-1]}  # fmt: skip
        types = {a: "FP32", "energy": "FP32", "action": "INT64", "in_distribution": "BOOL"}
        return {
            "name": name,
            "versions": [guard.artifact.sha256[:12]],
            "platform": "onnxruntime",
            "inputs": [
                {"name": "obs", "datatype": "FP32", "shape": [-1, *guard.artifact.obs_shape]}
            ],  # fmt: skip
            "outputs": [
                {"name": n, "datatype": types[n], "shape": shapes[n]} for n in output_names(guard)
            ],  # fmt: skip
        }

    @v2.get("/models/{name}/config", responses=problems)
    def model_config(name: str) -> dict:
        """The model configuration as Triton writes it (``tritonclient``'s
        ``get_model_config``): the batch limit, the input and the outputs with their types
        and per-row dims."""
        guard = named(name)
        a = guard.artifact.action_values_output
        rows = {a: [guard.artifact.n_actions], "energy": [1], "action": [1],
                "in_distribution": [1]}  # fmt: skip
        types = {a: "TYPE_FP32", "energy": "TYPE_FP32", "action": "TYPE_INT64",
                 "in_distribution": "TYPE_BOOL"}  # fmt: skip
        return {
            "name": name,
            "platform": "onnxruntime_onnx",
            "backend": "uaq-monitor",
            "max_batch_size": max_batch,
            "input": [
                {"name": "obs", "data_type": "TYPE_FP32", "dims": list(guard.artifact.obs_shape)}
            ],  # fmt: skip
            "output": [
                {"name": n, "data_type": types[n], "dims": rows[n]} for n in output_names(guard)
            ],  # fmt: skip
        }

    @v2.get("/models/{name}/ready", responses=problems)
    def model_ready(name: str) -> Response:
        named(name)
        ok = not draining()
        return JSONResponse({"name": name, "ready": ok}, status_code=200 if ok else 503)

    def run(guard: Guard, name: str, raw: bytes, header_length: str | None) -> Response:
        obj, binary = parse_body(raw, header_length)
        inputs = [t for t in obj["inputs"] if isinstance(t, dict)]
        if len(inputs) != len(obj["inputs"]):
            raise bad("each input must be a JSON object")
        arrays, offset = {}, 0
        for t in inputs:
            arrays[t.get("name")], offset = input_array(t, binary, offset)
        if offset != len(binary):
            raise bad(f"the body has {len(binary) - offset} binary bytes after its inputs'")
        if set(arrays) != {"obs"} or len(inputs) != 1:
            raise bad(f"exactly one input 'obs' is required, got {[t.get('name') for t in inputs]}")
        x = arrays["obs"]
        shape = guard.artifact.obs_shape
        if x.ndim != len(shape) + 1 or x.shape[1:] != shape:
            raise bad(f"input 'obs' must have shape [B, {', '.join(map(str, shape))}], "
                      f"got {list(x.shape)}")  # fmt: skip
        if x.shape[0] > max_batch:
            raise HTTPException(413, f"batch of {x.shape[0]} exceeds max_batch {max_batch}")
        wanted = requested_outputs(obj, output_names(guard))
        with np.errstate(over="ignore"):
            x = x.astype(np.float32)
        m = metrics()
        t0 = time.perf_counter()
        b = guard.decide_batch(x, q_values=True)
        m.inference_seconds.observe(time.perf_counter() - t0)
        m.observe(b.reason, b.energy, b.fallback_used)
        values = {
            guard.artifact.action_values_output: ("FP32", b.q_values),
            "energy": ("FP32", b.energy.astype(np.float32)),
            "action": ("INT64", b.action),
            "in_distribution": ("BOOL", b.in_distribution),
        }
        head = {"model_name": name, "model_version": guard.artifact.sha256[:12]}
        if obj.get("id") is not None:
            head["id"] = str(obj["id"])
        return encode_response(head, [(n, *values[n], binary) for n, binary in wanted])

    @v2.post("/models/{name}/infer", response_model=S.InferResponse, responses=problems,
             openapi_extra={"requestBody": {"required": True, "content": {"application/json": {
                 "schema": S.InferRequest.model_json_schema()}}}})  # fmt: skip
    async def infer(name: str, request: Request) -> Response:
        """One batch through the Guard. The body is JSON (any Content-Type), or JSON followed
        by binary tensors with ``Inference-Header-Content-Length`` (module docstring)."""
        guard = named(name)
        raw = await request.body()
        header_length = request.headers.get(HEADER_LENGTH)
        if len(raw) > THREAD_BYTES:
            return await run_in_threadpool(run, guard, name, raw, header_length)
        return run(guard, name, raw, header_length)

    return v2

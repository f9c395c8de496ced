"""The open inference protocol (KServe v2 / Triton HTTP/REST): the same forecast as
``/v1/predict``, for clients that speak tensors.

``POST /v2/models/interdiff/infer`` takes the past as named input tensors and the forecast's
options as request parameters, and answers with output tensors: in JSON (``data`` flat,
row-major) or, with the binary tensor extension (Triton's clients use it by default), as raw
little-endian bytes after the JSON header (``Inference-Header-Content-Length``). Errors are
the service's error body, whose ``error`` key is the one the protocol defines.
"""

from __future__ import annotations

import json
from typing import Any

import numpy as np
import orjson

from model.hoi import NUM_JOINTS
from service.engine import PredictParams, RolloutSummary, WindowOut
from service.errors import InvalidArgument

MODEL = "interdiff"
VERSION = "1"
# name -> (datatype, shape with -1 for a free dimension, what it is)
INPUTS: dict[str, tuple[str, list[int], str]] = {
    "joints": ("FP32", [-1, NUM_JOINTS, 3], "H past frames of the 22 SMPL joints, metres, z up"),
    "object_rotation": ("FP32", [-1, 4], "H object rotations, quaternions x y z w"),
    "object_translation": ("FP32", [-1, 3], "H object positions, metres"),
    "object_id": ("BYTES", [1], "a registered object's id (POST /v1/objects)"),
}
OUTPUTS: dict[str, tuple[str, list[int], str]] = {
    "joints": ("FP32", [-1, -1, NUM_JOINTS, 3], "[sample, frame] joint positions"),
    "object_rotation": ("FP32", [-1, -1, 4], "[sample, frame] object quaternions x y z w"),
    "object_translation": ("FP32", [-1, -1, 3], "[sample, frame] object positions"),
    "consensus_sample": ("INT32", [1], "the index of the medoid sample"),
    "seed": ("INT64", [1], "the seed the forecast used"),
}
# Request parameters and the JSON types each takes (the same options as /v1/predict); a bool
# counts as a number for none of them, and is one of ``correction``'s own types.
PARAMETERS: dict[str, tuple[type, ...]] = {
    "horizon": (int,), "samples": (int,), "steps": (int,), "seed": (int,),
    "correction": (str, bool), "sampler": (str,), "temperature": (float, int),
    "hold": (float, int), "pace": (float, int), "blend": (bool,)}
NUMPY = {"FP32": np.float32, "INT32": np.int32, "INT64": np.int64}
_TENSOR = {"type": "object", "required": ["name", "datatype", "shape"], "properties": {
    "name": {"type": "string"}, "datatype": {"type": "string"},
    "shape": {"type": "array", "items": {"type": "integer", "minimum": 0}},
    "data": {"type": "array"}, "parameters": {"type": "object"}}}
# The protocol's JSON bodies, for the OpenAPI document.
REQUEST_SCHEMA = {"type": "object", "required": ["inputs"], "properties": {
    "id": {"type": "string"}, "inputs": {"type": "array", "items": _TENSOR},
    "outputs": {"type": "array", "items": {"type": "object", "required": ["name"],
                                           "properties": {"name": {"type": "string"},
                                                          "parameters": {"type": "object"}}}},
    "parameters": {"type": "object", "properties": {
        "horizon": {"type": "integer"}, "samples": {"type": "integer"},
        "steps": {"type": "integer"}, "seed": {"type": "integer"},
        "correction": {"type": ["string", "boolean"]}, "sampler": {"type": "string"},
        "temperature": {"type": "number"}, "hold": {"type": "number"},
        "pace": {"type": "number"}, "blend": {"type": "boolean"},
        "binary_data_output": {"type": "boolean"}}}}}
RESPONSE_SCHEMA = {"type": "object", "required": ["model_name", "outputs"], "properties": {
    "model_name": {"type": "string"}, "model_version": {"type": "string"},
    "id": {"type": "string"}, "outputs": {"type": "array", "items": _TENSOR}}}
# The binary tensor extension's header, in requests and responses.
HEADER_LENGTH = "inference-header-content-length"


def _tensors(spec: dict[str, tuple[str, list[int], str]]) -> list[dict[str, Any]]:
    return [{"name": n, "datatype": d, "shape": s} for n, (d, s, _) in spec.items()]


def server_metadata() -> dict[str, Any]:
    return {"name": "interdiff-service", "version": "2", "extensions": []}


def model_metadata(engine_metadata: dict[str, Any]) -> dict[str, Any]:
    """The protocol's model metadata (name, versions, platform, tensors), with the service's
    own (configs, training data, figures) beside it."""
    return {**engine_metadata, "name": MODEL, "versions": [VERSION], "platform": "pytorch",
            "inputs": _tensors(INPUTS), "outputs": _tensors(OUTPUTS)}


def parse_request(raw: bytes, header_length: str | None) -> tuple[dict, bytes]:
    """The request's JSON and the binary tensors after it (empty without the extension)."""
    if header_length is None:
        split = len(raw)
    elif header_length.isdigit() and int(header_length) <= len(raw):
        split = int(header_length)
    else:
        raise InvalidArgument(HEADER_LENGTH, f"{header_length!r} is not a length within the "
                              f"{len(raw)}-byte body")
    try:
        body = json.loads(raw[:split])
    except ValueError as e:
        raise InvalidArgument("body", f"not JSON ({e})") from None
    return body, raw[split:]


def _binary(t: dict, field: str, dtype: str, shape: list[int], blob: bytes, at: int
            ) -> tuple[np.ndarray, int]:
    size = t["parameters"].get("binary_data_size")
    if not isinstance(size, int) or size < 0 or at + size > len(blob):
        raise InvalidArgument(field, "binary_data_size does not fit the binary data")
    chunk = blob[at:at + size]
    count = int(np.prod(shape))
    if dtype == "BYTES":  # each element: a 4-byte little-endian length, then its bytes
        items: list[str] = []
        i = 0
        while i + 4 <= len(chunk) and len(items) < count:
            n = int.from_bytes(chunk[i:i + 4], "little")
            items.append(chunk[i + 4:i + 4 + n].decode("utf-8", "replace"))
            i += 4 + n
        if len(items) != count:
            raise InvalidArgument(field, f"expected {count} BYTES elements")
        return np.array(items, dtype=object), at + size
    if size != 4 * count:
        raise InvalidArgument(field, f"{size} bytes for {count} FP32 values")
    return np.frombuffer(chunk, dtype="<f4").astype(np.float64), at + size


def params_of(body: Any, blob: bytes = b"") -> PredictParams:
    """An inference request (its JSON and binary tensors) -> the engine's request; each
    tensor checked for its name, datatype and size, each parameter for its type (the field
    names the tensor)."""
    if not isinstance(body, dict) or not isinstance(body.get("inputs"), list):
        raise InvalidArgument("inputs", "an inference request has a list of input tensors")
    given: dict[str, dict] = {}
    for t in body["inputs"]:
        name = t.get("name") if isinstance(t, dict) else None
        if not isinstance(name, str) or name not in INPUTS:
            raise InvalidArgument("inputs", f"unknown input {name!r}; expected "
                                  f"{', '.join(INPUTS)}")
        if name in given:
            raise InvalidArgument(f"inputs.{name}", "given twice")
        given[name] = t
    missing = [n for n in INPUTS if n not in given]
    if missing:
        raise InvalidArgument(f"inputs.{missing[0]}", "missing input tensor")
    arrays: dict[str, Any] = {}
    at = 0
    for t in body["inputs"]:  # binary tensors follow the JSON in the inputs' order
        name = t["name"]
        dtype = INPUTS[name][0]
        field = f"inputs.{name}"
        if t.get("datatype") != dtype:
            raise InvalidArgument(field, f"datatype must be {dtype}, got {t.get('datatype')!r}")
        shape, data = t.get("shape"), t.get("data")
        if not (isinstance(shape, list) and all(isinstance(d, int) and d >= 0 for d in shape)):
            raise InvalidArgument(field, "shape must be a list of sizes")
        extra = t.get("parameters")
        if data is None and isinstance(extra, dict) and "binary_data_size" in extra:
            data, at = _binary(t, field, dtype, shape, blob, at)
        flat = np.ravel(np.asarray(data, dtype=object)) if data is not None else None
        if flat is None or flat.size != int(np.prod(shape)):
            raise InvalidArgument(field, f"data must hold {int(np.prod(shape))} values for "
                                  f"shape {shape}")
        if dtype == "BYTES":
            arrays[name] = str(flat[0])
        else:
            try:
                arrays[name] = np.asarray(flat, dtype=np.float64).reshape(shape)
            except (TypeError, ValueError):
                raise InvalidArgument(field, "data must be numbers") from None
    params = body.get("parameters") or {}
    if not isinstance(params, dict):
        raise InvalidArgument("parameters", "must be an object")
    options: dict[str, Any] = {}
    for key, value in params.items():
        if key == "binary_data_output":  # how to answer, not what to forecast
            continue
        kinds = PARAMETERS.get(key)
        if kinds is None:
            raise InvalidArgument(f"parameters.{key}", f"unknown; expected one of "
                                  f"{', '.join(PARAMETERS)}")
        if not isinstance(value, kinds) or (isinstance(value, bool) and bool not in kinds):
            raise InvalidArgument(f"parameters.{key}", f"must be {kinds[0].__name__}")
        options[key] = value
    return PredictParams(arrays["object_id"], arrays["joints"], arrays["object_rotation"],
                         arrays["object_translation"], **options)


def infer_response(items: list, request_id: str | None, wanted: dict[str, bool] | None = None
                   ) -> tuple[bytes, int | None]:
    """The engine's windows and summary -> the protocol's response body (only the ``wanted``
    outputs when the request names some, each as JSON data or binary) and, when any output is
    binary, the length of its JSON header."""
    windows = [w for w in items if isinstance(w, WindowOut)]
    summary = next(w for w in items if isinstance(w, RolloutSummary))
    frames = [sum((w.frames[s] for w in windows), []) for s in range(summary.samples)]
    arrays = {
        "joints": [[f["joints"] for f in s] for s in frames],
        "object_rotation": [[f["object_rotation"] for f in s] for s in frames],
        "object_translation": [[f["object_translation"] for f in s] for s in frames],
        "consensus_sample": [summary.consensus_sample], "seed": [summary.seed]}
    chosen = wanted or {n: False for n in OUTPUTS}
    tensors, blobs = [], []
    for name, binary in chosen.items():
        dtype = OUTPUTS[name][0]
        a = np.asarray(arrays[name], dtype=NUMPY[dtype])
        t: dict[str, Any] = {"name": name, "datatype": dtype, "shape": list(a.shape)}
        if binary:
            raw = a.astype(a.dtype.newbyteorder("<")).tobytes()
            t["parameters"] = {"binary_data_size": len(raw)}
            blobs.append(raw)
        else:
            t["data"] = a.ravel().tolist()
        tensors.append(t)
    out: dict[str, Any] = {"model_name": MODEL, "model_version": VERSION, "outputs": tensors}
    if request_id is not None:
        out["id"] = request_id
    head = orjson.dumps(out)  # the standard library's JSON numbers, 10-15x sooner
    return (head + b"".join(blobs), len(head)) if blobs else (head, None)


def wanted_outputs(body: dict) -> dict[str, bool]:
    """Output name -> whether it goes binary: those the request names, else all of them
    (binary when the request's ``binary_data_output`` parameter says so)."""
    asked = body.get("outputs")
    params = body.get("parameters")
    every = bool((params if isinstance(params, dict) else {}).get("binary_data_output", False))
    if not asked:
        return {n: every for n in OUTPUTS}
    if not isinstance(asked, list):
        raise InvalidArgument("outputs", "must be a list of {\"name\": ...}")
    names: dict[str, bool] = {}
    for o in asked:
        n = o.get("name") if isinstance(o, dict) else None
        if not isinstance(n, str) or n not in OUTPUTS:
            raise InvalidArgument("outputs", f"unknown output {n!r}; expected "
                                  f"{', '.join(OUTPUTS)}")
        extra = o.get("parameters")
        names[n] = bool((extra if isinstance(extra, dict) else {}).get("binary_data", every))
    return names

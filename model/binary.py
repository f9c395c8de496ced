"""A compact, pickle-free binary format for a few named arrays plus JSON metadata.

Layout: ``b"IDFB"`` | u32 little-endian header length | UTF-8 JSON header | raw array bytes.
The header lists each array's name, dtype, shape and byte offset, the format version, and
free metadata. Used to cache derived object geometry in Redis.
"""

from __future__ import annotations

import json
import struct
from typing import Any

import numpy as np

MAGIC = b"IDFB"
FORMAT_VERSION = 1
_ALLOWED = {"float32", "float64", "int32", "int64", "uint8", "bool"}


class FormatError(ValueError):
    """Bytes that are not a valid bundle (wrong magic, version, truncated, bad header)."""


def pack(arrays: dict[str, np.ndarray], meta: dict[str, Any] | None = None) -> bytes:
    entries, chunks, offset = [], [], 0
    for name, a in arrays.items():
        a = np.ascontiguousarray(a)
        if a.dtype.name not in _ALLOWED:
            raise TypeError(f"{name}: dtype {a.dtype} not supported")
        raw = a.astype(a.dtype.newbyteorder("<"), copy=False).tobytes()
        entries.append({"name": name, "dtype": a.dtype.name, "shape": list(a.shape),
                        "offset": offset, "nbytes": len(raw)})
        chunks.append(raw)
        offset += len(raw)
    header = json.dumps({"version": FORMAT_VERSION, "arrays": entries, "meta": meta or {}},
                        separators=(",", ":")).encode()
    return MAGIC + struct.pack("<I", len(header)) + header + b"".join(chunks)


def unpack(data: bytes) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    if len(data) < 8 or data[:4] != MAGIC:
        raise FormatError("not an IDFB bundle (bad magic)")
    (hlen,) = struct.unpack("<I", data[4:8])
    if 8 + hlen > len(data):
        raise FormatError("truncated header")
    try:
        header = json.loads(data[8:8 + hlen])
    except ValueError as e:
        raise FormatError(f"bad header: {e}") from e
    if header.get("version") != FORMAT_VERSION:
        raise FormatError(f"format version {header.get('version')}, expected {FORMAT_VERSION}")
    body = memoryview(data)[8 + hlen:]
    arrays: dict[str, np.ndarray] = {}
    for entry in header["arrays"]:
        if entry["dtype"] not in _ALLOWED:
            raise FormatError(f"{entry['name']}: dtype {entry['dtype']} not supported")
        dtype = np.dtype(entry["dtype"]).newbyteorder("<")
        expected = int(np.prod(entry["shape"], dtype=np.int64)) * dtype.itemsize
        if entry["nbytes"] != expected or entry["offset"] + entry["nbytes"] > len(body):
            raise FormatError(f"{entry['name']}: truncated or inconsistent array")
        raw = body[entry["offset"]:entry["offset"] + entry["nbytes"]]
        arrays[entry["name"]] = np.frombuffer(raw, dtype=dtype).reshape(entry["shape"]).astype(
            dtype.newbyteorder("="))
    return arrays, header["meta"]

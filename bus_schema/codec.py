"""The wire encoding (docs/design.md §3.2): one msgpack map with string keys per payload.

A numpy array travels as the map ``{"dtype": "<f4", "shape": [N, 3], "data": <bin>}``:
little-endian, C order, so any language's msgpack library can decode it. Everything that can go
wrong while decoding raises :class:`SchemaError`, and nothing else.
"""

from __future__ import annotations

import math
from typing import Any

import msgpack
import numpy as np

SCHEMA_VERSION = 2
"""The version this build writes. 2: telemetry is a block of K samples (arrays over K)."""
READABLE_VERSIONS = (1, 2)
"""The versions this build reads: a version 1 single-sample telemetry is read as a block of one; the
other kinds did not change."""

# The dtypes that may travel on the bus: little-endian floats, ints and bytes.
WIRE_DTYPES = frozenset({"<f4", "<f8", "<i4", "<u4", "<i8", "<u8", "|u1", "|i1", "<u2", "<i2"})


class SchemaError(ValueError):
    """A payload that is not a valid message. The text names the field and the reason."""


def encode_array(a: np.ndarray) -> dict[str, Any]:
    a = np.asarray(a)
    dt = a.dtype.newbyteorder("<") if a.dtype.byteorder == ">" else a.dtype
    a = np.ascontiguousarray(a, dtype=dt)
    if a.dtype.str not in WIRE_DTYPES:
        raise SchemaError(f"array dtype {a.dtype.str} cannot travel on the bus")
    # zero-copy: msgpack packs the array's own buffer as bin (a memoryview, no tobytes() copy)
    data = memoryview(a).cast("B") if a.size else b""
    return {"dtype": a.dtype.str, "shape": list(a.shape), "data": data}


def decode_array(obj: Any, name: str = "array") -> np.ndarray:
    """The array map back to a read-only numpy view of the payload's bytes."""
    if not isinstance(obj, dict):
        raise SchemaError(f"{name}: expected an array map, got {type(obj).__name__}")
    missing = {"dtype", "shape", "data"} - obj.keys()
    if missing:
        raise SchemaError(f"{name}: array map lacks {sorted(missing)}")
    dtype, shape, data = obj["dtype"], obj["shape"], obj["data"]
    if not isinstance(dtype, str) or dtype not in WIRE_DTYPES:
        raise SchemaError(f"{name}: dtype {dtype!r} is not one of {sorted(WIRE_DTYPES)}")
    if (not isinstance(shape, (list, tuple)) or len(shape) > 8
            or not all(isinstance(s, int) and not isinstance(s, bool) and 0 <= s < 2**40 for s in shape)):
        raise SchemaError(f"{name}: shape {shape!r} is not a list of non-negative ints")
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise SchemaError(f"{name}: data is {type(data).__name__}, not bytes")
    dt = np.dtype(dtype)
    count = math.prod(shape)
    if count * dt.itemsize != len(data):
        raise SchemaError(f"{name}: {len(data)} data bytes, but shape {list(shape)} of {dtype} needs {count * dt.itemsize}")
    return np.frombuffer(data, dtype=dt, count=count).reshape(shape)


def _default(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        return encode_array(obj)
    if isinstance(obj, np.generic):
        return obj.item()
    raise TypeError(f"cannot encode {type(obj).__name__}")


def pack(obj: dict[str, Any]) -> bytes:
    """A map (numpy arrays inside become array maps) to msgpack bytes."""
    return msgpack.packb(obj, default=_default, use_bin_type=True)


def unpack(payload: bytes | bytearray | memoryview) -> dict[str, Any]:
    """msgpack bytes to a map with string keys; arrays stay as array maps (see :func:`decode_array`)."""
    try:
        obj = msgpack.unpackb(payload, raw=False, strict_map_key=True, use_list=True)
    except Exception as e:  # msgpack raises several unrelated types (ExtraData, ValueError, ...)
        raise SchemaError(f"payload: not valid msgpack ({type(e).__name__}: {e})"[:300]) from None
    if not isinstance(obj, dict):
        raise SchemaError(f"payload: expected a msgpack map, got {type(obj).__name__}")
    if not all(isinstance(k, str) for k in obj):
        raise SchemaError("payload: map keys must be strings")
    return obj

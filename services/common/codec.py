"""The msgpack codec behind every message (SPEC section 4).

A message is one msgpack map with `"v": 1`. An ndarray travels as the map
`{"dtype": "<f4", "shape": [..], "data": <bin>}`, little-endian, C order.

Encoding writes each array's bytes once: the map is packed piece by piece and an array's buffer is
appended as a raw chunk after its bin header, so the only copy of a large array is the final join
(the same cost as `ndarray.tobytes()`; `msgpack.packb` on a 9 MB bin costs several copies more).
Decoding makes one copy (msgpack's bin -> bytes) and wraps it with `np.frombuffer`, so decoded arrays
are read-only views; copy one before writing into it.

Errors: anything wrong with a payload raises `WireError("bad_request", ...)`; see `messages`.
"""

from __future__ import annotations

from typing import Any

import msgpack
import numpy as np

SCHEMA_VERSION = 1

ERROR_CODES = frozenset(
    {"bad_request", "unknown_model", "overloaded", "not_ready", "unsafe", "internal"}
)


class WireError(Exception):
    """A request or payload the receiver cannot serve, with a SPEC error code.

    Attributes:
        code: one of `ERROR_CODES` (snake_case).
        message: a human-readable reason.
    """

    def __init__(self, code: str, message: str):
        if code not in ERROR_CODES:
            raise ValueError(f"code must be one of {sorted(ERROR_CODES)}, got {code!r}")
        super().__init__(f"{code}: {message}")
        self.code = code
        self.message = message


def bad_request(message: str) -> WireError:
    return WireError("bad_request", message)


class Encoder:
    """Packs a nested structure of msgpack values into chunks, arrays without extra copies."""

    def __init__(self) -> None:
        self._packer = msgpack.Packer(use_bin_type=True, autoreset=True)
        self.chunks: list[bytes | memoryview] = []

    def value(self, obj: Any) -> None:
        self.chunks.append(self._packer.pack(obj))

    def map_header(self, n: int) -> None:
        self.chunks.append(self._packer.pack_map_header(n))

    def array(self, arr: np.ndarray) -> None:
        """Append `arr` (already of its wire dtype, C-contiguous) as an ndarray map."""
        p = self._packer
        self.chunks.append(
            p.pack_map_header(3)
            + p.pack("dtype")
            + p.pack(arr.dtype.str)
            + p.pack("shape")
            + p.pack(list(arr.shape))
            + p.pack("data")
            + bin_header(arr.nbytes)
        )
        if arr.nbytes:
            self.chunks.append(memoryview(arr).cast("B"))

    def bytes(self) -> bytes:
        return b"".join(self.chunks)


def bin_header(n: int) -> bytes:
    """The msgpack bin 8/16/32 header for `n` bytes (msgpack's Packer has no public one)."""
    if n < 1 << 8:
        return b"\xc4" + n.to_bytes(1, "big")
    if n < 1 << 16:
        return b"\xc5" + n.to_bytes(2, "big")
    if n < 1 << 32:
        return b"\xc6" + n.to_bytes(4, "big")
    raise ValueError(f"a msgpack bin holds at most 4 GiB, got {n} bytes")


def to_wire_array(value: Any, dtype: np.dtype) -> np.ndarray:
    """`value` as a C-contiguous array of `dtype` (little-endian), copying only when needed."""
    arr = np.asarray(value)
    if arr.dtype != dtype:
        arr = arr.astype(dtype)
    return np.ascontiguousarray(arr)


def unpack(payload: bytes | bytearray | memoryview, max_bytes: int, versioned: bool = True) -> dict:
    """Unpack one message map, checking its size and (when `versioned`) its schema version."""
    size = len(payload)
    if size > max_bytes:
        raise bad_request(f"payload of {size} bytes exceeds the limit of {max_bytes} bytes")
    try:
        obj = msgpack.unpackb(payload, raw=False, strict_map_key=True, max_bin_len=max_bytes)
    except Exception as exc:  # msgpack raises many types on garbage (ExtraData, ValueError, ...)
        raise bad_request(f"payload is not one msgpack map ({type(exc).__name__}: {exc})") from None
    if not isinstance(obj, dict):
        raise bad_request(f"payload must be a msgpack map, got {type(obj).__name__}")
    v = obj.get("v")
    if versioned and v != SCHEMA_VERSION:
        raise bad_request(f"unsupported schema version v={v!r} (this build speaks v={SCHEMA_VERSION})")
    return obj


def decode_array(obj: Any, name: str, dtype: np.dtype) -> np.ndarray:
    """Decode an ndarray map into a read-only array of `dtype`, validating every part."""
    if not isinstance(obj, dict):
        raise bad_request(f"{name}: an ndarray must be a map {{dtype, shape, data}}")
    try:
        wire_dtype = np.dtype(obj["dtype"])
        shape = obj["shape"]
        data = obj["data"]
    except KeyError as exc:
        raise bad_request(f"{name}: ndarray map lacks {exc.args[0]!r}") from None
    except (TypeError, ValueError):
        raise bad_request(f"{name}: unknown dtype {obj.get('dtype')!r}") from None
    if wire_dtype != dtype:
        raise bad_request(f"{name}: dtype must be {dtype.str}, got {wire_dtype.str}")
    if not isinstance(shape, list) or not all(isinstance(d, int) and d >= 0 for d in shape):
        raise bad_request(f"{name}: shape must be a list of non-negative ints, got {shape!r}")
    if not isinstance(data, bytes | bytearray):
        raise bad_request(f"{name}: data must be bin, got {type(data).__name__}")
    expected = int(np.prod(shape, dtype=np.int64)) * dtype.itemsize
    if len(data) != expected:
        raise bad_request(
            f"{name}: shape {shape} of {dtype.str} needs {expected} bytes, data has {len(data)}"
        )
    return np.frombuffer(data, dtype=dtype).reshape(shape)

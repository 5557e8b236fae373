"""The msgpack codec behind every message (SPEC section 4).

A message is one msgpack map with `"v": 1`. An ndarray travels as the map
`{"dtype": "<f4", "shape": [..], "data": <bin>}`, little-endian, C order.

Encoding writes each array's bytes once: the map is packed piece by piece and an array's buffer is
appended as a raw chunk after its bin header, so the only copy of a large array is the final join
(the same cost as `ndarray.tobytes()`; `msgpack.packb` on a 9 MB bin costs several copies more).
Decoding makes one copy (msgpack's bin -> bytes) and wraps it with `np.frombuffer`, so decoded arrays
are read-only views; copy one before writing into it.

Errors: anything wrong with a payload raises `WireError("bad_request", ...)`, never another
exception; see `messages`. Decoding is bounded: a payload nests maps and lists at most `MAX_DEPTH`
deep and holds at most `MAX_ITEMS` lists, maps and items in them (checked while msgpack builds it,
so a small payload of empty lists cannot grow to gigabytes); msgpack ext types are refused. An
ndarray's dtype must be one spelling of the dtype its field declares (compared as a string, never
parsed by numpy), its shape a short list of plain non-negative ints, and its byte count, computed
with Python ints, must equal the length of its data.
"""

from __future__ import annotations

import functools
import math
import reprlib
from typing import Any

import msgpack
import numpy as np

SCHEMA_VERSION = 1

ERROR_CODES = frozenset(
    {"bad_request", "unknown_model", "overloaded", "not_ready", "unsafe", "internal"}
)

MAX_DEPTH = 32  # nesting of maps and lists; the deepest message needs 4, Python recurses to ~1000
MAX_CONTAINER_LEN = 1 << 16  # elements of one msgpack array, entries of one map
MAX_ITEMS = 1 << 18  # arrays and maps of one payload plus all their elements and entries
MAX_NDIM = 8  # dimensions of one ndarray
MAX_ELEMENTS = 1 << 32  # elements of one ndarray, zero-length dimensions counted as one

_REPR = reprlib.Repr()
_REPR.maxlevel, _REPR.maxlist, _REPR.maxdict, _REPR.maxstring, _REPR.maxother = 3, 8, 8, 60, 60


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


def short_repr(value: Any) -> str:
    """`repr(value)` cut to a few dozen characters and three levels, for error messages."""
    return _REPR.repr(value)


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
    """Unpack one message map, checking its size, nesting and (when `versioned`) its schema version.

    Args:
        payload: the raw message.
        max_bytes: the largest payload accepted (also the limit of one str or bin inside it).
        versioned: require `"v": SCHEMA_VERSION`.

    Raises:
        WireError: `bad_request` for a payload that is too large, not one msgpack map, nested
            deeper than `MAX_DEPTH`, holds more than `MAX_ITEMS` items or an ext type, or has
            the wrong version.
    """
    if not isinstance(payload, bytes | bytearray | memoryview):
        raise bad_request(f"payload must be bytes, got {type(payload).__name__}")
    size = payload.nbytes if isinstance(payload, memoryview) else len(payload)
    if size > max_bytes:
        raise bad_request(f"payload of {size} bytes exceeds the limit of {max_bytes} bytes")
    budget = _ItemBudget(MAX_ITEMS)
    try:
        obj = msgpack.unpackb(
            payload,
            raw=False,
            strict_map_key=True,
            max_str_len=max_bytes,
            max_bin_len=max_bytes,
            max_array_len=MAX_CONTAINER_LEN,
            max_map_len=MAX_CONTAINER_LEN,
            max_ext_len=0,  # also refuses the built-in timestamp ext (-1)
            ext_hook=_refuse_ext,
            list_hook=budget.take,
            object_hook=budget.take,
        )
    except WireError:
        raise
    except msgpack.StackError:  # deeper than msgpack's own stack (1024)
        raise bad_request(f"payload nests maps and lists more than {MAX_DEPTH} deep") from None
    except Exception as exc:  # msgpack raises many types on garbage (ExtraData, ValueError, ...)
        raise bad_request(f"payload is not one msgpack map ({type(exc).__name__}: {exc})") from None
    if not isinstance(obj, dict):
        raise bad_request(f"payload must be a msgpack map, got {type(obj).__name__}")
    check_depth(obj, MAX_DEPTH)
    v = obj.get("v")
    if versioned and (type(v) is not int or v != SCHEMA_VERSION):
        raise bad_request(
            f"unsupported schema version v={short_repr(v)} (this build speaks v={SCHEMA_VERSION})"
        )
    return obj


class _ItemBudget:
    """msgpack's list and map hook: counts containers and their items as they complete."""

    def __init__(self, limit: int) -> None:
        self.left = limit

    def take(self, container: list | dict) -> list | dict:
        self.left -= 1 + len(container)
        if self.left < 0:
            raise bad_request(f"payload holds more than {MAX_ITEMS} lists, maps and items in them")
        return container


def _refuse_ext(code: int, data: bytes) -> Any:
    raise bad_request(f"payload holds a msgpack ext type ({code}); the wire format has none")


def check_depth(obj: Any, limit: int) -> None:
    """Refuse maps and lists nested more than `limit` deep, without recursing (root map: 1)."""
    level, depth = [obj], 1
    while level:
        if depth > limit:
            raise bad_request(f"payload nests maps and lists more than {limit} deep")
        deeper: list = []
        for container in level:
            values = container.values() if type(container) is dict else container
            deeper += [x for x in values if type(x) is list or type(x) is dict]
        level, depth = deeper, depth + 1


def decode_array(obj: Any, name: str, dtype: np.dtype) -> np.ndarray:
    """Decode an ndarray map into a read-only array of `dtype`, validating every part.

    Args:
        obj: the unpacked `{"dtype", "shape", "data"}` map.
        name: the field's path, for error messages (`"ParticleSnapshot.points"`).
        dtype: the dtype the field declares; the map's dtype string must be one of its spellings.

    Raises:
        WireError: `bad_request` naming `name` and what is wrong.
    """
    if not isinstance(obj, dict):
        raise bad_request(
            f"{name}: an ndarray must be a map {{dtype, shape, data}}, got {type(obj).__name__}"
        )
    for key in ("dtype", "shape", "data"):
        if key not in obj:
            raise bad_request(f"{name}: ndarray map lacks {key!r}")
    wire_dtype, shape, data = obj["dtype"], obj["shape"], obj["data"]
    if type(wire_dtype) is not str or wire_dtype not in wire_spellings(dtype):
        raise bad_request(f"{name}: dtype must be {dtype.str!r}, got {short_repr(wire_dtype)}")
    if type(shape) is not list or len(shape) > MAX_NDIM:
        raise bad_request(
            f"{name}: shape must be a list of at most {MAX_NDIM} ints, got {short_repr(shape)}"
        )
    if not all(type(d) is int and d >= 0 for d in shape):  # bool is not a dimension
        raise bad_request(f"{name}: shape must hold non-negative ints, got {short_repr(shape)}")
    if math.prod(max(d, 1) for d in shape) > MAX_ELEMENTS:
        raise bad_request(f"{name}: shape {shape} exceeds {MAX_ELEMENTS} elements")
    if not isinstance(data, bytes | bytearray):
        raise bad_request(f"{name}: data must be bin, got {type(data).__name__}")
    expected = math.prod(shape) * dtype.itemsize  # Python ints: no overflow
    if len(data) != expected:
        raise bad_request(
            f"{name}: shape {shape} of {dtype.str} needs {expected} bytes, data has {len(data)}"
        )
    return np.frombuffer(data, dtype=dtype).reshape(tuple(shape))


@functools.lru_cache(maxsize=64)
def wire_spellings(dtype: np.dtype) -> frozenset[str]:
    """The dtype strings accepted for `dtype`: its `str` and, for one-byte types, `<` and `=` too."""
    if dtype.byteorder == "|":  # byte order is moot ("|u1"); a SPEC writer may still say "<u1"
        code = dtype.str[1:]
        return frozenset({dtype.str, f"<{code}", f"={code}"})
    return frozenset({dtype.str})

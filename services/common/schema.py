"""Declarative message schema: typed dataclass fields that know how to travel over the wire.

A message class is a `@message` dataclass whose fields are declared with `array(...)`,
`scalar(...)`, `nested(...)`; `Message.encode()` and `Message.decode()` walk those declarations.
Array shapes name their dimensions (`("N", 3)`); a name binds to one size across the arrays of one
message, which is how "`material` has as many rows as `points`" is checked without hand-written
code. An array may declare a `bound` (coordinates in metres): decoding refuses larger magnitudes.
Classes add cross-field rules in `_validate()`.
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, field
from typing import Any, ClassVar, TypeVar

import numpy as np

from services.common import codec
from services.common.codec import WireError, bad_request

_REQUIRED = dataclasses.MISSING
M = TypeVar("M", bound="Message")


@dataclass(frozen=True)
class ArraySpec:
    dtype: np.dtype
    shape: tuple[int | str | None, ...] | None  # None: any shape; str: a named dimension
    finite: bool
    optional: bool
    bound: float | None = None  # decode refuses |x| > bound (float arrays)


@dataclass(frozen=True)
class ScalarSpec:
    types: tuple[type, ...]
    choices: frozenset | None
    optional: bool
    finite: bool


@dataclass(frozen=True)
class NestedSpec:
    cls: type
    many: bool
    optional: bool


def array(
    dtype: str,
    shape: tuple[int | str | None, ...] | None,
    *,
    optional: bool = False,
    finite: bool = True,
    wire: str | None = None,
    bound: float | None = None,
):
    """An ndarray field; `finite=True` rejects NaN/inf on decode for float dtypes.

    `bound` (for positions: metres) makes decode refuse any element of a float array with
    `|x| > bound`.
    """
    spec = ArraySpec(np.dtype(dtype), shape, finite, optional, bound)
    return field(default=None if optional else _REQUIRED, metadata={"spec": spec, "wire": wire})


def scalar(
    types: type | tuple[type, ...],
    default: Any = _REQUIRED,
    *,
    choices: set | None = None,
    optional: bool = False,
    wire: str | None = None,
    factory: Any = None,
):
    """A msgpack scalar / list / map field. `optional` allows None."""
    types = types if isinstance(types, tuple) else (types,)
    spec = ScalarSpec(types, frozenset(choices) if choices else None, optional, True)
    if factory is not None:
        return field(default_factory=factory, metadata={"spec": spec, "wire": wire})
    if optional and default is _REQUIRED:
        default = None
    return field(default=default, metadata={"spec": spec, "wire": wire})


def nested(cls: type, *, many: bool = False, optional: bool = False, wire: str | None = None):
    """A field holding another message (or a list of them when `many`)."""
    spec = NestedSpec(cls, many, optional)
    if many:
        return field(default_factory=list, metadata={"spec": spec, "wire": wire})
    return field(default=None if optional else _REQUIRED, metadata={"spec": spec, "wire": wire})


@dataclass(frozen=True)
class _Field:
    name: str
    wire: str
    spec: ArraySpec | ScalarSpec | NestedSpec


class Message:
    """Base of every wire message. Subclasses are created with the `@message` decorator."""

    NAME: ClassVar[str]
    MAX_BYTES: ClassVar[int] = 16 << 20
    ENVELOPE: ClassVar[bool] = True  # carries "v" and "stamp"
    #: a decoded message without a stamp is refused (``unsafe``) instead of stamped on arrival:
    #: a receiver that checks staleness must see the sender's clock, never its own
    STAMP_REQUIRED: ClassVar[bool] = False
    _fields: ClassVar[tuple[_Field, ...]]

    # --- encoding -------------------------------------------------------------------------
    def encode(self) -> bytes:
        """This message as one msgpack map (bytes)."""
        enc = codec.Encoder()
        self._encode_into(enc, envelope=self.ENVELOPE)
        return enc.bytes()

    def _encode_into(self, enc: codec.Encoder, envelope: bool) -> None:
        items = [(f, getattr(self, f.name)) for f in self._fields]
        items = [(f, v) for f, v in items if v is not None]
        enc.map_header(len(items) + (2 if envelope else 0))
        if envelope:
            enc.value("v")
            enc.value(codec.SCHEMA_VERSION)
            enc.value("stamp")
            enc.value(float(self.stamp))
        dims: dict[str, int] = {}
        for f, value in items:
            enc.value(f.wire)
            spec = f.spec
            if isinstance(spec, ArraySpec):
                arr = codec.to_wire_array(value, spec.dtype)
                _check_shape(self.NAME, f.name, arr.shape, spec.shape, dims)
                enc.array(arr)
            elif isinstance(spec, NestedSpec):
                if spec.many:
                    enc.chunks.append(enc._packer.pack_array_header(len(value)))
                    for item in value:
                        item._encode_into(enc, envelope=False)
                else:
                    value._encode_into(enc, envelope=value.ENVELOPE)
            else:
                enc.value(value)

    # --- decoding -------------------------------------------------------------------------
    @classmethod
    def decode(cls: type[M], payload: bytes | bytearray | memoryview) -> M:
        """Decode and validate a payload; raises `WireError("bad_request", ...)` on any fault."""
        return cls.from_wire(codec.unpack(payload, cls.MAX_BYTES, versioned=cls.ENVELOPE))

    @classmethod
    def from_wire(cls: type[M], obj: Any, path: str = "") -> M:
        """Build a message from an unpacked msgpack map, validating every field."""
        where = path or cls.NAME
        if not isinstance(obj, dict):
            raise bad_request(f"{where}: must be a map, got {type(obj).__name__}")
        kwargs: dict[str, Any] = {}
        dims: dict[str, int] = {}
        for f in cls._fields:
            name = f"{where}.{f.wire}"
            spec = f.spec
            if f.wire not in obj or obj[f.wire] is None:
                if not spec.optional and not (isinstance(spec, NestedSpec) and spec.many):
                    if not _has_default(cls, f.name):
                        raise bad_request(f"{name}: required field is missing")
                continue
            raw = obj[f.wire]
            if isinstance(spec, ArraySpec):
                arr = codec.decode_array(raw, name, spec.dtype)
                _check_shape(where, f.wire, arr.shape, spec.shape, dims)
                _check_values(name, arr, spec)
                kwargs[f.name] = arr
            elif isinstance(spec, NestedSpec):
                if spec.many:
                    if not isinstance(raw, list):
                        raise bad_request(f"{name}: must be a list")
                    kwargs[f.name] = [
                        spec.cls.from_wire(item, f"{name}[{i}]") for i, item in enumerate(raw)
                    ]
                else:
                    kwargs[f.name] = spec.cls.from_wire(raw, name)
            else:
                kwargs[f.name] = _check_scalar(name, raw, spec)
        if cls.STAMP_REQUIRED and "stamp" not in obj:
            raise WireError("unsafe", f"{where}: a {cls.NAME} needs the sender's stamp")
        if cls.ENVELOPE and "stamp" in obj:
            kwargs["stamp"] = _check_scalar(
                f"{where}.stamp", obj["stamp"], ScalarSpec((float,), None, False, True)
            )
        try:
            msg = cls(**kwargs)
        except (TypeError, ValueError) as exc:
            raise bad_request(f"{where}: {exc}") from None
        return msg

    def __post_init__(self) -> None:
        try:
            self._validate()
        except codec.WireError:
            raise
        except ValueError as exc:
            raise bad_request(f"{self.NAME}: {exc}") from None

    def _validate(self) -> None:
        """Cross-field rules; raise ValueError with a clear message."""

    @classmethod
    def encoding(cls) -> str:
        """The Zenoh encoding string of this message type."""
        return f"application/msgpack;pf.{cls.NAME}.v{codec.SCHEMA_VERSION}"


def _has_default(cls: type, name: str) -> bool:
    f = cls.__dataclass_fields__[name]
    return f.default is not _REQUIRED or f.default_factory is not _REQUIRED


def _check_shape(where: str, name: str, shape: tuple[int, ...], spec_shape, dims: dict[str, int]):
    if spec_shape is None:
        return
    if len(shape) != len(spec_shape):
        raise bad_request(f"{where}.{name}: expected {len(spec_shape)} dims {spec_shape}, got {shape}")
    for size, want in zip(shape, spec_shape, strict=True):
        if want is None:
            continue
        if isinstance(want, int):
            if size != want:
                raise bad_request(f"{where}.{name}: expected shape {spec_shape}, got {shape}")
        elif dims.setdefault(want, size) != size:
            raise bad_request(
                f"{where}.{name}: dimension {want}={size} disagrees with {want}={dims[want]} "
                f"of an earlier field (shape {shape})"
            )


def _check_values(name: str, arr: np.ndarray, spec: ArraySpec) -> None:
    """Refuse NaN / inf (when `spec.finite`) and values beyond `spec.bound` in a float array."""
    if arr.dtype.kind != "f" or not arr.size or not (spec.finite or spec.bound is not None):
        return
    lo, hi = float(arr.min()), float(arr.max())  # NaN propagates; cheaper than np.isfinite(arr)
    if spec.finite and not (math.isfinite(lo) and math.isfinite(hi)):
        raise bad_request(f"{name}: contains NaN or infinite values")
    if spec.bound is not None and not (-spec.bound <= lo and hi <= spec.bound):
        raise bad_request(f"{name}: values must lie within +-{spec.bound:g}, got [{lo:g}, {hi:g}]")


def _check_scalar(name: str, raw: Any, spec: ScalarSpec) -> Any:
    if float in spec.types and isinstance(raw, int) and not isinstance(raw, bool):
        raw = float(raw)
    if bool not in spec.types and isinstance(raw, bool):
        raise bad_request(f"{name}: expected {_type_names(spec)}, got bool")
    if not isinstance(raw, spec.types):
        raise bad_request(f"{name}: expected {_type_names(spec)}, got {type(raw).__name__}")
    if isinstance(raw, float) and spec.finite and not math.isfinite(raw):
        raise bad_request(f"{name}: must be finite, got {raw}")
    if spec.choices is not None and not _is_choice(raw, spec.choices):
        raise bad_request(f"{name}: must be one of {sorted(spec.choices)}, got {codec.short_repr(raw)}")
    return raw


def _is_choice(raw: Any, choices: frozenset) -> bool:
    try:
        return raw in choices
    except TypeError:  # an unhashable value (a list or map) is no choice
        return False


def _type_names(spec: ScalarSpec) -> str:
    return " or ".join(t.__name__ for t in spec.types)


_REGISTRY: dict[str, type[Message]] = {}


def message(name: str | None = None, *, max_bytes: int | None = None, envelope: bool = True):
    """Class decorator: make a keyword-only dataclass message and register it by name."""

    def wrap(cls):
        if envelope:
            cls.__annotations__ = {**cls.__annotations__, "stamp": "float"}
            cls.stamp = field(default_factory=time.time, metadata={"spec": None, "wire": "stamp"})
        cls = dataclass(kw_only=True, eq=False)(cls)
        cls.NAME = name or cls.__name__
        cls.ENVELOPE = envelope
        if max_bytes is not None:
            cls.MAX_BYTES = max_bytes
        cls._fields = tuple(
            _Field(f.name, f.metadata.get("wire") or f.name, f.metadata["spec"])
            for f in dataclasses.fields(cls)
            if f.metadata.get("spec") is not None
        )
        _REGISTRY[cls.NAME] = cls
        return cls

    return wrap


def registry() -> dict[str, type[Message]]:
    """Every registered message class by name."""
    return dict(_REGISTRY)

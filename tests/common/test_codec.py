"""The msgpack codec (``services/common/codec.py``): one map per message, arrays as
``{dtype, shape, data}``, bounded decoding, every fault a ``WireError("bad_request")``
(``test_codec_hardening.py`` holds the hostile payloads)."""

from __future__ import annotations

import msgpack
import numpy as np
import pytest

from services.common import codec
from services.common.codec import WireError


def packed(obj) -> bytes:
    return msgpack.packb(obj, use_bin_type=True)


def test_an_array_travels_once_and_comes_back_read_only():
    arr = np.arange(12, dtype=np.float32).reshape(4, 3)
    enc = codec.Encoder()
    enc.map_header(2)
    enc.value("v")
    enc.value(codec.SCHEMA_VERSION)
    enc.value("points")
    enc.array(arr)
    obj = codec.unpack(enc.bytes(), max_bytes=1 << 20)
    back = codec.decode_array(obj["points"], "points", np.dtype("<f4"))
    np.testing.assert_array_equal(back, arr)
    assert not back.flags.writeable and back.dtype == np.dtype("<f4")


def test_to_wire_array_copies_only_when_needed():
    arr = np.zeros((3, 3), np.float32)
    assert codec.to_wire_array(arr, np.dtype("<f4")) is arr
    assert codec.to_wire_array(arr.T[::2], np.dtype("<f4")).flags.c_contiguous
    assert codec.to_wire_array([1, 2], np.dtype("<f4")).dtype == np.float32


@pytest.mark.parametrize("payload", [packed([1, 2]), packed({"v": 2}), b"\xc1", packed({"v": 1, "x": "y" * 100})])
def test_a_bad_payload_is_a_bad_request(payload):
    with pytest.raises(WireError) as err:
        codec.unpack(payload, max_bytes=64)
    assert err.value.code == "bad_request"


@pytest.mark.parametrize("field", [
    {"dtype": "<f8", "shape": [1], "data": b"\0" * 8},  # another dtype than the field's
    {"dtype": "<f4", "shape": [2], "data": b"\0" * 4},  # bytes disagree with the shape
    {"dtype": "<f4", "shape": [-1], "data": b""},
    "not a map",
])
def test_an_array_that_does_not_match_its_field_is_refused_by_name(field):
    with pytest.raises(WireError, match="Thing.points"):
        codec.decode_array(field, "Thing.points", np.dtype("<f4"))


def test_error_codes_are_the_specs():
    assert codec.ERROR_CODES == {"bad_request", "unknown_model", "overloaded", "not_ready", "unsafe", "internal"}
    assert codec.bad_request("x").code == "bad_request"

"""Hardened decoding: every class of malformed payload the fuzzer found raises `WireError`.

Each test builds a bad payload from a valid message of one type with msgpack alone, checks that
decoding it raises `WireError("bad_request")` naming what was wrong, and that the valid message of
the same type still round-trips. Real encode / decode, no mocks.
"""

from __future__ import annotations

import time

import msgpack
import numpy as np
import pytest

from services.common import codec
from services.common import messages as m
from services.common import samples
from services.common.buscheck import same
from services.common.codec import WireError

_SPLICE = "\x00splice\x00"  # a placeholder string, replaced by hand-written msgpack bytes


def _map(msg: m.Message) -> dict:
    return msgpack.unpackb(msg.encode(), raw=False)


def _pack(obj: dict, splice: bytes | None = None) -> bytes:
    """`obj` packed; the `_SPLICE` placeholder (if any) replaced by the raw bytes `splice`."""
    payload = msgpack.packb(obj, use_bin_type=True)
    if splice is not None:
        payload = payload.replace(msgpack.packb(_SPLICE), splice)
    return payload


def _refused(cls: type[m.Message], payload: bytes, match: str) -> WireError:
    with pytest.raises(WireError, match=match) as err:
        cls.decode(payload)
    assert err.value.code == "bad_request"
    return err.value


def _round_trips(msg: m.Message) -> None:
    assert same(msg, type(msg).decode(msg.encode()))


def _sample(cls: type[m.Message]) -> m.Message:
    return next(x for x in samples.all_messages() if type(x) is cls)


def _snapshot() -> m.ParticleSnapshot:
    return samples.snapshot(n=10, m_ee=2)


def _goal() -> m.Goal:
    return m.Goal(scene="demo", points=samples.snapshot(n=10).points.copy())


# --- nesting ---------------------------------------------------------------------------------


@pytest.mark.parametrize("depth", [33, 1000, 1023, 3000])  # 1023 and up: past msgpack's own stack
def test_deep_nesting_in_a_shape_is_refused(depth):
    obj = _map(_snapshot())
    obj["points"]["shape"] = _SPLICE
    _refused(m.ParticleSnapshot, _pack(obj, b"\x91" * depth + b"\x03"), "nests maps and lists more than")
    _round_trips(_snapshot())


def test_deep_nesting_in_a_free_form_field_is_refused_and_the_limit_is_exact():
    card = _sample(m.ModelCard)
    obj = _map(card)
    obj["config"] = _SPLICE
    # the root map is level 1, `config` level 2: MAX_DEPTH - 1 nested maps in it reach MAX_DEPTH
    inner = b"\x81\xa1k" * (codec.MAX_DEPTH - 2) + b"\x80"
    back = m.ModelCard.decode(_pack(obj, inner))
    assert isinstance(back.config, dict)
    _refused(m.ModelCard, _pack(obj, b"\x81\xa1k" + inner), "more than 32 deep")
    _refused(m.ModelCard, _pack(obj, b"\x91" * 1000 + b"\xc0"), "more than 32 deep")
    _round_trips(card)


def test_payloads_of_many_small_containers_are_refused_early():
    payload = msgpack.packb({"v": 1, "pad": [[[]] * 65536] * 16})
    t0 = time.perf_counter()
    _refused(m.Stats, payload, "lists, maps and items")
    assert time.perf_counter() - t0 < 1.0
    _refused(m.Stats, msgpack.packb({"v": 1, "pad": [0] * (codec.MAX_CONTAINER_LEN + 1)}), "max_array_len")
    _round_trips(_sample(m.Stats))


def test_ext_types_are_refused():
    obj = _map(_snapshot())
    for ext in (b"\xd4\x05\x00", b"\xc7\x00\x05", b"\xd6\xff\x00\x00\x00\x01"):  # ext, empty ext, timestamp
        obj["extra"] = _SPLICE
        _refused(m.ParticleSnapshot, _pack(obj, ext), "ext")
    _round_trips(_snapshot())


# --- array sizes -----------------------------------------------------------------------------


@pytest.mark.parametrize("shape, data", [
    ([2**62, 4], b""),  # 2**62 * 4 * 4 bytes wraps to 0 in int64
    ([2**61, 8], b""),
    ([4, 2**62], b""),
    ([2**64 - 1, 0], b""),  # zero elements, but an absurd dimension
    ([2**62, 4], b"\x00" * 120),
])
def test_shapes_whose_byte_count_overflows_are_refused(shape, data):
    obj = _map(_snapshot())
    obj["points"].update(shape=shape, data=data)
    _refused(m.ParticleSnapshot, _pack(obj), r"ParticleSnapshot\.points: shape .* (exceeds|needs)")
    _round_trips(_snapshot())


@pytest.mark.parametrize("shape", [[True, 3], [10, True], [False], [10.0, 3], [-1, 3], ["10", 3],
                                   [None, 3], [[10], 3], [1] * 9, "10,3", None])
def test_shape_dimensions_must_be_plain_non_negative_ints(shape):
    obj = _map(_snapshot())
    obj["points"]["shape"] = shape
    err = _refused(m.ParticleSnapshot, _pack(obj), r"ParticleSnapshot\.points: shape must")
    assert len(err.message) < 200
    _round_trips(_snapshot())


# --- dtypes ----------------------------------------------------------------------------------


@pytest.mark.parametrize("dtype", [",f4", "f4,f4", "(2,)f4", "[('a', '<f4')]", "<f8", ">f4", "f4", "float32",
                                   "O", "V4", "<U1", "", " <f4", 3, None, True, ["<f4"], b"<f4"])
def test_only_the_declared_dtype_string_is_accepted(dtype):
    obj = _map(_snapshot())
    obj["points"]["dtype"] = dtype
    _refused(m.ParticleSnapshot, _pack(obj), r"ParticleSnapshot\.points: dtype must be '<f4'")
    _round_trips(_snapshot())


def test_one_byte_dtypes_accept_either_byte_order_mark():
    obj = _map(_snapshot())
    assert obj["material"]["dtype"] == "|u1"
    for spelling in ("<u1", "=u1"):
        obj["material"]["dtype"] = spelling
        back = m.ParticleSnapshot.decode(_pack(obj))
        np.testing.assert_array_equal(back.material, _snapshot().material)
    obj["material"]["dtype"] = ">u2"
    _refused(m.ParticleSnapshot, _pack(obj), r"material: dtype must be '\|u1'")


# --- point sets and coordinates ---------------------------------------------------------------


def test_a_goal_without_points_is_refused():
    obj = _map(_goal())
    obj["points"].update(shape=[0, 3], data=b"")
    _refused(m.Goal, _pack(obj), r"Goal: points: needs K >= 1 points, got shape \(0, 3\)")
    with pytest.raises(WireError, match="K >= 1"):
        m.Goal(points=np.zeros((0, 3), np.float32))
    with pytest.raises(WireError, match="P >= 1"):
        m.Goal(object_ids=np.zeros(0, np.uint16), object_pose=np.zeros((0, 4, 4)))
    _round_trips(_goal())


def test_a_rollout_request_with_an_empty_goal_is_refused():
    req = _sample(m.RolloutRequest)
    obj = _map(req)
    obj["goal"].update(shape=[0, 3], data=b"")
    _refused(m.RolloutRequest, _pack(obj), "goal: needs K >= 1 points")
    _round_trips(req)


@pytest.mark.parametrize("value", [m.MAX_COORD_M * 2, -1e30, 3.4e38])
def test_positions_beyond_the_bound_are_refused(value):
    obj = _map(_goal())
    pts = np.zeros((4, 3), np.float32)
    pts[2, 1] = value
    obj["points"].update(shape=[4, 3], data=pts.tobytes())
    _refused(m.Goal, _pack(obj), r"Goal\.points: values must lie within \+-1e\+06")
    obj = _map(_snapshot())
    obj["ee_points"]["data"] = np.full((2, 3), value, np.float32).tobytes()
    _refused(m.ParticleSnapshot, _pack(obj), r"ParticleSnapshot\.ee_points: values must lie within")
    pts[2, 1] = m.MAX_COORD_M  # on the bound is fine
    obj = _map(_goal())
    obj["points"].update(shape=[4, 3], data=pts.tobytes())
    assert m.Goal.decode(_pack(obj)).points[2, 1] == m.MAX_COORD_M
    _round_trips(_goal())


def test_nan_and_inf_positions_are_still_refused_as_such():
    obj = _map(_goal())
    for bad in (np.nan, np.inf):
        obj["points"]["data"] = np.full((10, 3), bad, np.float32).tobytes()
        _refused(m.Goal, _pack(obj), "NaN or infinite")
    _round_trips(_goal())


# --- the envelope ------------------------------------------------------------------------------


@pytest.mark.parametrize("payload", [None, "a str", 3, [1, 2]])
def test_a_payload_that_is_not_bytes_is_refused(payload):
    _refused(m.Goal, payload, "payload must be bytes")
    _round_trips(_goal())


@pytest.mark.parametrize("v", [True, 1.0, "1", [1], [[[1]]]])
def test_the_version_must_be_the_int_1(v):
    obj = _map(_goal())
    obj["v"] = v
    err = _refused(m.Goal, _pack(obj), "unsupported schema version")
    assert len(err.message) < 120
    _round_trips(_goal())

"""Codec and message tests: round trips, an independent SPEC decoder, and every malformation."""

from __future__ import annotations

import math

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from services.common import messages as m
from services.common import samples
from services.common.buscheck import same
from services.common.codec import WireError

finite_f4 = st.floats(-1e6, 1e6, allow_nan=False, width=32)


@st.composite
def snapshots(draw):
    n = draw(st.integers(0, 64))
    k = draw(st.integers(0, 8))
    n_obj = draw(st.integers(1, 4))
    ids = np.array(draw(st.lists(st.integers(0, n_obj - 1), min_size=n, max_size=n)), dtype=np.uint16)
    return m.ParticleSnapshot(
        seq=draw(st.integers(0, 2**40)),
        scene=draw(st.from_regex(r"[A-Za-z0-9_-]{1,12}", fullmatch=True)),
        points=draw(hnp.arrays(np.float32, (n, 3), elements=finite_f4)),
        material=draw(hnp.arrays(np.uint8, (n,))),
        object_id=ids,
        objects=[m.ObjectInfo(id=i, name=f"o{i}", material=draw(st.integers(0, 4))) for i in range(n_obj)],
        ee_points=draw(hnp.arrays(np.float32, (k, 3), elements=finite_f4)),
        source=draw(st.sampled_from(sorted(m.SOURCES))),
        stamp=draw(st.floats(0, 2e9)),
    )


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(snapshots())
def test_snapshot_round_trips(snap):
    back = m.ParticleSnapshot.decode(snap.encode())
    assert same(snap, back)
    assert back.stamp == snap.stamp


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(snapshots(), st.integers(1, 6), st.integers(1, 6), st.sampled_from([3, 6]),
       st.sampled_from(["final", "trajectory"]))
def test_rollout_request_round_trips(snap, b, h, a, ret):
    actions = np.random.default_rng(b * h).normal(size=(b, h, a)).astype(np.float32)
    req = m.RolloutRequest(state=snap, actions=actions, return_=ret)
    back = m.RolloutRequest.decode(req.encode())
    assert same(req, back) and same(req.state, back.state)


@settings(max_examples=40, deadline=None)
@given(hnp.arrays(np.float32, hnp.array_shapes(min_dims=3, max_dims=4, max_side=5).map(lambda s: (*s[:-1], 3)),
                  elements=finite_f4))
def test_rollout_reply_round_trips_any_states_shape(states):
    reply = m.RolloutReply(model="pf", states=states, compute_s=0.5)
    assert same(reply, m.RolloutReply.decode(reply.encode()))


@pytest.mark.parametrize("msg", samples.all_messages(), ids=lambda x: type(x).NAME)
def test_every_message_round_trips(msg):
    assert same(msg, type(msg).decode(msg.encode()))


def spec_decode(payload: bytes) -> dict:
    """A decoder written from SPEC section 4 alone: msgpack + numpy, no project code."""
    obj = msgpack.unpackb(payload, raw=False)
    assert obj["v"] == 1

    def walk(x):
        if isinstance(x, dict) and set(x) == {"dtype", "shape", "data"}:
            return np.frombuffer(x["data"], dtype=np.dtype(x["dtype"])).reshape(x["shape"])
        if isinstance(x, dict):
            return {k: walk(v) for k, v in x.items()}
        if isinstance(x, list):
            return [walk(v) for v in x]
        return x

    return walk(obj)


def test_independent_decoder_reads_what_the_project_writes():
    snap = samples.snapshot(n=120, m_ee=7, seed=4)
    out = spec_decode(snap.encode())
    assert out["points"].dtype == np.dtype("<f4") and out["points"].shape == (120, 3)
    np.testing.assert_array_equal(out["points"], snap.points)
    np.testing.assert_array_equal(out["material"], snap.material)
    assert out["object_id"].dtype == np.dtype("<u2")
    assert out["objects"][1] == {"id": 1, "name": "rope", "material": 3, "present": True}
    assert out["source"] == "sim-truth" and isinstance(out["stamp"], float)


def test_project_reads_what_a_spec_writer_writes():
    """A payload built by hand from SPEC (msgpack + numpy) decodes in the project."""
    pts = np.arange(12, dtype="<f4").reshape(4, 3)

    def nd(a):
        return {"dtype": a.dtype.str, "shape": list(a.shape), "data": a.tobytes()}

    payload = msgpack.packb({
        "v": 1, "stamp": 12.5, "seq": 9, "scene": "lab", "points": nd(pts),
        "material": nd(np.array([1, 1, 2, 2], "u1")), "object_id": nd(np.array([0, 0, 1, 1], "<u2")),
        "objects": [{"id": 0, "name": "box", "material": 1}, {"id": 1, "name": "sand", "material": 2}],
        "ee_points": nd(np.zeros((2, 3), "<f4")), "source": "replay", "extra_future_field": [1, 2],
    })
    snap = m.ParticleSnapshot.decode(payload)
    np.testing.assert_array_equal(snap.points, pts)
    assert snap.objects[1].name == "sand" and snap.stamp == 12.5 and snap.objects[0].present


def _snapshot_map(**changes) -> dict:
    obj = msgpack.unpackb(samples.snapshot(n=10, m_ee=2).encode(), raw=False)
    obj.update(changes)
    return obj


def _nd(a, dtype=None, shape=None, data=None):
    return {"dtype": dtype or a.dtype.str, "shape": shape if shape is not None else list(a.shape),
            "data": data if data is not None else a.tobytes()}


MALFORMED = {
    "garbage": b"\x00\xffnot msgpack at all\xc1",
    "truncated": samples.snapshot().encode()[:100],
    "not_a_map": msgpack.packb([1, 2, 3]),
    "wrong_v": msgpack.packb(_snapshot_map(v=2)),
    "missing_v": msgpack.packb({k: v for k, v in _snapshot_map().items() if k != "v"}),
    "missing_field": msgpack.packb({k: v for k, v in _snapshot_map().items() if k != "points"}),
    "wrong_dtype": msgpack.packb(_snapshot_map(points=_nd(np.zeros((10, 3), "<f8")))),
    "big_endian": msgpack.packb(_snapshot_map(points=_nd(np.zeros((10, 3), ">f4")))),
    "bad_dtype_string": msgpack.packb(_snapshot_map(points=_nd(np.zeros((10, 3), "<f4"), dtype="zz9"))),
    "data_size_mismatch": msgpack.packb(_snapshot_map(points=_nd(np.zeros((10, 3), "<f4"), shape=[11, 3]))),
    "mismatched_rows": msgpack.packb(_snapshot_map(material=_nd(np.ones(9, "u1")))),
    "wrong_width": msgpack.packb(_snapshot_map(points=_nd(np.zeros((10, 4), "<f4")))),
    "nan": msgpack.packb(_snapshot_map(points=_nd(np.full((10, 3), np.nan, "<f4")))),
    "inf": msgpack.packb(_snapshot_map(ee_points=_nd(np.full((2, 3), np.inf, "<f4")))),
    "wrong_scalar_type": msgpack.packb(_snapshot_map(seq="nine")),
    "bad_choice": msgpack.packb(_snapshot_map(source="guess")),
    "unknown_object_id": msgpack.packb(_snapshot_map(objects=[{"id": 0, "name": "box", "material": 1}])),
    "nan_stamp": msgpack.packb(_snapshot_map(stamp=math.nan)),
}


@pytest.mark.parametrize("kind", sorted(MALFORMED))
def test_malformed_payloads_raise_bad_request(kind):
    with pytest.raises(WireError) as err:
        m.ParticleSnapshot.decode(MALFORMED[kind])
    assert err.value.code == "bad_request"
    assert err.value.message


def test_oversized_payload_is_refused_before_unpacking(monkeypatch):
    monkeypatch.setattr(m.ParticleSnapshot, "MAX_BYTES", 1000)
    with pytest.raises(WireError, match="exceeds the limit"):
        m.ParticleSnapshot.decode(samples.snapshot(n=300).encode())


def test_cross_field_rules():
    snap = samples.snapshot(n=10)
    with pytest.raises(WireError, match="needs a goal"):
        m.RolloutRequest(state=snap, actions=np.zeros((2, 3, 3), np.float32), return_="cost")
    with pytest.raises(WireError, match="length"):
        m.RobotCommand(kind="joints", value=np.zeros(3))
    with pytest.raises(WireError, match="needs points, object_pose or area"):
        m.Goal()
    with pytest.raises(WireError, match="radius > 0"):
        m.Goal(area=np.array([0.1, 0.0, 0.0, 0.8]))
    with pytest.raises(WireError, match="share <= 1"):
        m.Goal(area=np.array([0.1, 0.0, 0.1, 1.2]))
    with pytest.raises(WireError, match="area: "):
        m.Goal(area=np.array([0.1, 0.0, 0.1]))
    goal = m.Goal.decode(m.Goal(area=np.array([0.1, -0.2, 0.1, 0.8])).encode())
    assert goal.area.tolist() == [0.1, -0.2, 0.1, 0.8] and goal.points is None
    # encode also checks shapes agree across fields
    bad = samples.snapshot(n=10)
    bad.material = np.ones(9, np.uint8)
    with pytest.raises(WireError, match="disagrees"):
        bad.encode()


def test_decoded_arrays_are_read_only_views():
    snap = m.ParticleSnapshot.decode(samples.snapshot().encode())
    with pytest.raises(ValueError):
        snap.points[0, 0] = 1.0


def test_error_reply_has_exactly_v_code_message():
    payload = m.ErrorReply(code="overloaded", message="queue full").encode()
    assert msgpack.unpackb(payload) == {"v": 1, "code": "overloaded", "message": "queue full"}
    with pytest.raises(ValueError):
        m.WireError("not_a_code", "x")

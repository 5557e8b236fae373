"""The declarative message schema (``services/common/schema.py``): fields that know their wire form,
named dimensions bound across arrays, bounds, choices, optional and nested fields."""

from __future__ import annotations

import msgpack
import numpy as np
import pytest

from services.common import schema
from services.common.codec import WireError
from services.common.schema import Message, array, message, nested, scalar


@message("TestPart")
class Part(Message):
    name: str = scalar(str)


@message("TestCloud")
class Cloud(Message):
    points: np.ndarray = array("<f4", ("N", 3), bound=10.0)
    material: np.ndarray = array("u1", ("N",))
    kind: str = scalar(str, "a", choices={"a", "b"})
    note: str | None = scalar(str, optional=True)
    parts: list = nested(Part, many=True)


# decoding needs no registry: keep these test classes out of the wire registry (``message_types``)
for _name in ("TestPart", "TestCloud"):
    schema._REGISTRY.pop(_name)


def cloud(n: int = 4, **kw) -> Cloud:
    return Cloud(points=np.zeros((n, 3), np.float32), material=np.ones(n, np.uint8), **kw)


def test_a_message_round_trips_with_its_envelope():
    c = cloud(parts=[Part(name="box")], note="hi")
    back = Cloud.decode(c.encode())
    np.testing.assert_array_equal(back.points, c.points)
    assert back.kind == "a" and back.note == "hi" and back.parts[0].name == "box" and back.stamp == c.stamp
    assert msgpack.unpackb(c.encode())["v"] == 1 and Cloud.encoding().endswith("pf.TestCloud.v1")


def test_a_named_dimension_binds_across_arrays():
    bad = cloud()
    bad.material = np.ones(5, np.uint8)
    with pytest.raises((WireError, ValueError), match="material"):
        Cloud.decode(bad.encode())


def test_bounds_choices_and_required_fields_are_checked_on_decode():
    far = cloud()
    far.points = np.full((4, 3), 100.0, np.float32)
    with pytest.raises(WireError, match="points"):
        Cloud.decode(far.encode())
    obj = msgpack.unpackb(cloud().encode())
    with pytest.raises(WireError, match="kind"):
        Cloud.from_wire({**obj, "kind": "c"})
    del obj["points"]
    with pytest.raises(WireError, match="points"):
        Cloud.from_wire(obj)


def test_unknown_fields_are_ignored():
    obj = msgpack.unpackb(cloud().encode())
    assert len(Cloud.from_wire({**obj, "later_field": 3}).points) == 4

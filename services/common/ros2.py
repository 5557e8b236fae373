"""Particle snapshots as ROS 2 `sensor_msgs/msg/PointCloud2` in CDR, on a key that zenoh-bridge-ros2dds
maps to a ROS topic, so RViz shows them.

zenoh-bridge-ros2dds routes the ROS 2 topic `/a/b` to the Zenoh key `a/b` (the bridge's own `namespace`
setting, if any, is added by the bridge) and carries the message as its CDR bytes: the 4-byte
encapsulation header (`00 01 00 00`: CDR, little-endian) and the fields in order, each aligned to its own
size from the end of the header. `ros_key` maps a topic to its key; `pointcloud2_cdr` writes the bytes by
hand from the message definition (a few dozen lines, no ROS install needed); the tests decode them with
`rosbags`, an independent implementation.

The cloud has one point per particle, `POINT_STEP` bytes each: x, y, z (FLOAT32), material (UINT8),
object_id (UINT16), and rgb (FLOAT32 holding 0x00RRGGBB, RViz's convention) coloured by material, in the
`base` frame.
"""

from __future__ import annotations

import re
import struct

import numpy as np

from services.common.foxglove_channels import FRAME, MATERIAL_RGBA, UNKNOWN_RGBA
from services.common.messages import ParticleSnapshot

ROS_TYPE = "sensor_msgs/msg/PointCloud2"
ZENOH_ENCODING = "application/cdr"
# sensor_msgs/msg/PointField datatypes
INT8, UINT8, INT16, UINT16, INT32, UINT32, FLOAT32, FLOAT64 = range(1, 9)
POINT_DTYPE = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("material", "u1"), ("_pad", "u1"),
                        ("object_id", "<u2"), ("rgb", "<u4")])
POINT_STEP = POINT_DTYPE.itemsize  # 20
FIELDS = (("x", 0, FLOAT32), ("y", 4, FLOAT32), ("z", 8, FLOAT32), ("material", 12, UINT8),
          ("object_id", 14, UINT16), ("rgb", 16, FLOAT32))
_TOPIC = re.compile(r"/[A-Za-z][A-Za-z0-9_]*(/[A-Za-z][A-Za-z0-9_]*)*")


def ros_key(topic: str) -> str:
    """The Zenoh key zenoh-bridge-ros2dds uses for the ROS 2 topic ``topic`` (`/pf/particles` -> `pf/particles`).

    Raises:
        ValueError: not an absolute ROS 2 topic name (`/` then tokens of letters, digits and `_`, each
            starting with a letter).
    """
    if not _TOPIC.fullmatch(topic):
        raise ValueError(f"a ROS 2 topic is absolute, like /pf/particles (tokens of letters, digits and _, "
                         f"each starting with a letter), got {topic!r}")
    return topic[1:]


class _Cdr:
    """A little-endian CDR writer: each primitive aligned to its size from the end of the header."""

    def __init__(self) -> None:
        self.buf = bytearray(b"\x00\x01\x00\x00")  # encapsulation: CDR_LE, options 0

    def _align(self, n: int) -> None:
        self.buf += b"\x00" * (-(len(self.buf) - 4) % n)

    def put(self, fmt: str, *values) -> None:
        self._align(struct.calcsize(fmt))
        self.buf += struct.pack("<" + fmt, *values)

    def string(self, s: str) -> None:
        raw = s.encode() + b"\x00"
        self.put("I", len(raw))
        self.buf += raw

    def octets(self, data: bytes) -> None:
        self.put("I", len(data))
        self.buf += data


def point_records(points: np.ndarray, material: np.ndarray, object_id: np.ndarray) -> np.ndarray:
    """(N,) records of `POINT_DTYPE` from points (N, 3), material (N,), object ids (N,)."""
    rec = np.zeros(len(points), POINT_DTYPE)
    rec["x"], rec["y"], rec["z"] = points[:, 0], points[:, 1], points[:, 2]
    rec["material"], rec["object_id"] = material, object_id
    lut = np.array([(r << 16) | (g << 8) | b for r, g, b, _ in
                    (MATERIAL_RGBA.get(i, UNKNOWN_RGBA) for i in range(256))], np.uint32)
    rec["rgb"] = lut[np.asarray(material, np.uint8)]
    return rec


def pointcloud2_cdr(snap: ParticleSnapshot, frame_id: str = FRAME) -> bytes:
    """The snapshot as a CDR-serialised `sensor_msgs/msg/PointCloud2` (an unordered cloud: height 1)."""
    n = len(snap.points)
    sec = int(np.floor(snap.stamp))
    nanosec = min(int(round((snap.stamp - sec) * 1e9)), 999_999_999)
    w = _Cdr()
    w.put("i", sec)  # header.stamp (builtin_interfaces/Time)
    w.put("I", nanosec)
    w.string(frame_id)  # header.frame_id
    w.put("I", 1)  # height
    w.put("I", n)  # width
    w.put("I", len(FIELDS))  # fields: sequence<PointField>
    for name, offset, datatype in FIELDS:
        w.string(name)
        w.put("I", offset)
        w.put("B", datatype)
        w.put("I", 1)  # count
    w.put("?", False)  # is_bigendian
    w.put("I", POINT_STEP)  # point_step
    w.put("I", POINT_STEP * n)  # row_step
    w.octets(point_records(snap.points, snap.material, snap.object_id).tobytes())  # data
    w.put("?", True)  # is_dense: no invalid points
    return bytes(w.buf)


class RosCloudPublisher:
    """Puts every snapshot it is given also as a PointCloud2 on the key of a ROS 2 topic."""

    def __init__(self, bus, topic: str) -> None:
        import zenoh

        self.key = ros_key(topic)
        self._pub = bus.session.declare_publisher(self.key, encoding=zenoh.Encoding(ZENOH_ENCODING))
        self.sent = 0

    def put(self, snap: ParticleSnapshot) -> None:
        self._pub.put(pointcloud2_cdr(snap))
        self.sent += 1

"""Particle snapshots as ROS 2 `sensor_msgs/msg/PointCloud2` in CDR, on a key that zenoh-bridge-ros2dds
maps to a ROS topic, so RViz shows them.

zenoh-bridge-ros2dds routes the ROS 2 topic `/a/b` to the Zenoh key `a/b`, with the bridge's namespace
in front when it runs with one (`-n /ros`: `ros/a/b`), and carries the message as its CDR bytes: the
4-byte encapsulation header (`00 01 00 00`: CDR, little-endian) and the fields in order, each aligned to
its own size from the end of the header. `keys.ros_key` maps a topic to its key (under `ros/` by default,
apart from pf's own msgpack keys); `pointcloud2_cdr` writes the bytes by hand from the message definition
(a few dozen lines, no ROS install needed); the tests decode them with `rosbags`, an independent
implementation.

The cloud has one point per particle, `POINT_STEP` bytes each: x, y, z (FLOAT32), material (UINT8),
object_id (UINT16), and rgb (FLOAT32 holding 0x00RRGGBB, RViz's convention) coloured by material, in the
`base` frame.
"""

from __future__ import annotations

import struct

import numpy as np
from pydantic import BaseModel, Field, model_validator

from services.common.foxglove_channels import FRAME, MATERIAL_RGBA, UNKNOWN_RGBA
from services.common.keys import ROS_NAMESPACE, ros_key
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


class RosCloudSettings(BaseModel):
    """The `--ros-topic` / `--ros-namespace` settings of a service that publishes snapshots (sim,
    perception); checked at start (`keys.ros_key`)."""

    ros_topic: str = Field("", description="also publish each snapshot as a ROS 2 sensor_msgs/msg/PointCloud2 (CDR) "
                           "on the key zenoh-bridge-ros2dds maps to this ROS topic, e.g. /pf/particles "
                           "(empty: off; docs/interop.md)")
    ros_namespace: str = Field(ROS_NAMESPACE, description="the namespace the bridge runs with (zenoh-bridge-ros2dds -n): "
                               "the key is <namespace>/<topic>; empty: none (the topic must then lie outside /pf)")

    @model_validator(mode="after")
    def _ros_key(self):
        if self.ros_topic:
            ros_key(self.ros_topic, self.ros_namespace)
        return self


class RosCloudPublisher:
    """Puts every snapshot it is given also as a PointCloud2 on the key of a ROS 2 topic."""

    def __init__(self, bus, topic: str, namespace: str = ROS_NAMESPACE) -> None:
        import zenoh

        self.key = ros_key(topic, namespace)
        self._pub = bus.session.declare_publisher(self.key, encoding=zenoh.Encoding(ZENOH_ENCODING))
        self.sent = 0

    def put(self, snap: ParticleSnapshot) -> None:
        self._pub.put(pointcloud2_cdr(snap))
        self.sent += 1

"""Bus messages as Foxglove's protobuf schemas, so that Foxglove and Rerun show them in 3-D.

One table (`TOPICS`) says which pf message becomes which Foxglove topic and schema; `FoxgloveConverter`
turns a decoded sample into zero or more `FoxgloveMessage`s (topic, schema name, protobuf bytes). The
recorder writes them beside its raw msgpack channels (`pf record`), `pf record export-foxglove` adds
them to an old file, and `pf foxglove` serves them live. Everything is in the `base` frame:

| pf key | Foxglove topic | schema | what |
|---|---|---|---|
| `pf/particles/<name>` | `/pf/particles/<name>` | `foxglove.PointCloud` | x, y, z (f32), material (u8), object_id (u16), red/green/blue/alpha by material |
| `pf/particles/<name>` | `/pf/tool/<name>` | `foxglove.SceneUpdate` | the tool points as spheres |
| `pf/planner/<scene>/plan` | `/pf/plan/<scene>` | `foxglove.SceneUpdate` | the planned tool path (a line from the tool's centre) and the predicted cloud (spheres) |
| `pf/planner/<scene>/goal` | `/pf/goal/<scene>` | `foxglove.PointCloud` | the goal cloud (a pose goal has none) |
| `pf/robot/<arm>/state` | `/tf` | `foxglove.FrameTransform` | `base` -> `ee_<arm>` (the end-effector pose) |

A point cloud's bytes are one packed record of `POINT_STRIDE` bytes per particle (`point_records`), so
a reader recovers the float32 positions exactly.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable

import numpy as np

from services.common import messages as m

FRAME = "base"
MESSAGE_ENCODING = "protobuf"
SCHEMA_ENCODING = "protobuf"
#: pf message name -> Foxglove topic patterns ({scene} / {arm}) with their schema
TOPICS = {
    "ParticleSnapshot": (("/pf/particles/{scene}", "foxglove.PointCloud"), ("/pf/tool/{scene}", "foxglove.SceneUpdate")),
    "Plan": (("/pf/plan/{scene}", "foxglove.SceneUpdate"),),
    "Goal": (("/pf/goal/{scene}", "foxglove.PointCloud"),),
    "RobotState": (("/tf", "foxglove.FrameTransform"),),
}
#: RGBA (0..255) per material code (SPEC section 2), as `pf data show` and the planner's page draw them
MATERIAL_RGBA = {
    0: (128, 128, 128, 255),  # end_effector
    1: (230, 126, 34, 255),   # rigid
    2: (241, 196, 15, 255),   # granular
    3: (26, 188, 156, 255),   # rope
    4: (155, 89, 182, 255),   # cloth
}
UNKNOWN_RGBA = (255, 255, 255, 255)
#: one particle in a foxglove.PointCloud: x y z f32, material u8, pad, object_id u16, r g b a u8
POINT_DTYPE = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("material", "u1"), ("_pad", "u1"),
                        ("object_id", "<u2"), ("red", "u1"), ("green", "u1"), ("blue", "u1"), ("alpha", "u1")])
POINT_STRIDE = POINT_DTYPE.itemsize  # 20
_NUMERIC = {"<f4": 7, "u1": 1, "<u2": 3}  # foxglove.PackedElementField.NumericType: FLOAT32, UINT8, UINT16
TOOL_RGBA = (0.9, 0.1, 0.1, 1.0)
PATH_RGBA = (0.1, 0.4, 1.0, 1.0)
PREDICTED_RGBA = (0.2, 0.8, 1.0, 0.5)
TOOL_SPHERE_M = 0.012
PREDICTED_SPHERE_M = 0.008


@dataclasses.dataclass(frozen=True)
class FoxgloveMessage:
    """One Foxglove message: its topic, schema name (e.g. `foxglove.PointCloud`) and protobuf bytes."""

    topic: str
    schema: str
    data: bytes


def schema_classes() -> dict[str, type]:
    """Schema name -> the generated protobuf class (from `foxglove-schemas-protobuf`)."""
    from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
    from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud
    from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate

    return {"foxglove.PointCloud": PointCloud, "foxglove.SceneUpdate": SceneUpdate,
            "foxglove.FrameTransform": FrameTransform}


def schema_data(name: str) -> bytes:
    """The serialised `FileDescriptorSet` of a schema and every file it imports (what an MCAP
    protobuf schema record and the Foxglove WebSocket advertisement carry)."""
    from google.protobuf.descriptor_pb2 import FileDescriptorSet

    fds = FileDescriptorSet()
    seen: set[str] = set()

    def add(fd) -> None:  # dependencies first, each file once
        for dep in fd.dependencies:
            if dep.name not in seen:
                seen.add(dep.name)
                add(dep)
        fd.CopyToProto(fds.file.add())

    add(schema_classes()[name].DESCRIPTOR.file)
    return fds.SerializeToString()


def point_records(points: np.ndarray, material: np.ndarray, object_id: np.ndarray | None = None) -> np.ndarray:
    """Packed point records (N,) of `POINT_DTYPE` from points (N, 3), material (N,), object ids (N,)."""
    n = len(points)
    rec = np.zeros(n, POINT_DTYPE)
    rec["x"], rec["y"], rec["z"] = points[:, 0], points[:, 1], points[:, 2]
    rec["material"] = material
    if object_id is not None:
        rec["object_id"] = object_id
    lut = np.array([MATERIAL_RGBA.get(i, UNKNOWN_RGBA) for i in range(256)], np.uint8)  # (256, 4)
    rgba = lut[np.asarray(material, np.uint8)]  # (N, 4)
    rec["red"], rec["green"], rec["blue"], rec["alpha"] = rgba.T
    return rec


def _timestamp(msg, stamp: float) -> None:
    sec = int(np.floor(stamp))
    msg.timestamp.seconds, msg.timestamp.nanos = sec, min(int(round((stamp - sec) * 1e9)), 999_999_999)


def point_cloud(points: np.ndarray, material: np.ndarray, object_id: np.ndarray | None, stamp: float):
    """A `foxglove.PointCloud` in the base frame (see `POINT_DTYPE`)."""
    PointCloud = schema_classes()["foxglove.PointCloud"]
    cloud = PointCloud(frame_id=FRAME, point_stride=POINT_STRIDE)
    _timestamp(cloud, stamp)
    cloud.pose.orientation.w = 1.0
    for name in POINT_DTYPE.names:
        if not name.startswith("_"):
            dtype, offset = POINT_DTYPE.fields[name]
            cloud.fields.add(name=name, offset=offset, type=_NUMERIC[dtype.str if dtype.str != "|u1" else "u1"])
    cloud.data = point_records(points, material, object_id).tobytes()
    return cloud


def _spheres(entity, points: np.ndarray, size: float, rgba: tuple) -> None:
    for p in np.asarray(points, np.float64):
        s = entity.spheres.add()
        s.pose.position.x, s.pose.position.y, s.pose.position.z = p
        s.pose.orientation.w = 1.0
        s.size.x = s.size.y = s.size.z = size
        s.color.r, s.color.g, s.color.b, s.color.a = rgba


def _scene_update(stamp: float, entity_id: str):
    SceneUpdate = schema_classes()["foxglove.SceneUpdate"]
    update = SceneUpdate()
    entity = update.entities.add(frame_id=FRAME, id=entity_id)
    _timestamp(entity, stamp)
    return update, entity


def stream_name(key: str, scene: str) -> str:
    """The name a snapshot stream is shown under: the last part of its key (`pf/particles/demo_truth`:
    `demo_truth`, the simulator's ground truth beside perception's `demo`), else its scene."""
    prefix = "pf/particles/"
    return key[len(prefix):] if key.startswith(prefix) and len(key) > len(prefix) else scene


def _chunk(key: str, index: int, default: str) -> str:
    """Chunk ``index`` of a key (`pf/planner/<scene>/goal`: 2 is the scene), else ``default``."""
    parts = key.split("/")
    return parts[index] if len(parts) > index else default


class FoxgloveConverter:
    """Turns decoded pf messages into Foxglove messages; keeps each scene's last tool centre, where a
    plan's tool path starts."""

    def __init__(self) -> None:
        self._tool_centre: dict[str, np.ndarray] = {}

    def convert(self, key: str, payload: bytes, msg_type: str) -> list[FoxgloveMessage]:
        """The Foxglove messages of one raw sample (`msg_type` as `recording.message_type` names it);
        [] for a type with no Foxglove form. Raises `WireError` for a payload that does not decode."""
        cls = {"ParticleSnapshot": m.ParticleSnapshot, "Plan": m.Plan, "Goal": m.Goal,
               "RobotState": m.RobotState}.get(msg_type)
        if cls is None:
            return []
        return list(self.convert_message(cls.decode(payload), key))

    def convert_message(self, msg, key: str = "") -> Iterable[FoxgloveMessage]:
        if isinstance(msg, m.ParticleSnapshot):
            yield from self._snapshot(msg, stream_name(key, msg.scene))
        elif isinstance(msg, m.Plan):
            yield from self._plan(msg)
        elif isinstance(msg, m.Goal):
            yield from self._goal(msg, key)
        elif isinstance(msg, m.RobotState):
            yield from self._robot_state(msg, key)

    def _snapshot(self, snap: m.ParticleSnapshot, name: str) -> Iterable[FoxgloveMessage]:
        (cloud_topic, cloud_schema), (tool_topic, tool_schema) = TOPICS["ParticleSnapshot"]
        cloud = point_cloud(snap.points, snap.material, snap.object_id, snap.stamp)
        yield FoxgloveMessage(cloud_topic.format(scene=name), cloud_schema, cloud.SerializeToString())
        update, entity = _scene_update(snap.stamp, "tool")
        _spheres(entity, snap.ee_points, TOOL_SPHERE_M, TOOL_RGBA)
        yield FoxgloveMessage(tool_topic.format(scene=name), tool_schema, update.SerializeToString())
        if len(snap.ee_points):
            self._tool_centre[snap.scene] = snap.ee_points.mean(axis=0)

    def _plan(self, plan: m.Plan) -> Iterable[FoxgloveMessage]:
        ((topic, schema),) = TOPICS["Plan"]
        update, entity = _scene_update(plan.stamp, "plan")
        start = self._tool_centre.get(plan.scene)
        if start is not None and plan.actions.shape[1] >= 3:
            # the first arm's displacements from the tool's centre: (H+1, 3)
            path = np.vstack([start, start + np.cumsum(plan.actions[:, :3], axis=0)])
            line = entity.lines.add(type=0, thickness=0.004)  # LINE_STRIP
            line.pose.orientation.w = 1.0
            line.color.r, line.color.g, line.color.b, line.color.a = PATH_RGBA
            for p in path.astype(np.float64):
                line.points.add(x=p[0], y=p[1], z=p[2])
        if plan.predicted is not None:
            predicted = update.entities.add(frame_id=FRAME, id="predicted")
            _timestamp(predicted, plan.stamp)
            _spheres(predicted, plan.predicted, PREDICTED_SPHERE_M, PREDICTED_RGBA)
        yield FoxgloveMessage(topic.format(scene=plan.scene), schema, update.SerializeToString())

    def _goal(self, goal: m.Goal, key: str) -> Iterable[FoxgloveMessage]:
        if goal.points is None:
            return
        ((topic, schema),) = TOPICS["Goal"]
        scene = goal.scene or _chunk(key, 2, "scene")
        cloud = point_cloud(goal.points, np.zeros(len(goal.points), np.uint8), None, goal.stamp)
        yield FoxgloveMessage(topic.format(scene=scene), schema, cloud.SerializeToString())

    def _robot_state(self, state: m.RobotState, key: str) -> Iterable[FoxgloveMessage]:
        ((topic, schema),) = TOPICS["RobotState"]
        arm = state.arm or _chunk(key, 2, "arm")
        FrameTransform = schema_classes()[schema]
        tf = FrameTransform(parent_frame_id=FRAME, child_frame_id=f"ee_{arm}")
        _timestamp(tf, state.stamp)
        x, y, z, qw, qx, qy, qz = np.asarray(state.ee_pose, np.float64)
        tf.translation.x, tf.translation.y, tf.translation.z = x, y, z
        tf.rotation.w, tf.rotation.x, tf.rotation.y, tf.rotation.z = qw, qx, qy, qz
        yield FoxgloveMessage(topic, schema, tf.SerializeToString())

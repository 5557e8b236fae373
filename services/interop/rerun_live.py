"""`pf rerun`: the live particles, prediction, goal and tool in the Rerun viewer, or in an .rrd file.

Entities (all in the base frame, z up):

| entity | archetype | from |
|---|---|---|
| `world/<name>/particles` (name: the key's last part, `demo` or `demo_truth`) | `rr.Points3D` coloured by material, class id = material code | ParticleSnapshot |
| `world/<name>/tool` | `rr.Points3D` | ParticleSnapshot's `ee_points` |
| `world/<scene>/predicted` | `rr.Points3D` | Plan's predicted cloud |
| `world/<scene>/plan` | `rr.LineStrips3D` | Plan's tool path from the tool's centre |
| `world/<scene>/goal` | `rr.Points3D` | Goal's cloud |
| `world/ee_<arm>` | `rr.Transform3D` | RobotState's end-effector pose |

Time: the `stamp` timeline is the sender's clock (the simulator's or the camera's time of the
snapshot), `seq` the snapshot sequence number.
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Callable

import numpy as np

from services.common import messages as m
from services.common.codec import WireError
from services.common.foxglove_channels import MATERIAL_RGBA, UNKNOWN_RGBA, stream_name
from services.interop.tap import VIEW_KEYS, BusTap

log = logging.getLogger(__name__)
APPLICATION_ID = "particleformer"
_LUT = np.array([MATERIAL_RGBA.get(i, UNKNOWN_RGBA) for i in range(256)], np.uint8)  # (256, 4)


@dataclasses.dataclass
class RerunConfig:
    """Where `pf rerun` logs.

    Attributes:
        save: an .rrd file to write (empty: not to a file).
        connect: a Rerun viewer's gRPC address, e.g. rerun+http://127.0.0.1:9876/proxy (empty: none).
        spawn: start a local viewer (when neither save nor connect is given).
        keys: key expressions shown.
        duration: stop after this many seconds (0: at SIGINT/SIGTERM).
    """

    save: str = ""
    connect: str = ""
    spawn: bool = False
    keys: tuple[str, ...] = VIEW_KEYS
    duration: float = 0.0

    def __post_init__(self) -> None:
        if self.save and self.connect:
            raise ValueError(f"save and connect exclude each other, got save={self.save!r} connect={self.connect!r}")
        if self.save and not self.save.endswith(".rrd"):
            raise ValueError(f"save must end with .rrd, got {self.save!r}")
        if self.duration < 0:
            raise ValueError(f"duration must be >= 0, got {self.duration!r}")


class RerunLogger:
    """Decoded pf messages as Rerun entities on one recording stream."""

    def __init__(self, stream) -> None:
        self.rec = stream
        self._tool_centre: dict[str, np.ndarray] = {}
        self.logged = 0
        self.undecodable = 0

    def forward(self, key: str, payload: bytes, msg_type: str, log_ns: int) -> None:
        cls = {"ParticleSnapshot": m.ParticleSnapshot, "Plan": m.Plan, "Goal": m.Goal,
               "RobotState": m.RobotState}.get(msg_type)
        if cls is None:
            return
        try:
            msg = cls.decode(payload)
        except WireError as exc:
            self.undecodable += 1
            if self.undecodable == 1:
                log.warning("%s: a %s that does not decode (%s) is not shown; counting", key, msg_type, exc)
            return
        self.log_message(msg, key)

    def log_message(self, msg, key: str = "") -> None:
        import rerun as rr

        self.rec.set_time("stamp", timestamp=float(msg.stamp))
        if isinstance(msg, m.ParticleSnapshot):
            self.rec.set_time("seq", sequence=int(msg.seq))
            base = f"world/{stream_name(key, msg.scene)}"  # demo, and the ground truth beside it: demo_truth
            self.rec.log(f"{base}/particles", rr.Points3D(msg.points, colors=_LUT[msg.material],
                                                          class_ids=msg.material.astype(np.uint16), radii=0.004))
            self.rec.log(f"{base}/tool", rr.Points3D(msg.ee_points, colors=[230, 25, 25], radii=0.006))
            if len(msg.ee_points):
                self._tool_centre[msg.scene] = msg.ee_points.mean(axis=0)
        elif isinstance(msg, m.Plan):
            base = f"world/{msg.scene}"
            if msg.predicted is not None:
                self.rec.log(f"{base}/predicted", rr.Points3D(msg.predicted, colors=[50, 200, 255], radii=0.003))
            start = self._tool_centre.get(msg.scene)
            if start is not None and msg.actions.shape[1] >= 3:
                path = np.vstack([start, start + np.cumsum(msg.actions[:, :3], axis=0)])  # (H+1, 3)
                self.rec.log(f"{base}/plan", rr.LineStrips3D([path], colors=[25, 100, 255], radii=0.002))
        elif isinstance(msg, m.Goal):
            if msg.points is not None:
                scene = msg.scene or (key.split("/")[2] if key.count("/") >= 3 else "goal")
                self.rec.log(f"world/{scene}/goal", rr.Points3D(msg.points, colors=[40, 200, 40], radii=0.003))
        elif isinstance(msg, m.RobotState):
            arm = msg.arm or (key.split("/")[2] if key.count("/") >= 3 else "arm")
            x, y, z, qw, qx, qy, qz = (float(v) for v in msg.ee_pose)
            self.rec.log(f"world/ee_{arm}", rr.Transform3D(translation=[x, y, z],
                                                           quaternion=rr.Quaternion(xyzw=[qx, qy, qz, qw])))
        self.logged += 1


def open_stream(config: RerunConfig):
    """A recording stream writing where ``config`` says."""
    import rerun as rr

    stream = rr.RecordingStream(APPLICATION_ID)
    if config.save:
        stream.save(config.save)
    elif config.connect:
        stream.connect_grpc(config.connect)
    elif config.spawn:
        stream.spawn()
    else:
        raise ValueError("say where to log: --save FILE.rrd, --connect ADDR or --spawn")
    stream.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    return stream


def run(config: RerunConfig, bus, on_start: Callable[[RerunLogger], None] | None = None) -> RerunLogger:
    """Log the bus until ``config.duration`` or a signal; the stream is flushed however it ends.
    ``on_start(logger)`` once the stream is open: the caller's handle on its counts, also when a signal
    ends it."""
    stream = open_stream(config)
    logger = RerunLogger(stream)
    if on_start is not None:
        on_start(logger)
    try:
        tap = BusTap(bus, config.keys)
        tap.forward_for(config.duration, logger.forward)
    finally:
        stream.flush()
        stream.disconnect()
        log.info("logged %d messages to Rerun", logger.logged)
    return logger

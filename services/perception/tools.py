"""End-effector particles from proprioception: the tool's shape placed at the arm's pose.

The cameras see objects; where the tool is comes from the robot (as in the paper, the tool's
particles follow the commanded end-effector motion). Each configured tool is a small set of
points in the tool frame (a cylinder pusher, a flat pusher, a gripper's pads), placed at the
newest `RobotState.ee_pose` of its arm. A tool whose arm has not reported recently is left out
and counted, never placed at a stale pose silently.

Legend: M end-effector points.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np

from services.common import keys
from services.common.bus import Bus, Latest
from services.common.messages import RobotState

log = logging.getLogger(__name__)

SHAPES = ("cylinder", "flat", "gripper")


@dataclass(frozen=True)
class ToolSpec:
    """One arm's tool.

    Attributes:
        arm: the arm name (`pf/robot/<arm>/state` gives the pose).
        shape: "cylinder" (round pusher), "flat" (plate pusher across y) or "gripper".
        radius: cylinder radius, or the gripper's finger opening, m.
        half_width: flat pusher half width, m.
        heights: heights above the tool tip of the point rings, m.
        n_around: points per ring (cylinder) or along the plate (flat).
    """

    arm: str
    shape: str = "cylinder"
    radius: float = 0.0125
    half_width: float = 0.05
    heights: tuple[float, ...] = (0.005, 0.02)
    n_around: int = 8

    def __post_init__(self) -> None:
        keys.chunk(self.arm, "arm")
        if self.shape not in SHAPES:
            raise ValueError(f"tool shape must be one of {SHAPES}, got {self.shape!r}")
        if not (self.radius > 0 and self.half_width > 0 and self.n_around >= 2 and self.heights):
            raise ValueError(f"tool for arm {self.arm}: radius, half_width > 0, n_around >= 2 and heights needed")
        object.__setattr__(self, "heights", tuple(float(h) for h in self.heights))

    def local_points(self) -> np.ndarray:
        """(M, 3) points in the tool frame (tip at the origin, z up)."""
        if self.shape == "cylinder":
            a = np.linspace(0, 2 * math.pi, self.n_around, endpoint=False)
            ring = np.stack([self.radius * np.cos(a), self.radius * np.sin(a), np.zeros_like(a)], 1)
        elif self.shape == "flat":
            y = np.linspace(-self.half_width, self.half_width, self.n_around)
            ring = np.stack([np.zeros_like(y), y, np.zeros_like(y)], 1)
        else:  # two finger pads at each height, and the grasp column (tip and top)
            pads = np.concatenate([[[0.0, self.radius, h], [0.0, -self.radius, h]] for h in self.heights])
            return np.concatenate([pads, [[0.0, 0.0, 0.0], [0.0, 0.0, 0.04]]]).astype(np.float32)
        return np.concatenate([ring + [0.0, 0.0, h] for h in self.heights]).astype(np.float32)


def quat_matrix(q: np.ndarray) -> np.ndarray:
    """(3, 3) rotation of a unit quaternion (w, x, y, z)."""
    w, x, y, z = np.asarray(q, dtype=np.float64) / max(np.linalg.norm(q), 1e-12)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def place(points: np.ndarray, ee_pose: np.ndarray) -> np.ndarray:
    """Tool-frame (M, 3) points at the pose xyz + quat(w, x, y, z) -> base frame (M, 3)."""
    return (points @ quat_matrix(ee_pose[3:7]).T + ee_pose[:3]).astype(np.float32)


class ToolTracker:
    """The newest pose of every configured arm, turned into end-effector points.

    Args:
        bus: an open bus (subscribes to each arm's RobotState).
        tools: the tools, in arm-index order (arm index i = position in this list).
        max_age: a pose older than this (s) is not used.
    """

    def __init__(self, bus: Bus, tools: tuple[ToolSpec, ...], max_age: float = 0.5):
        self.tools = tools
        self.max_age = max_age
        self._local = [t.local_points() for t in tools]
        self._latest: list[Latest[RobotState]] = [bus.subscribe_latest(keys.robot_state(t.arm), RobotState)
                                                  for t in tools]
        self.missing = 0

    def points(self) -> tuple[np.ndarray, np.ndarray, list[str]]:
        """((M, 3) points, (M,) arm index, arms left out because their pose is unknown or stale)."""
        pts, arm, left_out = [], [], []
        for i, (tool, local, latest) in enumerate(zip(self.tools, self._local, self._latest, strict=True)):
            state = latest.get()
            if state is None or latest.age() > self.max_age:
                left_out.append(tool.arm)
                continue
            pts.append(place(local, np.asarray(state.ee_pose, dtype=np.float64)))
            arm.append(np.full(len(local), i, np.uint8))
        if left_out:
            self.missing += 1
        if not pts:
            return np.zeros((0, 3), np.float32), np.zeros(0, np.uint8), left_out
        return np.concatenate(pts), np.concatenate(arm), left_out

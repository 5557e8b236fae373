"""Box-pushing goals: planar poses and the goal draw of `pf demo` and the closed-loop benchmark (the
ground-truth judge's rigid pose is ``services.common.geometry.rigid_pose``).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

#: named goals for the rigid task: (distance m, direction deg, dyaw deg) of the box relative to its
#: start pose; the direction is measured from the pusher-to-box direction (0 = straight ahead)
NAMED_GOALS = {
    "short": (0.04, 0.0, 0.0),  # CI-sized
    "straight": (0.07, 0.0, 0.0),
    "left": (0.06, 25.0, 0.0),
    "right": (0.06, -25.0, 0.0),
    "turn": (0.06, 0.0, 12.0),
}
GOAL_SEED_OFFSET = 1_000_003  # goal draws never share a stream with dataset seeds


@dataclasses.dataclass(frozen=True)
class PlanarPose:
    x: float
    y: float
    yaw: float  # radians

    def compose(self, dx: float, dy: float, dyaw: float) -> PlanarPose:
        return PlanarPose(self.x + dx, self.y + dy, wrap(self.yaw + dyaw))

    def matrix(self) -> np.ndarray:
        """(4, 4) homogeneous pose: rotation ``yaw`` about z, translation (x, y, 0)."""
        return pose_matrix(self.x, self.y, self.yaw)


def pose_matrix(x: float, y: float, yaw: float) -> np.ndarray:
    """(4, 4) homogeneous pose of a planar pose (a Goal's ``object_pose`` row)."""
    pose = np.eye(4)
    pose[:2, :2] = [[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]]
    pose[:2, 3] = x, y
    return pose


def wrap(angle: float) -> float:
    return (angle + math.pi) % (2 * math.pi) - math.pi


def draw_goal(name: str, seed: int, push_heading: float = 0.0) -> tuple[str, tuple[float, float, float]]:
    """(label, (dx, dy, dyaw_rad)) for a named goal or `random` (seeded, unseen).

    `push_heading` is the direction (rad) from the pusher to the box; goals lie ahead of it,
    where a pusher can take the box. Random goals: 4-8 cm, within +-30 deg of straight ahead,
    turned by up to +-10 deg; drawn from a stream no dataset seed uses.
    """
    if name in NAMED_GOALS:
        dist, direction, dyaw = NAMED_GOALS[name]
        label = name
    elif name == "random":
        rng = np.random.default_rng(seed + GOAL_SEED_OFFSET)
        dist, direction, dyaw = rng.uniform(0.04, 0.08), rng.uniform(-30, 30), rng.uniform(-10, 10)
        label = f"random-{seed}"
    else:
        raise ValueError(f"goal must be 'random' or one of {sorted(NAMED_GOALS)}, got {name!r}")
    heading = push_heading + math.radians(direction)
    return label, (dist * math.cos(heading), dist * math.sin(heading), math.radians(dyaw))

"""The controller's own limits, set at connect from the bridge's fence and joint limits.

The safety layer (`safety.py`) refuses a target outside the fence or the joint limits before it
is sent. The controller can enforce the same box and ranges itself, in reduced mode with the
safety boundary on, so that a target the bridge got wrong (a bug, a wrong TCP offset, a client
other than the bridge) still stops the arm at the boundary with C35 instead of leaving it:

- TCP boundary: `set_reduced_tcp_boundary([x_max, x_min, y_max, y_min, z_max, z_min])`, integer
  mm (the SDK truncates with `int()`), so the fence is rounded outwards to whole mm and the
  bridge's fence is always met first; `set_fence_mode(True)` turns the boundary on.
- Joint ranges: `set_reduced_joint_range([j1_min, j1_max, ..., j6_min, j6_max])`; the SDK clips
  them to the arm's own limits, which depend on its serial: arms with serial digits [2:6] in
  1305..8499 have J2 up to 2.0246 rad and J3 from -3.8223 (`XCONF.Robot.JOINT_LIMITS[6][61305]`),
  tighter than `xarm6.urdf`. The bridge narrows its own model to those limits too.
- Speeds: `set_reduced_max_tcp_speed` (mm/s) and `set_reduced_max_joint_speed` (rad/s) to the
  bridge's speed limits; `set_reduced_mode(True)` makes the reduced settings take effect.

Everything is read back with `get_reduced_states` and compared; a mismatch refuses the connect.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

# XCONF.Robot.JOINT_LIMITS[6][6] (xArm-6) and [6][61305] (serial >= 1305), rad
XARM6_JOINT_LIMITS = ((-2 * math.pi, 2 * math.pi), (-2.059488, 2.094395), (-3.92699, 0.191986),
                      (-2 * math.pi, 2 * math.pi), (-1.692969, math.pi), (-2 * math.pi, 2 * math.pi))
XARM6_1305_JOINT_LIMITS = ((-2 * math.pi, 2 * math.pi), (-2.042035, 2.024581), (-3.822271, 0.174532),
                           (-2 * math.pi, 2 * math.pi), (-1.692969, math.pi), (-2 * math.pi, 2 * math.pi))
JOINT_RANGE_READBACK_TOL = math.radians(0.02)  # get_reduced_states rounds degrees to 0.01
SPEED_READBACK_TOL = 1e-3


def serial_joint_limits(sn: str | None) -> tuple[tuple[float, float], ...]:
    """The xArm-6's joint limits for its serial number, as the SDK picks them."""
    digits = (sn or "")[2:6]
    if digits.isdigit() and 1305 <= int(digits) < 8500:
        return XARM6_1305_JOINT_LIMITS
    return XARM6_JOINT_LIMITS


def boundary_mm(fence_min, fence_max) -> list[int]:
    """The fence as the SDK's boundary: [x_max, x_min, y_max, y_min, z_max, z_min], whole mm,
    rounded outwards."""
    lo = np.asarray(fence_min, dtype=np.float64) * 1000.0
    hi = np.asarray(fence_max, dtype=np.float64) * 1000.0
    out: list[int] = []
    for axis in range(3):
        out += [int(math.ceil(hi[axis] - 1e-6)), int(math.floor(lo[axis] + 1e-6))]
    return out


@dataclass
class ControllerLimits:
    """What the controller is asked to enforce.

    Attributes:
        boundary: [x_max, x_min, y_max, y_min, z_max, z_min], mm.
        joint_range: (12,) [j1_min, j1_max, ..., j6_min, j6_max], rad.
        max_tcp_speed: mm/s.
        max_joint_speed: rad/s.
    """

    boundary: list[int]
    joint_range: list[float]
    max_tcp_speed: float
    max_joint_speed: float

    @classmethod
    def build(cls, fence_min, fence_max, lower: np.ndarray, upper: np.ndarray,
              max_tcp_speed: float, max_joint_speed: float) -> "ControllerLimits":
        """From the fence (m), the joint limits (rad) and the speed limits (m/s, rad/s)."""
        joint_range = [float(v) for pair in zip(lower, upper) for v in pair]
        return cls(boundary_mm(fence_min, fence_max), joint_range, max_tcp_speed * 1000.0,
                   max_joint_speed)

    def mismatches(self, states: list) -> list[str]:
        """Compare `get_reduced_states(is_radian=True)[1]` with these limits.

        `states` is [reduced_mode_on, boundary (6,), max_tcp_speed, max_joint_speed,
        joint ranges (14,), safety_boundary_on, collision_rebound_on].
        """
        out = []
        if len(states) < 6:
            return [f"get_reduced_states gave {len(states)} fields (firmware older than 1.2.11?)"]
        on, xyz, tcp_speed, joint_speed, jrange, fence_on = states[:6]
        if not on:
            out.append("reduced mode is off")
        if not fence_on:
            out.append("safety boundary is off")
        if [int(v) for v in xyz] != list(self.boundary):
            out.append(f"boundary {list(xyz)} mm != {self.boundary} mm")
        if abs(float(tcp_speed) - self.max_tcp_speed) > SPEED_READBACK_TOL * max(1.0, self.max_tcp_speed):
            out.append(f"max TCP speed {tcp_speed} mm/s != {self.max_tcp_speed}")
        if abs(float(joint_speed) - self.max_joint_speed) > SPEED_READBACK_TOL:
            out.append(f"max joint speed {joint_speed} rad/s != {self.max_joint_speed}")
        got = np.asarray(list(jrange)[:12], dtype=np.float64)
        want = np.asarray(self.joint_range, dtype=np.float64)
        if got.shape != want.shape or np.any(np.abs(got - want) > JOINT_RANGE_READBACK_TOL):
            out.append(f"joint ranges {np.round(got, 4).tolist()} rad != {np.round(want, 4).tolist()}")
        return out

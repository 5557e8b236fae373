"""The rig's reach: the box (base frame, metres) that the xArm-6's tool centre point may be commanded into.

One home for its three readers: the robot bridge's default fence (``robot_bridge.safety.SafetyConfig``),
the simulator's arm limit (``sim.simulator.ARM_LIMIT_LO`` / ``ARM_LIMIT_HI``) and the planner's
workspace box (``planner.config.CostConfig``), which charges tool paths that leave it. Until these
were one, the planner's box stopped at x = 0.6 m while the arm reaches 0.75: every sweep that carried
rope_sweeping's grains to a disc beyond x = 0.58 was charged as leaving the workspace, and lost to
standing still (issue 39).
"""

from __future__ import annotations

FENCE_LO: tuple[float, float, float] = (0.15, -0.40, 0.0)
FENCE_HI: tuple[float, float, float] = (0.75, 0.40, 0.45)

"""End-effector points from the arms' RobotState (the tool's shape at its pose)."""

import math
import time

import numpy as np
import pytest

from services.common import keys
from services.common.messages import RobotState
from services.perception.tools import ToolSpec, ToolTracker, place, quat_matrix
from services.sim import mjcf
from tests.conftest import wait_until


def test_cylinder_matches_the_simulators_tool_points():
    spec = ToolSpec(arm="left", shape="cylinder", radius=0.013)
    np.testing.assert_allclose(spec.local_points(), mjcf.cylinder_points(0.013), atol=1e-7)
    flat = ToolSpec(arm="left", shape="flat", half_width=0.04)
    np.testing.assert_allclose(flat.local_points(), mjcf.flat_points(0.04), atol=1e-7)
    grip = ToolSpec(arm="left", shape="gripper", radius=0.012, heights=(0.005, 0.025))
    np.testing.assert_allclose(np.sort(grip.local_points(), 0), np.sort(mjcf.gripper_points(), 0), atol=1e-7)


def test_place_rotates_and_translates():
    yaw = math.radians(90)
    q = np.array([math.cos(yaw / 2), 0, 0, math.sin(yaw / 2)])
    R = quat_matrix(q)
    np.testing.assert_allclose(R @ [1, 0, 0], [0, 1, 0], atol=1e-12)
    out = place(np.array([[0.1, 0.0, 0.0]], np.float32), np.r_[[0.5, 0.0, 0.2], q])
    np.testing.assert_allclose(out, [[0.5, 0.1, 0.2]], atol=1e-6)


def test_bad_specs_are_refused():
    with pytest.raises(ValueError, match="shape"):
        ToolSpec(arm="left", shape="spoon")
    with pytest.raises(ValueError):
        ToolSpec(arm="a/b")


def test_tracker_places_fresh_poses_and_leaves_out_stale_ones(bus_pair):
    server, client = bus_pair
    tracker = ToolTracker(server, (ToolSpec(arm="left"), ToolSpec(arm="right", shape="flat")), max_age=0.4)
    pts, arm, left_out = tracker.points()
    assert pts.shape == (0, 3) and left_out == ["left", "right"]
    time.sleep(0.1)
    pose = np.array([0.4, 0.1, 0.004, 1, 0, 0, 0], np.float32)
    client.put(keys.robot_state("left"), RobotState(arm="left", joints=np.zeros(6, np.float32), ee_pose=pose))
    assert wait_until(lambda: tracker.points()[0].shape[0] == 16, 3.0)
    pts, arm, left_out = tracker.points()
    assert left_out == ["right"] and set(arm.tolist()) == {0}
    np.testing.assert_allclose(pts.mean(0)[:2], pose[:2], atol=1e-6)
    time.sleep(0.5)
    assert tracker.points()[2] == ["left", "right"]  # the left pose went stale

"""The sim backend over real Zenoh (loopback) against the stand-in simulator arm."""

from __future__ import annotations

import numpy as np
import pytest

from services.common import keys
from services.common.bus import NoReply
from services.common.messages import RobotCommand, RobotState
from services.robot_bridge.kinematics import XArm6Kinematics
from services.robot_bridge.robot import RobotAlreadyConnectedError, RobotConnectionError
from services.robot_bridge.safety import SafetyConfig, SafetyGuard
from services.robot_bridge.sim_backend import SimConfig, SimRobot
from tests.conftest import wait_until
from tests.robot_bridge.sim_standin import SimArmStandIn

KIN = XArm6Kinematics()


def ee(x=0.0, y=0.0, z=0.0):
    return RobotCommand(kind="ee_delta", value=np.array([x, y, z]))


def wait_for_sim(client, scene: str, arm: str) -> None:
    """A queryable declared a moment ago may not have reached the other session yet."""

    def answers() -> bool:
        try:
            client.query(keys.sim_robot(scene, arm), None, RobotState, timeout=0.5)
            return True
        except NoReply:
            return False

    assert wait_until(answers, 10.0), "the stand-in simulator never answered"


def test_virtual_joints_follow_the_tool(bus_pair):
    server, client = bus_pair
    sim = SimArmStandIn(server, "s1", "a", start=(0.40, 0.10, 0.004))
    wait_for_sim(client, "s1", "a")
    with SimRobot("a", client, KIN, SimConfig(scene="s1")) as robot:
        with pytest.raises(RobotAlreadyConnectedError):
            robot.connect()
        state = robot.get_state()
        np.testing.assert_allclose(state.ee_pose[:3], [0.40, 0.10, 0.004], atol=1e-6)
        np.testing.assert_allclose(KIN.fk(state.joints).position, sim.pos, atol=1e-4)
        # tool pointing down
        np.testing.assert_allclose(KIN.fk(state.joints).rotation[:, 2], [0, 0, -1], atol=1e-3)
        guard = SafetyGuard(robot, KIN, SafetyConfig(min_command_interval=0.0))
        for _ in range(5):
            assert guard.handle(ee(x=0.02)).accepted
        np.testing.assert_allclose(sim.pos, [0.50, 0.10, 0.004], atol=1e-9)
        np.testing.assert_allclose(KIN.fk(robot.get_state().joints).position, sim.pos, atol=1e-4)


def test_out_of_reach_steps_are_refused(bus_pair):
    server, client = bus_pair
    # tool-down at table height the xArm-6 reaches about 0.65 m; start at the edge
    sim = SimArmStandIn(server, "s2", "a", start=(0.62, 0.0, 0.004))
    wait_for_sim(client, "s2", "a")
    with SimRobot("a", client, KIN, SimConfig(scene="s2")) as robot:
        guard = SafetyGuard(robot, KIN, SafetyConfig(min_command_interval=0.0))
        reasons = []
        for _ in range(8):
            ack = guard.handle(ee(x=0.02))
            reasons.append(ack.reason.split(":")[0] if not ack.accepted else "ok")
        assert reasons[0] == "ok" and "no_ik_solution" in reasons, reasons
        refused_from = reasons.index("no_ik_solution")
        # nothing beyond the reach was sent, and the tool stayed inside it
        assert len(sim.motions()) == refused_from
        assert sim.pos[0] <= 0.70


def test_no_simulator(bus_pair):
    _, client = bus_pair
    robot = SimRobot("nobody", client, KIN, SimConfig(scene="empty", timeout=0.3))
    with pytest.raises(RobotConnectionError, match="no simulator"):
        robot.connect()

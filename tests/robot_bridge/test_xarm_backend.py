"""The xarm backend against a fake XArmAPI: enable, move, errors, e-stop, reconnect."""

from __future__ import annotations

import os

import numpy as np
import pytest

from services.common.messages import RobotCommand
from services.robot_bridge.kinematics import XArm6Kinematics
from services.robot_bridge.robot import (
    RobotAlreadyConnectedError,
    RobotCommandError,
    RobotConfigurationError,
    RobotConnectionError,
    RobotLinkLostError,
    RobotNotConnectedError,
)
from services.robot_bridge.xarm_backend import (
    MODE_CARTESIAN_ONLINE,
    XArmConfig,
    XArmRobot,
    describe_controller_error,
)
from tests.robot_bridge.fake_xarm import FakeXArmAPI

KIN = XArm6Kinematics()


ENABLE = ["clean_error", "clean_warn", "set_reduced_tcp_boundary", "set_reduced_joint_range",
          "set_reduced_max_tcp_speed", "set_reduced_max_joint_speed", "set_fence_mode",
          "set_reduced_mode", "motion_enable", "set_mode", "set_state"]


def make(kin=KIN, config=None, **fake_kwargs):
    fakes = []

    def factory(address):
        fake = FakeXArmAPI(address, do_not_open=True, kinematics=kin, **fake_kwargs)
        fakes.append(fake)
        return fake

    values = dict(address="192.168.1.185", reconnect_interval=0.0, gripper=True)
    cfg = XArmConfig(**{**values, **(config or {})})
    return XArmRobot("left", cfg, kin, api_factory=factory), fakes


def delta(x=0.0, y=0.0, z=0.0, speed=None):
    return RobotCommand(kind="ee_delta", value=np.array([x, y, z]), speed=speed)


def test_enable_sequence_in_order_and_mode_7():
    robot, fakes = make()
    robot.connect()
    fake = fakes[0]
    names = fake.names()
    order = ["connect", *ENABLE]
    assert names[: len(order)] == order
    assert fake.calls[len(order) - 2][1] == (MODE_CARTESIAN_ONLINE,)
    assert fake.calls[len(order) - 1][1] == (0,)
    assert "set_gripper_enable" in names and "set_gripper_mode" in names
    assert "set_gripper_speed" in names and fake.gripper_speed == 1500.0
    assert fake.mode == 7 and fake.state == 2
    with pytest.raises(RobotAlreadyConnectedError):
        robot.connect()
    robot.disconnect()
    assert not robot.is_connected


def test_state_is_si_and_matches_fk():
    robot, fakes = make()
    with robot:
        state = robot.get_state()
        q = np.array([0.0, -0.4, -0.6, 0.0, 1.0, 0.0])
        np.testing.assert_allclose(state.joints, q, atol=1e-5)
        np.testing.assert_allclose(state.ee_pose[:3], KIN.fk(q).position, atol=1e-5)
        assert state.connected and state.error == 0 and state.error_message == ""
        assert state.mode.startswith("xarm-mode7")


def test_ee_delta_sends_mm_target_and_streams_from_last_target():
    robot, fakes = make()
    with robot:
        start = robot.get_state().ee_pose[:3].astype(np.float64)
        applied = robot.send(delta(0.01, 0.0, -0.005, speed=0.05))
        assert applied.kind == "ee_delta" and applied.speed == 0.05
        call = [c for c in fakes[0].calls if c[0] == "set_position"][-1][2]
        np.testing.assert_allclose([call["x"], call["y"], call["z"]],
                                   (start + [0.01, 0.0, -0.005]) * 1000.0, atol=1e-3)
        assert call["speed"] == pytest.approx(50.0) and call["wait"] is False
        robot.send(delta(0.01))
        call = [c for c in fakes[0].calls if c[0] == "set_position"][-1][2]
        assert call["x"] == pytest.approx((start[0] + 0.02) * 1000.0, abs=1e-3)
        np.testing.assert_allclose(robot.get_state().ee_pose[:3], start + [0.02, 0, -0.005],
                                   atol=1e-4)


def test_controller_error_is_readable_and_blocks_motion():
    robot, fakes = make(config=dict(fence_min=(0.0, -0.3, 0.05), fence_max=(0.4, 0.3, 0.6)))
    with robot:
        # the controller's boundary is the fence: it accepts the target, then trips C35
        robot.send(RobotCommand(kind="ee_target", value=np.array([0.3, 0.0, 0.02])))
        state = robot.get_state()
        assert state.error == 35 and "safety boundary" in state.error_message
        with pytest.raises(RobotCommandError) as err:
            robot.send(delta(0.01))
        assert err.value.code == 35 and err.value.reason == "controller_error"
        assert "C35" in str(err.value)


def test_not_ready_code_is_mapped():
    robot, fakes = make()
    with robot:
        fakes[0].set_state(4)  # someone stopped the arm from the control box
        with pytest.raises(RobotCommandError) as err:
            robot.send(delta(0.005))
        assert err.value.reason == "not_ready" and err.value.code == 9


def test_emergency_stop_latches_until_reconnect():
    robot, fakes = make()
    with robot:
        robot.emergency_stop()
        assert "emergency_stop" in fakes[0].names() and fakes[0].state == 4
        with pytest.raises(RobotCommandError) as err:
            robot.send(delta(0.005))
        assert err.value.reason == "estop"
        assert "estop" in robot.get_state().mode
        robot.connect()  # an explicit connect re-runs the enable sequence
        robot.send(delta(0.005))


def test_reconnect_after_dropped_link():
    robot, fakes = make()
    with robot:
        fake = fakes[0]
        fake.drop_link()
        with pytest.raises(RobotLinkLostError, match="re-established"):
            robot.send(delta(0.005))
        assert fake.connected and fake.connect_count == 2
        # the enable sequence ran again after the reconnect
        names = fake.names()
        after = names[len(names) - 1 - names[::-1].index("connect"):]
        assert after[:len(ENABLE) + 1] == ["connect", *ENABLE]
        robot.send(delta(0.005))
        # an unreachable controller: get_state reports disconnected, send raises
        fake.drop_link()
        fake.reachable = False
        state = robot.get_state()
        assert not state.connected and "down" in state.error_message
        with pytest.raises(RobotLinkLostError):
            robot.send(delta(0.005))


def test_unreachable_and_mismatched_controllers_refuse_to_connect():
    robot, _ = make(reachable=False)
    with pytest.raises(RobotConnectionError, match="cannot reach"):
        robot.connect()
    # a controller whose TCP offset differs from ours: the fence would be wrong
    cfg = XArmConfig(address="10.0.0.1")
    other = XArm6Kinematics.__new__(XArm6Kinematics)
    from services.robot_bridge.kinematics import KinematicsConfig
    other.__init__(KinematicsConfig(tcp_offset=(0.0, 0.0, 0.05)))
    robot = XArmRobot("left", cfg, KIN,
                      api_factory=lambda a: FakeXArmAPI(a, do_not_open=True, kinematics=other))
    with pytest.raises(RobotConfigurationError, match="tcp_offset"):
        robot.connect()


def test_uncleared_error_refuses_to_connect_with_readable_reason():
    robot, fakes = make(sticky_error=1)
    with pytest.raises(RobotConnectionError, match="C1 emergency stop button pushed"):
        robot.connect()


def test_not_connected_raises_typed_error():
    robot, _ = make()
    with pytest.raises(RobotNotConnectedError):
        robot.get_state()
    assert issubclass(RobotNotConnectedError, ConnectionError)


def test_gripper_and_joints():
    robot, fakes = make()
    with robot:
        applied = robot.send(RobotCommand(kind="gripper", value=np.array([1.0])))
        assert applied.value[0] == 1.0 and fakes[0].gripper_pulse == 0.0
        assert robot.get_state().gripper == pytest.approx(1.0)
        q = np.array([0.1, -0.3, -0.7, 0.0, 1.0, 0.1])
        robot.send(RobotCommand(kind="joints", value=q, speed=0.3))
        assert fakes[0].mode == 6
        np.testing.assert_allclose(robot.get_state().joints, q, atol=1e-5)
        robot.send(delta(0.005))  # back to mode 7 for end-effector steps
        assert fakes[0].mode == 7


def test_describe_codes():
    assert describe_controller_error(22) == "C22 self-collision"
    assert describe_controller_error(40) == "C40 no IK solution"
    assert describe_controller_error(0) == ""
    assert describe_controller_error(11).startswith("C11 ")


@pytest.mark.hardware
@pytest.mark.skipif(not os.environ.get("PF_XARM_ADDRESS"), reason="set PF_XARM_ADDRESS")
def test_real_arm_small_step():
    """On a real xArm-6: connect, read state, 5 mm up and back, at 20 mm/s."""
    cfg = XArmConfig(address=os.environ["PF_XARM_ADDRESS"], tcp_speed=0.02)
    with XArmRobot("hw", cfg, KIN) as robot:
        start = robot.get_state()
        assert start.connected and start.error == 0, start.error_message
        robot.send(delta(z=0.005))
        import time
        time.sleep(1.0)
        robot.send(delta(z=-0.005))
        time.sleep(1.0)
        end = robot.get_state()
        assert np.linalg.norm(end.ee_pose[:3] - start.ee_pose[:3]) < 0.002


def test_guard_in_front_of_xarm_keeps_unsafe_commands_from_the_sdk():
    from services.robot_bridge.safety import SafetyConfig, SafetyGuard

    robot, fakes = make()
    with robot:
        fake = fakes[0]
        tcp = robot.get_state().ee_pose[:3].astype(np.float64)
        cfg = SafetyConfig(fence_min=(0.15, -0.4, tcp[2] - 0.005), min_command_interval=0.0)
        guard = SafetyGuard(robot, KIN, cfg)
        moves_before = fake.names().count("set_position")
        for cmd, reason in ((delta(z=-0.01), "outside_fence"), (delta(0.05), "step_too_large"),
                            (delta(float("nan")), "nan")):
            ack = guard.handle(cmd)
            assert not ack.accepted and ack.reason.startswith(reason), ack.reason
        assert fake.names().count("set_position") == moves_before
        ack = guard.handle(delta(0.01, speed=1.0))
        assert ack.accepted and ack.applied.speed == pytest.approx(cfg.max_speed)
        assert fake.calls[-1][2]["speed"] == pytest.approx(cfg.max_speed * 1000.0)
        guard.emergency_stop("test")
        assert fake.names()[-1] == "emergency_stop"
        assert guard.handle(delta(0.001)).reason.startswith("estop")
        assert fake.names().count("set_position") == moves_before + 1

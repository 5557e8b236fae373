"""Issue 45's acceptance through the real SDK: `XArmRobot` with its default factory (an
unmodified `xarm.wrapper.XArmAPI`) against the socket-level controller emulator.

Each emulator binds the SDK's fixed ports (502, 30001, 30002) on a free address in
127.0.0.0/8, since the SDK takes no port argument (see `xarm_emulator.py`). Another client
(UFACTORY Studio, a teach pendant) is a second `XArmAPI` on the same emulator.
"""

from __future__ import annotations

import contextlib
import socket
import struct
import threading
import time

import numpy as np
import pytest

pytest.importorskip("xarm", reason="xarm-python-sdk is not installed")

from xarm.wrapper import XArmAPI  # noqa: E402

from services.common.messages import RobotCommand  # noqa: E402
from services.robot_bridge.kinematics import XArm6Kinematics  # noqa: E402
from services.robot_bridge.robot import RobotCommandError, RobotLinkLostError  # noqa: E402
from services.robot_bridge.safety import SafetyConfig, SafetyGuard  # noqa: E402
from services.robot_bridge.xarm_backend import MODE_CARTESIAN_ONLINE, XArmConfig, XArmRobot  # noqa: E402
from services.robot_bridge.xarm_limits import boundary_mm  # noqa: E402
from tests.robot_bridge.test_xarm_controller import StubBus  # noqa: E402
from tests.robot_bridge.xarm_controller_model import (  # noqa: E402
    CLEAN_ERR,
    CLEAN_WAR,
    GET_ERROR,
    GET_JOINT_POS,
    GET_STATE,
    GET_VERSION,
    MOVE_LINE,
    SET_STATE,
)
from tests.robot_bridge.xarm_emulator import XArmEmulator  # noqa: E402

FENCE = dict(fence_min=(0.15, -0.40, 0.0), fence_max=(0.75, 0.40, 0.34))  # the TCP starts at z 0.333


@pytest.fixture
def emulator():
    try:
        emu = XArmEmulator()
    except PermissionError as exc:
        pytest.skip(str(exc))
    with emu:
        yield emu
    # every request the SDK made is one the emulator knows (else it answered with no data)
    assert not emu.unhandled, f"registers the emulator does not handle: {emu.unhandled}"


def make_robot(emu, **config):
    values = dict(address=emu.host, reconnect_interval=0.0, gripper=True, **config)
    return XArmRobot("left", XArmConfig(**values), XArm6Kinematics())


def guard_for(robot, **cfg):
    return SafetyGuard(robot, robot.kin, SafetyConfig(min_command_interval=0.0, **cfg))


def delta(x=0.0, y=0.0, z=0.0):
    return RobotCommand(kind="ee_delta", value=np.array([x, y, z]))


def next_report(emu):
    """Let one state report reach the SDK (the rich report comes every 0.2 s)."""
    time.sleep(1.5 * emu.report_period)


def wait_for(condition, timeout=1.0):
    deadline = time.monotonic() + timeout
    while not condition() and time.monotonic() < deadline:
        time.sleep(0.01)
    return condition()


def robot_client(emu):
    """The emulator's number for the bridge's connection (the first to ask the version)."""
    return emu.requests_of(GET_VERSION)[0].client


@contextlib.contextmanager
def other_client(emu):
    """UFACTORY Studio or a pendant: another SDK client on the same controller."""
    api = XArmAPI(emu.host, is_radian=False)
    try:
        yield api
    finally:
        api.disconnect()


# --- 1. an error drops the mode to 0, another client re-enables the arm there -----------------
@pytest.mark.parametrize("seen", [True, False], ids=["error_seen", "error_unseen"])
def test_mode_drop_then_outside_reenable_never_streams_in_mode_0(emulator, seen):
    robot = make_robot(emulator)
    with robot:
        robot.send(delta(0.005))
        emulator.raise_controller_error(31)
        if seen:
            with pytest.raises(RobotCommandError) as err:
                robot.send(delta(0.005))
            assert err.value.reason == "controller_error" and err.value.code == 31
        with other_client(emulator) as studio:  # clears the error and enables the arm in mode 0
            studio.clean_error()
            studio.motion_enable(True)
            studio.set_mode(0)
            studio.set_state(0)
        assert emulator.mode == 0 and emulator.state == 2
        next_report(emulator)
        with pytest.raises(RobotCommandError) as err:
            robot.send(delta(0.005))
        assert err.value.reason == "not_ready" and "mode 7 set again" in str(err.value)
        assert emulator.mode == MODE_CARTESIAN_ONLINE
        robot.send(delta(0.005))  # streams again, in mode 7
        assert not emulator.moves_in_mode(0)
        assert len(emulator.moves_in_mode(MODE_CARTESIAN_ONLINE)) == 2


# --- 2. the e-stop while a motion call blocks (the arm is paused) -----------------------------
def test_estop_while_motion_call_blocks_goes_out_within_100_ms(emulator):
    robot = make_robot(emulator)
    robot.connect()
    guard = guard_for(robot)
    try:
        with other_client(emulator) as pendant:
            pendant.set_state(3)  # paused
        next_report(emulator)
        moves = len(emulator.moves)
        got = {}
        mover = threading.Thread(target=lambda: got.setdefault("ack", guard.handle(delta(0.005))),
                                 daemon=True)
        mover.start()
        time.sleep(0.3)
        assert mover.is_alive(), "the SDK's set_position should wait while the arm is paused"
        t0 = time.monotonic()
        stopper = threading.Thread(target=lambda: guard.emergency_stop("test"), daemon=True)
        stopper.start()
        stopper.join(1.0)
        elapsed = time.monotonic() - t0
        assert not stopper.is_alive(), "the e-stop waited behind the blocked motion call"
        assert elapsed < 0.1, f"e-stop took {elapsed:.3f} s"
        stops = [r for r in emulator.requests_of(SET_STATE, robot_client(emulator)) if r.payload == b"\x04"]
        assert stops and stops[0].time - t0 < 0.1 and emulator.state == 4
        mover.join(2.0)
        assert not mover.is_alive()
        assert not got["ack"].accepted and got["ack"].reason.split(":")[0] in ("not_ready", "estop")
        assert len(emulator.moves) == moves  # the blocked target never ran
    finally:
        emulator.stop()  # whatever the test saw, nothing stays blocked
        robot.disconnect()


# --- 3. a motion reply that carries a warning -------------------------------------------------
@pytest.mark.parametrize("warning", [12, 14])
def test_motion_reply_with_warning_is_refused_with_its_code(emulator, warning):
    robot = make_robot(emulator)
    with robot:
        start = robot.get_state().ee_pose[:3].astype(np.float64)
        emulator.warn_next_move = warning
        with pytest.raises(RobotCommandError) as err:
            robot.send(delta(0.01))
        assert err.value.reason == "controller_warning" and err.value.code == warning
        assert f"W{warning}" in str(err.value)
        assert not emulator.moves and emulator.warn == 0  # not executed, and cleared
        # not taken for applied: the next step starts from the arm, not the target it never reached
        np.testing.assert_allclose(robot.reference().position, start, atol=1e-4)
        assert guard_for(robot).handle(delta(0.01)).accepted
        assert len(emulator.moves) == 1


# --- 4. a gripper fault and a read timeout ----------------------------------------------------
def test_gripper_fault_and_read_timeout_keep_the_bridge_publishing(emulator):
    from services.robot_bridge.service import Bridge
    from services.robot_bridge.settings import BridgeSettings

    robot = make_robot(emulator)
    with robot:
        settings = BridgeSettings(arm="left", backend="xarm", xarm_address=emulator.host,
                                  multicast_scouting=False)
        bus = StubBus()
        bridge = Bridge(settings, bus, robot, robot.kin)
        assert bridge.publish_state() is not None
        emulator.gripper_fault = 5  # the SDK's get_gripper_position now answers a bare 102
        for _ in range(3):
            state = bridge.publish_state()
            assert state is not None and state.connected
        assert robot.faults["gripper_fault"] == 3
        emulator.gripper_fault = 0
        emulator.withhold[GET_JOINT_POS] = 1  # no reply: the SDK times out (code 3) after 2 s
        assert bridge.publish_state() is None  # that tick is skipped, counted
        assert bus.faults["state_unavailable"] == 1
        emulator.withhold[GET_ERROR] = 1
        assert bridge.publish_state() is not None  # the error codes fall back to the last report
        assert bridge.publish_state() is not None
        assert robot.faults["read_code3"] == 2
        assert bridge.published == 6 and len(bus.published) == 6
        emulator.gripper_fault = 5
        with pytest.raises(RobotCommandError) as err:  # a gripper command on a faulty gripper
            robot.send(RobotCommand(kind="gripper", value=np.array([1.0])))
        assert err.value.reason == "gripper_fault" and err.value.code == 102


# --- 5. recovery after a C31 collision --------------------------------------------------------
def test_c31_collision_then_release_recovers_the_arm(emulator):
    robot = make_robot(emulator)
    with robot:
        guard = guard_for(robot)
        assert guard.handle(delta(0.005)).accepted
        emulator.raise_controller_error(31)  # collision: state 4, mode 0, motion disabled
        time.sleep(0.01)
        ack = guard.handle(delta(0.005))
        assert not ack.accepted and ack.reason.startswith("controller_error") and "C31" in ack.reason
        assert robot.get_state().error == 31
        guard.emergency_stop("operator")
        before = len(emulator.requests)
        assert guard.release_estop("operator")  # clean_error, clean_warn, enable, mode 7, state 0
        ours = [r.register for r in emulator.requests[before:] if r.client == robot_client(emulator)]
        # clean_warn answers 1 while C31 stands (the SDK returns the raw status): clean_error first
        assert CLEAN_ERR in ours and ours.index(CLEAN_ERR) < ours.index(CLEAN_WAR)
        assert emulator.error == 0 and emulator.mode == MODE_CARTESIAN_ONLINE and emulator.state == 2
        state = robot.get_state()
        assert state.error == 0 and state.error_message == ""
        time.sleep(0.01)
        assert guard.handle(delta(0.005)).accepted


# --- the controller's own limits --------------------------------------------------------------
def test_controller_boundary_equals_the_fence_and_refuses_outside_too(emulator):
    robot = make_robot(emulator, **FENCE)
    cfg = SafetyConfig(min_command_interval=0.0, **FENCE)
    with robot:
        with other_client(emulator) as reader:  # read back by another client, from the controller
            code, states = reader.get_reduced_states(is_radian=True)
        assert code == 0 and states[0] == 1 and states[5] == 1  # reduced mode, boundary on
        assert states[1] == [750, 150, 400, -400, 340, 0]  # x_max, x_min, y_max, y_min, z_max, z_min
        assert states[1] == boundary_mm(cfg.fence_min, cfg.fence_max)
        # the bridge refuses a target outside the fence before the SDK sees it
        guard = SafetyGuard(robot, robot.kin, cfg)
        tcp = robot.get_state().ee_pose[:3].astype(np.float64)
        outside = np.array([tcp[0], tcp[1], cfg.fence_max[2] + 0.01])
        sent = len(emulator.requests_of(MOVE_LINE))
        ack = guard.handle(RobotCommand(kind="ee_target", value=outside))
        assert not ack.accepted and ack.reason.startswith("outside_fence")
        assert len(emulator.requests_of(MOVE_LINE)) == sent
        # the controller refuses it too: sent past the bridge, it trips C35 at the boundary
        robot.send(RobotCommand(kind="ee_target", value=outside))
        assert len(emulator.requests_of(MOVE_LINE)) == sent + 1
        assert wait_for(lambda: emulator.error == 35) and not emulator.moves  # a moment after the reply
        np.testing.assert_allclose(robot.get_state().ee_pose[:3], tcp, atol=1e-4)
        with pytest.raises(RobotCommandError) as err:
            robot.send(delta(0.005))
        assert err.value.code == 35 and "C35 safety boundary" in str(err.value)


# --- a dropped link -------------------------------------------------------------------------
def test_dropped_link_is_reconnected_and_reenabled(emulator):
    robot = make_robot(emulator)
    with robot:
        robot.send(delta(0.005))
        emulator.drop_links()
        assert wait_for(lambda: not robot.is_connected, 3.0), "the SDK did not see the link drop"
        with pytest.raises(RobotLinkLostError):
            robot.send(delta(0.005))  # the command that met the drop is not sent
        assert robot.is_connected and emulator.mode == MODE_CARTESIAN_ONLINE and emulator.state == 2
        assert len(emulator.requests_of(GET_VERSION)) == 2  # connected again, enable sequence rerun
        robot.send(delta(0.005))
        assert len(emulator.moves) == 2


# --- the wire itself, on free ports (no SDK, no privileged port) ------------------------------
def _request(sock, trans, register, payload=b""):
    sock.sendall(struct.pack(">HHHB", trans, 2, len(payload) + 1, register) + payload)
    head = sock.recv(8)
    t, prot, length, reg, status = struct.unpack(">HHHBB", head)
    data = b""
    while len(data) < length - 2:
        data += sock.recv(length - 2 - len(data))
    assert (t, prot, reg) == (trans, 2, register)
    return status, data


def test_frames_and_status_bits_on_free_ports():
    with XArmEmulator("127.0.0.1", control_port=0, normal_port=0, rich_port=0) as emu:
        with socket.create_connection(("127.0.0.1", emu.ports["control"]), timeout=2.0) as sock:
            status, version = _request(sock, 1, GET_VERSION)
            assert version.rstrip(b"\0") == b"6,6,XI130412B21C01,AC1300,v2.3.0"
            assert status == 0x10  # not ready: stopped, motion disabled
            emu.raise_controller_error(31)
            status, codes = _request(sock, 2, CLEAN_WAR)
            assert status & 0x40 and codes == b""  # the error bit: the SDK's clean_warn returns 1
            status, codes = _request(sock, 3, GET_ERROR)
            assert codes == bytes([31, 0])
            _request(sock, 4, CLEAN_ERR)
            status, state = _request(sock, 5, GET_STATE)
            assert not status & 0x40 and state == bytes([4])
        with socket.create_connection(("127.0.0.1", emu.ports["rich"]), timeout=2.0) as sock:
            report = b""
            while len(report) < 245:
                report += sock.recv(245 - len(report))
            assert struct.unpack(">I", report[:4])[0] == 245
            assert report[4] == 4 | 0 << 4 and report[89:91] == bytes([0, 0])  # state 4, mode 0

"""The xarm backend against the controller as it really behaves (issue 45).

Each test here failed on the backend before the fix: mode drop and an outside re-enable, an
e-stop while a motion call blocks, a warning on a motion reply, a gripper fault and a read
timeout, recovery after a C31 collision; and the controller's own limits set at connect.
"""

from __future__ import annotations

import logging
import threading
import time

import numpy as np
import pytest

from services.common.logs import FaultCounter
from services.common.messages import RobotCommand
from services.robot_bridge.kinematics import XArm6Kinematics
from services.robot_bridge.robot import RobotCommandError, RobotConfigurationError
from services.robot_bridge.safety import SafetyConfig, SafetyGuard
from services.robot_bridge.xarm_backend import MODE_CARTESIAN_ONLINE, XArmConfig
from services.robot_bridge.xarm_limits import XARM6_1305_JOINT_LIMITS, boundary_mm
from tests.robot_bridge.fake_xarm import FakeXArmAPI
from tests.robot_bridge.test_xarm_backend import KIN, delta, make


def guard_for(robot, **cfg):
    return SafetyGuard(robot, KIN, SafetyConfig(min_command_interval=0.0, **cfg))


def moves_in_mode(fake, mode):
    """Targets the controller took (not refused for an error) while in `mode`."""
    return [target for m, target in fake.moves if m == mode]


# --- 1. the mode: an error drops it to 0, another client re-enables the arm there -------------
@pytest.mark.parametrize("seen", [True, False], ids=["error_seen", "error_unseen"])
def test_mode_drop_then_outside_reenable_never_streams_in_mode_0(seen):
    robot, fakes = make()
    with robot:
        fake = fakes[0]
        robot.send(delta(0.005))
        fake.raise_controller_error(31)
        if seen:  # the bridge met the error: the next command is refused with its code
            with pytest.raises(RobotCommandError) as err:
                robot.send(delta(0.005))
            assert err.value.reason == "controller_error" and err.value.code == 31
        fake.outside_enable(mode=0)  # UFACTORY Studio clears it and enables the arm in mode 0
        fake.report_now()
        with pytest.raises(RobotCommandError) as err:
            robot.send(delta(0.005))
        assert err.value.reason == "not_ready" and "mode 7 set again" in str(err.value)
        assert fake.mode == MODE_CARTESIAN_ONLINE
        robot.send(delta(0.005))  # streams again, in mode 7
        assert not moves_in_mode(fake, 0)
        assert moves_in_mode(fake, MODE_CARTESIAN_ONLINE)


# --- 2. the e-stop while a motion call blocks (the arm is paused) -----------------------------
def _in_thread(fn, timeout):
    """Run fn in a thread: the seconds it took, or None when it still waits after `timeout`."""
    t0 = time.monotonic()
    worker = threading.Thread(target=fn, daemon=True)
    worker.start()
    worker.join(timeout)
    return None if worker.is_alive() else time.monotonic() - t0


class BlockedMotion:
    """A motion command sent through the guard while the arm is paused (state 3): the SDK's
    `set_position` waits in `xarm_wait_until_not_pause`, holding the guard's and the backend's
    command locks. On exit the fake is stopped, so nothing stays blocked whatever the test saw."""

    def __init__(self, robot, fake, guard):
        self.robot, self.fake, self.guard = robot, fake, guard
        self.ack = None

    def __enter__(self):
        self.fake.pause()
        self.mover = threading.Thread(target=self._move, daemon=True)
        self.mover.start()
        time.sleep(0.1)
        assert self.mover.is_alive(), "the motion call should block while the arm is paused"
        return self

    def _move(self):
        self.ack = self.guard.handle(delta(0.005))

    def __exit__(self, *exc):
        self.fake.set_state(4)
        self.mover.join(timeout=1.0)
        if not self.mover.is_alive():
            self.robot.disconnect()
        return False


def test_estop_while_motion_call_blocks_goes_out_within_100_ms():
    robot, fakes = make()
    robot.connect()
    fake = fakes[0]
    guard = guard_for(robot)
    with BlockedMotion(robot, fake, guard) as blocked:
        elapsed = _in_thread(lambda: guard.emergency_stop("test"), 1.0)
        assert elapsed is not None, "the e-stop waited behind the blocked motion call"
        assert elapsed < 0.1, f"e-stop took {elapsed:.3f} s"
        assert "emergency_stop" in fake.names() and fake.state == 4
        blocked.mover.join(timeout=1.0)
        assert not blocked.mover.is_alive()
        # the blocked target never ran: woken by the stop, the SDK answers 9 (not ready)
        assert not blocked.ack.accepted and blocked.ack.reason.split(":")[0] in ("not_ready", "estop")
        assert not fake.moves


def test_state_is_read_while_a_motion_call_blocks():
    robot, fakes = make()
    robot.connect()
    fake = fakes[0]
    with BlockedMotion(robot, fake, guard_for(robot)):
        got = {}
        elapsed = _in_thread(lambda: got.setdefault("state", robot.get_state()), 0.5)
        assert elapsed is not None, "get_state waited behind the blocked motion call"
        assert got["state"].connected and got["state"].mode.endswith("paused")


# --- 3. a motion reply that carries a warning -------------------------------------------------
@pytest.mark.parametrize("warning", [12, 14])
def test_motion_reply_with_warning_is_refused_with_its_code(warning):
    robot, fakes = make()
    with robot:
        fake = fakes[0]
        start = robot.get_state().ee_pose[:3].astype(np.float64)
        fake.warn_next_move = warning
        with pytest.raises(RobotCommandError) as err:
            robot.send(delta(0.01))
        assert err.value.reason == "controller_warning" and err.value.code == warning
        assert f"W{warning}" in str(err.value)
        # not taken for applied: the next step starts from the arm, not the target it never reached
        np.testing.assert_allclose(robot.reference().position, start, atol=1e-6)
        assert fake.warn_code == 0 or "clean_warn" in fake.names()
        guard = guard_for(robot)
        fake.warn_next_move = warning
        ack = guard.handle(delta(0.01))
        assert not ack.accepted and ack.reason.startswith("controller_warning") and f"W{warning}" in ack.reason
        assert guard.refusals["controller_warning"] == 1
        time.sleep(0.01)
        assert guard.handle(delta(0.01)).accepted


# --- 4. a gripper fault and a read timeout ----------------------------------------------------
class StubBus:
    """What `Bridge` asks of a Bus, in memory."""

    instance = "left"

    def __init__(self):
        self.faults = FaultCounter(logging.getLogger("tests.stub_bus"))
        self.published = []

    def publisher(self, key, msg_type, block=False):
        bus = self

        class Pub:
            def put(self, msg):
                bus.published.append((key, msg))
        return Pub()

    def subscribe(self, *args, **kwargs):
        pass

    def queryable(self, *args, **kwargs):
        pass

    def queryable_deferred(self, *args, **kwargs):
        pass


def test_gripper_fault_and_read_timeout_keep_the_bridge_publishing():
    from services.robot_bridge.service import Bridge
    from services.robot_bridge.settings import BridgeSettings

    robot, fakes = make()
    with robot:
        fake = fakes[0]
        settings = BridgeSettings(arm="left", backend="xarm", xarm_address="192.168.1.185",
                                  multicast_scouting=False)
        bus = StubBus()
        bridge = Bridge(settings, bus, robot, KIN)
        assert bridge.publish_state() is not None
        fake.gripper_fault = 5  # get_gripper_position now answers a bare 102
        for _ in range(3):
            state = bridge.publish_state()
            assert state is not None and state.connected
        assert robot.faults["gripper_fault"] == 3
        fake.gripper_fault = 0
        fake.read_timeouts["get_servo_angle"] = 1  # code 3 on one read
        fake.read_timeouts["get_err_warn_code"] = 1
        assert bridge.publish_state() is None  # that tick is skipped, counted
        assert bus.faults["state_unavailable"] == 1
        fake.read_timeouts["get_err_warn_code"] = 1
        assert bridge.publish_state() is not None  # the error codes fall back to the last report
        assert bridge.publish_state() is not None
        assert robot.faults["read_code3"] == 2
        assert bridge.published == 6 and len(bus.published) == 6
        counters = bridge.counters()
        assert counters["arm_fault_gripper_fault"] == 3 and counters["arm_fault_read_code3"] == 2
        with pytest.raises(RobotCommandError) as err:  # a gripper command on a faulty gripper
            fake.gripper_fault = 5
            robot.send(RobotCommand(kind="gripper", value=np.array([1.0])))
        assert err.value.reason == "gripper_fault" and err.value.code == 102


# --- 5. recovery after a C31 collision --------------------------------------------------------
def test_c31_collision_then_release_recovers_the_arm():
    robot, fakes = make()
    with robot:
        fake = fakes[0]
        guard = guard_for(robot)
        assert guard.handle(delta(0.005)).accepted
        fake.raise_controller_error(31)  # collision: state 4, mode 0, motion disabled
        time.sleep(0.01)
        ack = guard.handle(delta(0.005))
        assert not ack.accepted and ack.reason.startswith("controller_error") and "C31" in ack.reason
        assert robot.get_state().error == 31
        guard.emergency_stop("operator")
        assert guard.release_estop("operator")  # clean_error, clean_warn, enable, mode 7, state 0
        names = fake.names()
        last = names[len(names) - 1 - names[::-1].index("clean_error"):]
        assert last[:2] == ["clean_error", "clean_warn"]
        assert fake.error_code == 0 and fake.mode == MODE_CARTESIAN_ONLINE and fake.state == 2
        state = robot.get_state()
        assert state.error == 0 and state.error_message == ""
        time.sleep(0.01)
        assert guard.handle(delta(0.005)).accepted


def test_an_error_that_stays_is_named_at_connect():
    robot, fakes = make(sticky_error=2)
    with pytest.raises(ConnectionError, match="C2 emergency IO triggered"):
        robot.connect()


# --- the controller's own limits --------------------------------------------------------------
def test_controller_boundary_equals_the_fence_and_refuses_outside_too():
    fence = dict(fence_min=(0.15, -0.40, 0.0), fence_max=(0.75, 0.40, 0.34))  # TCP starts at z 0.333
    robot, fakes = make(config=fence)
    cfg = SafetyConfig(min_command_interval=0.0, **fence)
    with robot:
        fake = fakes[0]
        code, states = fake.get_reduced_states(is_radian=True)
        assert code == 0 and states[0] == 1 and states[5] == 1  # reduced mode, boundary on
        assert states[1] == [750, 150, 400, -400, 340, 0]  # x_max, x_min, y_max, y_min, z_max, z_min
        assert states[1] == boundary_mm(cfg.fence_min, cfg.fence_max)
        assert states[2] == pytest.approx(cfg.max_speed * 1000.0)
        np.testing.assert_allclose(states[4][:12], np.column_stack([KIN.lower, KIN.upper]).ravel(), atol=1e-9)
        # the bridge refuses a target outside the fence before the SDK sees it
        guard = SafetyGuard(robot, KIN, cfg)
        tcp = robot.get_state().ee_pose[:3].astype(np.float64)
        outside = np.array([tcp[0], tcp[1], cfg.fence_max[2] + 0.01])
        sent = len(fake.names())
        ack = guard.handle(RobotCommand(kind="ee_target", value=outside))
        assert not ack.accepted and ack.reason.startswith("outside_fence")
        assert len(fake.names()) == sent
        # the controller refuses it too: sent past the bridge, it trips C35 at the boundary
        robot.send(RobotCommand(kind="ee_target", value=outside))
        assert fake.get_err_warn_code()[1][0] == 35 and not fake.moves
        np.testing.assert_allclose(robot.get_state().ee_pose[:3], tcp, atol=1e-6)
        with pytest.raises(RobotCommandError) as err:
            robot.send(delta(0.005))
        assert err.value.code == 35 and "C35 safety boundary" in str(err.value)


def test_bridge_settings_fence_becomes_the_controller_boundary():
    """Through the service's wiring: the fence the guard enforces is the boundary read back."""
    from services.robot_bridge.service import make_robot
    from services.robot_bridge.settings import BridgeSettings

    settings = BridgeSettings(arm="left", backend="xarm", xarm_address="192.168.1.185",
                              fence_min=[0.2, -0.3, 0.05], fence_max=[0.7, 0.3, 0.4],
                              max_speed=0.2, multicast_scouting=False)
    kin = XArm6Kinematics()
    robot = make_robot(settings, None, kin)
    fakes = []

    def factory(address):
        fakes.append(FakeXArmAPI(address, do_not_open=True, kinematics=kin))
        return fakes[-1]

    robot._factory = factory
    with robot:
        code, states = fakes[0].get_reduced_states(is_radian=True)
        assert code == 0 and states[0] == 1 and states[5] == 1  # reduced mode, boundary on
        assert states[1] == [700, 200, 300, -300, 400, 50]
        assert states[1] == boundary_mm(settings.safety_config().fence_min, settings.safety_config().fence_max)
        assert states[2] == pytest.approx(200.0)  # mm/s, the bridge's max_speed


def test_xarm_defaults_are_the_guards():
    assert XArmConfig(address="x").fence_min == SafetyConfig().fence_min
    assert XArmConfig(address="x").fence_max == SafetyConfig().fence_max
    assert XArmConfig(address="x").max_tcp_speed == SafetyConfig().max_speed
    assert XArmConfig(address="x").max_joint_speed == SafetyConfig().max_joint_speed


def test_limits_not_taken_by_the_controller_refuse_the_connect():
    robot, fakes = make()
    robot._factory = _wrap(robot._factory, lambda fake: setattr(fake, "set_fence_mode", lambda on: [0]))
    with pytest.raises(RobotConfigurationError, match="safety boundary is off"):
        robot.connect()


def test_joint_ranges_by_serial_1305_narrow_ours_and_the_controllers():
    kin = XArm6Kinematics()
    robot, fakes = make(kin=kin, sn="XI130506B21C01")
    with robot:
        fake = fakes[0]
        assert kin.upper[1] == pytest.approx(XARM6_1305_JOINT_LIMITS[1][1])
        assert kin.lower[2] == pytest.approx(XARM6_1305_JOINT_LIMITS[2][0])
        assert fake.reduced_jrange[2:4] == pytest.approx(list(XARM6_1305_JOINT_LIMITS[1]))
        assert kin.limit_violations(np.array([0.0, 2.05, -1.0, 0.0, 1.0, 0.0]))  # fine by the URDF


@pytest.mark.parametrize("sn, tight", [("XI130506B21C01", True), ("XI849906B21C01", True),
                                      ("XI120406B21C01", False), ("XI850006B21C01", False)])
@pytest.mark.parametrize("controller_limits", [True, False])
def test_joint_limits_follow_the_serial(sn, tight, controller_limits):
    """J2 up to 2.025 rad and J3 from -3.822 for serial digits [2:6] in 1305..8499 (the SDK's
    `XCONF.Robot.JOINT_LIMITS[6][61305]`), our checks narrowed even without controller limits."""
    kin = XArm6Kinematics()
    urdf_j2_upper, urdf_j3_lower = kin.upper[1], kin.lower[2]
    robot, _ = make(kin=kin, sn=sn, config=dict(controller_limits=controller_limits))
    with robot:
        if tight:
            assert kin.upper[1] == pytest.approx(2.024581) and kin.lower[2] == pytest.approx(-3.822271)
        else:
            assert kin.upper[1] == pytest.approx(min(urdf_j2_upper, 2.094395))
            assert kin.lower[2] == pytest.approx(max(urdf_j3_lower, -3.92699))
        violates = bool(kin.limit_violations(np.array([0.0, 2.05, -1.0, 0.0, 1.0, 0.0])))
        assert violates == (tight or urdf_j2_upper < 2.05)


def test_old_firmware_is_refused():
    robot, _ = make(firmware=(1, 10, 9))
    with pytest.raises(RobotConfigurationError, match=r"mode 7 needs >= 1\.11\.0"):
        robot.connect()


def test_tcp_offset_rotation_mismatch_is_refused():
    def rotated(fake):
        real = fake.get_position

        def get_position(is_radian=None):
            code, pose = real(is_radian)
            return code, pose[:5] + [pose[5] + 10.0]  # a TCP offset turned 10 deg about z
        fake.get_position = get_position

    robot, _ = make()
    robot._factory = _wrap(robot._factory, rotated)
    with pytest.raises(RobotConfigurationError, match="rotation"):
        robot.connect()


def _wrap(factory, patch):
    def make_patched(address):
        fake = factory(address)
        patch(fake)
        return fake
    return make_patched


# --- hold: decelerate to a stop, never come back ----------------------------------------------
def test_hold_brakes_ahead_of_the_arm_without_coming_back():
    robot, fakes = make(config=dict(tcp_acc=2.0))
    with robot:
        fake = fakes[0]
        fake.freeze_motion = True  # the arm is still on its way when the hold comes
        start = robot.get_state().ee_pose[:3].astype(np.float64) * 1000.0
        robot.send(delta(0.025, speed=0.25))
        robot.hold()
        x = [c[2]["x"] for c in fake.calls if c[0] == "set_position"]
        assert len(x) == 2
        brake = 0.25 ** 2 / (2 * 2.0) * 1000.0  # 15.6 mm
        assert x[1] == pytest.approx(start[0] + brake, abs=1e-3)  # ahead of the arm, short of the target
        assert start[0] < x[1] < x[0]
        robot.hold()  # nothing left to stop: no new target
        assert len([c for c in fake.calls if c[0] == "set_position"]) == 2


def test_hold_near_the_target_sends_nothing():
    robot, fakes = make()  # tcp_acc 1 m/s^2: braking from 0.05 m/s takes 1.25 mm
    with robot:
        fake = fakes[0]
        robot.send(delta(0.001, speed=0.05))
        fake.freeze_motion = True
        robot.hold()
        assert len([c for c in fake.calls if c[0] == "set_position"]) == 1

"""The safety layer: unsafe commands are refused with the right reason and never reach the arm."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from services.common.messages import RobotCommand, RobotState
from services.robot_bridge.kinematics import XArm6Kinematics
from services.robot_bridge.robot import Reference, Robot, RobotCommandError
from services.robot_bridge.safety import SafetyConfig, SafetyGuard

KIN = XArm6Kinematics()
HOME = np.array([0.0, -0.2, -0.9, 0.0, 1.1, 0.0])  # TCP at (0.412, 0, 0.373), tool down


class RecordingRobot(Robot):
    """An in-memory arm that follows commands exactly and records what reached it."""

    backend = "memory"

    def __init__(self, joints=HOME):
        super().__init__("test")
        self.joints = np.array(joints, dtype=np.float64)
        self.sent: list[RobotCommand] = []
        self.holds: list[float] = []
        self.estops = 0
        self.connected = True
        self.fail_with: RobotCommandError | None = None

    @property
    def is_connected(self):
        return self.connected

    def connect(self):
        self.connected = True

    def disconnect(self):
        self.connected = False

    def get_state(self):
        pose = KIN.fk(self.joints)
        return RobotState(arm=self.arm, joints=self.joints.astype(np.float32),
                          ee_pose=pose.as_xyz_quat().astype(np.float32))

    def reference(self):
        pose = KIN.fk(self.joints)
        return Reference(self.joints.copy(), pose.position, pose.quat)

    def send(self, command):
        if self.fail_with is not None:
            raise self.fail_with
        self.sent.append(command)
        if command.kind == "ee_delta":
            res = KIN.ik_step(self.joints, command.value[:3])
            assert res.ok
            self.joints = res.joints
        elif command.kind == "joints":
            self.joints = np.asarray(command.value, dtype=np.float64)
        return command

    def hold(self):
        self.holds.append(time.monotonic())

    def emergency_stop(self):
        self.estops += 1


def guard(robot=None, **cfg):
    robot = robot or RecordingRobot()
    return SafetyGuard(robot, KIN, SafetyConfig(min_command_interval=0.0, **cfg)), robot


def ee(x=0.0, y=0.0, z=0.0, **kw):
    return RobotCommand(kind="ee_delta", value=np.array([x, y, z], dtype=np.float64), **kw)


def test_safe_step_is_applied():
    g, robot = guard()
    start = robot.reference().position
    ack = g.handle(ee(0.01, 0.005, -0.005))
    assert ack.accepted, ack.reason
    assert len(robot.sent) == 1
    np.testing.assert_allclose(ack.applied.value, [0.01, 0.005, -0.005])
    assert ack.applied.speed == pytest.approx(np.linalg.norm([0.01, 0.005, -0.005]) / 0.1)
    np.testing.assert_allclose(robot.reference().position - start, [0.01, 0.005, -0.005], atol=1e-4)


def test_step_and_speed_are_clipped_to_the_speed_limit():
    g, robot = guard(max_speed=0.1, max_step=0.03)  # at most 0.01 m per 0.1 s period
    ack = g.handle(ee(0.02, speed=5.0))
    assert ack.accepted
    np.testing.assert_allclose(ack.applied.value, [0.01, 0.0, 0.0])
    assert ack.applied.speed == pytest.approx(0.1)
    assert robot.sent[0].value[0] == pytest.approx(0.01)


def _home_tcp():
    return KIN.fk(HOME).position


NEAR_LIMIT = np.array([0.0, 0.3, 0.182, 0.0, 0.9, 0.0])  # joint 3 0.01 rad under its limit


def _toward_joint3_limit():
    jac, _ = KIN.jacobian(NEAR_LIMIT)
    row = np.linalg.inv(jac)[2, :3]
    return 0.02 * row / np.linalg.norm(row)


def _stale():
    return ee(0.005, stamp=time.time() - 5.0)


UNSAFE = [
    # (name, command factory, reason, guard kwargs, robot joints)
    ("nan value", lambda: ee(float("nan")), "nan", {}, HOME),
    ("inf speed", lambda: ee(0.005, speed=float("inf")), "nan", {}, HOME),
    ("step too large", lambda: ee(0.05), "step_too_large", {}, HOME),
    ("below the fence floor", lambda: ee(z=-0.02), "outside_fence",
     {"fence_min": (0.15, -0.4, _home_tcp()[2] - 0.01)}, HOME),
    ("beyond fence x", lambda: ee(x=0.02), "outside_fence",
     {"fence_max": (_home_tcp()[0] + 0.01, 0.4, 0.45)}, HOME),
    ("target far away", lambda: RobotCommand(kind="ee_target", value=np.array([0.9, 0.0, 0.2])),
     "step_too_large", {}, HOME),
    ("target outside fence", lambda: RobotCommand(kind="ee_target", value=_home_tcp() + [0, 0.01, 0]),
     "outside_fence", {"fence_max": (0.75, _home_tcp()[1] + 0.005, 0.45)}, HOME),
    ("beyond joint limits", lambda: RobotCommand(kind="ee_delta", value=_toward_joint3_limit()),
     "joint_limit", {"fence_min": (-1, -1, -1), "fence_max": (1, 1, 1)}, NEAR_LIMIT),
    ("joints beyond limits", lambda: RobotCommand(kind="joints", value=HOME + [0, 0, 1.2, 0, 0, 0]),
     "joint_limit", {}, HOME),
    ("joints jump", lambda: RobotCommand(kind="joints", value=HOME + [0.5, 0, 0, 0, 0, 0]),
     "step_too_large", {}, HOME),
    ("stale stamp", _stale, "stale", {}, HOME),
    ("future stamp", lambda: ee(0.005, stamp=time.time() + 5.0), "stale", {}, HOME),
    ("turn too large", lambda: RobotCommand(kind="ee_delta", value=np.array([0, 0, 0, 0.3, 0, 0.0])),
     "turn_too_large", {}, HOME),
    ("target turned too far", lambda: RobotCommand(kind="ee_target", value=np.r_[_home_tcp(), 1.0, 0.0, 0.0, 0.0]),
     "turn_too_large", {}, HOME),
]


def test_a_small_turn_is_applied_with_its_step():
    g, robot = guard()
    ack = g.handle(RobotCommand(kind="ee_delta", value=np.array([0.005, 0.0, 0.0, 0.0, 0.0, 0.1])))
    assert ack.accepted, ack.reason
    np.testing.assert_allclose(ack.applied.value, [0.005, 0.0, 0.0, 0.0, 0.0, 0.1])
    assert robot.sent[0].value.shape == (6,)


@pytest.mark.parametrize("name,make,reason,cfg,joints", UNSAFE, ids=[u[0] for u in UNSAFE])
def test_unsafe_command_is_refused(name, make, reason, cfg, joints):
    g, robot = guard(RecordingRobot(joints), **cfg)
    ack = g.handle(make())
    assert not ack.accepted
    assert ack.reason.split(":")[0] == reason, ack.reason
    assert ack.applied is None
    assert robot.sent == []
    assert g.refusals[reason] == 1


def test_after_estop_every_motion_is_refused_and_stop_is_harmless():
    g, robot = guard()
    g.emergency_stop("test")
    assert robot.estops == 1 and g.estopped
    for cmd in (ee(0.005), RobotCommand(kind="joints", value=HOME),
                RobotCommand(kind="gripper", value=np.array([1.0]))):
        ack = g.handle(cmd)
        assert not ack.accepted and ack.reason.startswith("estop")
    assert g.handle(RobotCommand(kind="stop", value=np.zeros(0))).accepted
    assert robot.sent == []


def test_rate_limit():
    g, robot = guard()
    g.config.min_command_interval = 0.05
    assert g.handle(ee(0.002)).accepted
    ack = g.handle(ee(0.002))
    assert not ack.accepted and ack.reason.startswith("rate_limit")
    time.sleep(0.06)
    assert g.handle(ee(0.002)).accepted
    assert len(robot.sent) == 2


def test_not_connected_and_backend_errors_are_acked():
    g, robot = guard()
    robot.connected = False
    ack = g.handle(ee(0.002))
    assert not ack.accepted and ack.reason.startswith("not_connected")
    robot.connected = True
    robot.fail_with = RobotCommandError("controller_error", "set_position: C31 collision", 31)
    ack = g.handle(ee(0.002))
    assert not ack.accepted and ack.reason == "controller_error: set_position: C31 collision"


def test_watchdog_holds_within_its_period():
    g, robot = guard(watchdog_period=0.2)
    g.start_watchdog()
    try:
        assert g.handle(ee(0.002)).accepted
        time.sleep(0.5)
        assert len(robot.holds) == 1, "watchdog must fire once per silence"
        waited = robot.holds[0] - g.last_motion_time
        # checked 20 times per period; generous slack for a loaded test machine
        assert 0.2 <= waited <= 0.2 + 0.1, waited
        # a stream of fresh commands keeps it quiet
        for _ in range(5):
            assert g.handle(ee(0.001)).accepted
            time.sleep(0.1)
        assert len(robot.holds) == 1
    finally:
        g.stop_watchdog()
    assert g.watchdog_stops == 1


def test_watchdog_manual_clock():
    g, robot = guard(watchdog_period=0.3)
    assert not g.check_watchdog()  # nothing in force yet
    g.handle(ee(0.002))
    t0 = time.monotonic()
    assert not g.check_watchdog(t0 + 0.1)
    assert g.check_watchdog(t0 + 0.31)
    assert not g.check_watchdog(t0 + 0.5)  # fires once
    assert len(robot.holds) == 1


def test_concurrent_commands_are_serialised():
    g, robot = guard()
    acks = []

    def worker():
        for _ in range(5):
            acks.append(g.handle(ee(0.001)))

    threads = [threading.Thread(target=worker) for _ in range(3)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    # one at a time: every command either reached the arm or was refused as out of order (stamped
    # before one that was handled first), and what reached the arm is in stamp order, each once
    assert len(acks) == 15 and all(a.accepted or a.reason.startswith("unsafe") for a in acks)
    accepted = [a.applied.stamp for a in acks if a.accepted]
    assert len(robot.sent) == len(accepted) >= 3 and [c.stamp for c in robot.sent] == sorted(accepted)


def test_replayed_and_unstamped_commands_are_refused():
    from services.common.codec import WireError

    g, robot = guard()
    first = ee(0.002, seq=1)
    assert g.handle(first).accepted
    replay = RobotCommand.decode(first.encode())  # the same bytes again, within the staleness bound
    ack = g.handle(replay)
    assert not ack.accepted and ack.reason.startswith("unsafe")
    older = ee(0.002, seq=5, stamp=first.stamp - 0.01)  # a higher seq cannot make an older stamp newer
    assert not g.handle(older).accepted
    assert g.handle(ee(0.002, seq=2)).accepted and len(robot.sent) == 2
    # a command without the sender's stamp is never stamped on arrival
    import msgpack

    raw = msgpack.unpackb(ee(0.001).encode())
    del raw["stamp"]
    with pytest.raises(WireError) as err:
        RobotCommand.decode(msgpack.packb(raw))
    assert err.value.code == "unsafe"


def test_config_validation():
    with pytest.raises(ValueError, match="fence_min"):
        SafetyConfig(fence_min=(1, 0, 0), fence_max=(0.5, 1, 1))
    with pytest.raises(ValueError, match="max_step"):
        SafetyConfig(max_step=0.0)
    with pytest.raises(ValueError, match="watchdog_period"):
        SafetyConfig(watchdog_period=float("nan"))

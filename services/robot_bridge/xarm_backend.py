"""The `xarm` backend: a UFACTORY xArm-6 through `xarm.wrapper.XArmAPI`.

The SDK works in millimetres and degrees and reports failure by return codes, not exceptions:
`(code, value)` for reads, `code` for writes; `-1` not connected, `1` uncleared controller
error, `2` uncleared warning, `9` not ready to move. Conversions to and from SI happen here
and nowhere else.

Motion mode: 7, Cartesian online trajectory planning. The planner sends one end-effector step
per 0.1 s. Servo mode 1 executes only the latest target with no velocity planning, at full
speed: a 2 cm target 10 times a second would be a train of jerks, and servo mode is meant for
streams at 100 Hz or more. Position mode 0 queues every target and decelerates to a stop at
each one (stop-and-go, and the queue lags when commands come faster than they finish). Mode 5
(Cartesian velocity) respects limits too, but integrates velocities, so the fence can only be
checked on a prediction, and the position drifts with timing jitter. Mode 7 takes absolute
targets, lets a new target replace the one in progress and plans each with the speed and
acceleration limits we pass: the fence and joint limits are checked on exactly the pose that
is sent, motion stays smooth at 10 Hz, and if commands stop the arm comes to rest at the last
(checked) target. Joint commands switch to mode 6, the joint-space counterpart.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from dataclasses import dataclass
from typing import Any, Callable

import numpy as np

from services.common.messages import RobotCommand, RobotState
from services.robot_bridge.kinematics import XArm6Kinematics, matrix_to_quat, quat_to_matrix, rotvec_matrix
from services.robot_bridge.robot import (
    Reference,
    Robot,
    RobotAlreadyConnectedError,
    RobotCommandError,
    RobotConfigurationError,
    RobotConnectionError,
    RobotLinkLostError,
    RobotNotConnectedError,
)

log = logging.getLogger(__name__)

MODE_CARTESIAN_ONLINE = 7
MODE_JOINT_ONLINE = 6
MODE_SWITCH_TIMEOUT = 1.0  # s
GRIPPER_OPEN_PULSE = 850.0  # xArm Gripper: 850 fully open, 0 closed
ARM_STATES = {1: "moving", 2: "sleeping", 3: "paused", 4: "stopped", 5: "stopped"}

# SDK return codes (xarm.x3.code.APIState and XCONF.UxbusState).
API_CODES = {
    -1: "not connected",
    -2: "not ready (not enabled, or mode/state not set)",
    -3: "API exception (bad parameter)",
    -6: "Cartesian limit",
    -7: "joint angle limit",
    -8: "out of range",
    -9: "emergency stop",
    1: "uncleared controller error",
    2: "uncleared controller warning",
    3: "reply timeout",
    8: "socket write failed",
    9: "not ready to move",
    10: "result invalid or execution failed",
    12: "parameter error",
}

# Controller error codes (C<n> on the control box) the bridge meets in practice.
CONTROLLER_ERRORS = {
    1: "emergency stop button pushed",
    2: "emergency IO triggered",
    3: "three-state switch emergency stop",
    21: "kinematic error",
    22: "self-collision",
    23: "joint angle limit",
    24: "speed limit",
    25: "planning error",
    31: "collision (abnormal current)",
    35: "safety boundary limit",
    38: "abnormal joint angle",
    40: "no IK solution",
}


def describe_controller_error(code: int) -> str:
    """Readable text for a controller error code, e.g. `C35 safety boundary limit`."""
    if code == 0:
        return ""
    text = CONTROLLER_ERRORS.get(code)
    if text is None:
        try:
            from xarm.core.config.x_code import ControllerError

            text = ControllerError(code).title["en"]
        except Exception:  # the SDK's table is a convenience; never fail on it
            text = "controller error"
    return f"C{code} {text}"


def describe_api_code(code: int) -> str:
    """Readable text for an SDK return code."""
    return f"API code {code}: {API_CODES.get(code, 'unknown')}"


@dataclass
class XArmConfig:
    """xArm backend settings.

    Attributes:
        address: controller IP address.
        tcp_speed: default TCP speed, m/s, when a command gives none.
        tcp_acc: TCP acceleration, m/s^2.
        joint_speed: default joint speed, rad/s.
        joint_acc: joint acceleration, rad/s^2.
        streaming_window: seconds after the last target during which the next ee_delta
            continues from that target rather than from the measured pose.
        gripper: True when an xArm Gripper is mounted.
        reconnect_attempts: tries to bring a dropped link back before giving up.
        reconnect_interval: seconds between reconnect tries.
        max_model_mismatch: largest allowed distance, m, between the controller's TCP position
            and our FK of its joints (a wrong TCP offset would void the fence).
    """

    address: str = ""
    tcp_speed: float = 0.1
    tcp_acc: float = 1.0
    joint_speed: float = 0.5
    joint_acc: float = 5.0
    streaming_window: float = 0.3
    gripper: bool = False
    reconnect_attempts: int = 3
    reconnect_interval: float = 0.5
    max_model_mismatch: float = 0.005

    def __post_init__(self) -> None:
        for name in ("tcp_speed", "tcp_acc", "joint_speed", "joint_acc", "streaming_window",
                     "max_model_mismatch"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a positive number, got {value!r}")
        if self.reconnect_attempts < 0:
            raise ValueError(f"reconnect_attempts must be >= 0, got {self.reconnect_attempts!r}")
        if self.reconnect_interval < 0:
            raise ValueError(f"reconnect_interval must be >= 0, got {self.reconnect_interval!r}")


def _default_api_factory(address: str) -> Any:
    from xarm.wrapper import XArmAPI

    return XArmAPI(address, is_radian=False, do_not_open=True)


class XArmRobot(Robot):
    """An xArm-6 on the UFACTORY SDK, in Cartesian online-planning mode (7).

    Args:
        arm: the arm's name.
        config: backend settings.
        kinematics: our xArm-6 model (its TCP offset must equal the controller's).
        api_factory: `address -> XArmAPI`-like object; tests pass a fake.
    """

    backend = "xarm"

    def __init__(self, arm: str, config: XArmConfig, kinematics: XArm6Kinematics,
                 api_factory: Callable[[str], Any] = _default_api_factory) -> None:
        super().__init__(arm)
        if not config.address:
            raise ValueError("address must name the xArm controller, got ''")
        self.config = config
        self.kin = kinematics
        self._factory = api_factory
        self._api: Any = None
        self._lock = threading.RLock()
        self._mode = -1
        self._target: np.ndarray | None = None  # (6,) mm/deg pose last sent in mode 7
        self._target_time = 0.0
        self._gripper = 0.0
        self._estopped = False
        self._last_reconnect = 0.0

    # --- lifecycle --------------------------------------------------------------------------
    @property
    def is_connected(self) -> bool:
        return self._api is not None and bool(self._api.connected)

    def connect(self) -> None:
        with self._lock:
            if self.is_connected and not self._estopped:
                raise RobotAlreadyConnectedError(f"xarm {self.arm!r} is already connected")
            if self._api is None:
                self._api = self._factory(self.config.address)
            try:
                if not self._api.connected:
                    self._api.connect()
            except Exception as exc:  # the SDK raises a bare Exception on a refused socket
                raise RobotConnectionError(
                    f"cannot reach xArm at {self.config.address}: {exc}") from exc
            if not self._api.connected:
                raise RobotConnectionError(f"cannot reach xArm at {self.config.address}")
            try:
                self._enable()
            except RobotCommandError as exc:
                raise RobotConnectionError(f"xArm at {self.config.address} not ready: {exc}") from exc
            self._check_model()
            self._estopped = False
            log.info("xarm %s connected at %s, mode %d", self.arm, self.config.address, self._mode)

    def _enable(self) -> None:
        """clean_warn, clean_error, motion_enable, set_mode(7), set_state(0); gripper."""
        api = self._api
        self._call("clean_warn", api.clean_warn(), allow=(0, 2))
        self._call("clean_error", api.clean_error(), allow=(0, 1, 2))
        self._call("motion_enable", api.motion_enable(enable=True))
        self._set_mode(MODE_CARTESIAN_ONLINE)
        err = self._controller_error()
        if err:
            raise RobotConnectionError(
                f"xArm still reports {describe_controller_error(err)} after clean_error")
        if self.config.gripper:
            self._call("set_gripper_enable", api.set_gripper_enable(True))
            self._call("set_gripper_mode", api.set_gripper_mode(0))
        self._target = None

    def _set_mode(self, mode: int) -> None:
        self._call("set_mode", self._api.set_mode(mode))
        self._call("set_state", self._api.set_state(0))
        # the controller reports the new mode a moment later (UFACTORY's own examples wait 1 s)
        deadline = time.monotonic() + MODE_SWITCH_TIMEOUT
        while self._api.mode != mode and time.monotonic() < deadline:
            time.sleep(0.02)
        if self._api.mode != mode:
            raise RobotCommandError("not_ready", f"controller did not enter mode {mode} "
                                                 f"(reports {self._api.mode})")
        self._mode = mode
        self._target = None

    def _check_model(self) -> None:
        joints = self._read_joints()
        code, pose = self._api.get_position(is_radian=False)
        self._call("get_position", code)
        ours = self.kin.fk(joints).position
        theirs = np.asarray(pose[:3], dtype=np.float64) / 1000.0
        gap = float(np.linalg.norm(ours - theirs))
        if gap > self.config.max_model_mismatch:
            self._api.disconnect()
            raise RobotConfigurationError(
                f"controller TCP {theirs.round(4).tolist()} m differs from our FK "
                f"{ours.round(4).tolist()} m by {gap:.4f} m: set tcp_offset to the controller's")

    def disconnect(self) -> None:
        with self._lock:
            if self._api is None:
                return
            if self._api.connected and not self._estopped:
                self._api.set_state(4)  # stop whatever motion is still planned
            self._api.disconnect()
            self._target = None
            log.info("xarm %s disconnected", self.arm)

    # --- return codes -----------------------------------------------------------------------
    def _call(self, what: str, code: int, allow: tuple[int, ...] = (0,)) -> None:
        """Turn an SDK return code into an exception (or nothing when allowed)."""
        if code in allow:
            return
        if code == -1:
            raise RobotNotConnectedError(f"xarm {self.arm}: {what}: {describe_api_code(code)}")
        err = self._controller_error() if code == 1 else 0
        if err:
            raise RobotCommandError("controller_error", f"{what}: {describe_controller_error(err)}", err)
        reason = "not_ready" if code in (-2, 9) else "vendor_error"
        raise RobotCommandError(reason, f"{what}: {describe_api_code(code)}", code)

    def _controller_error(self) -> int:
        """The controller's current error code (0 when none or unreadable)."""
        code, value = self._api.get_err_warn_code()
        return int(value[0]) if code == 0 else 0

    def _read_joints(self) -> np.ndarray:
        code, angles = self._api.get_servo_angle(is_radian=False)
        self._call("get_servo_angle", code)
        return np.radians(np.asarray(angles[:6], dtype=np.float64))

    def _with_link(self, fn: Callable[[], Any]) -> Any:
        """Run `fn`; after a dropped link reconnect (and re-enable) before raising."""
        try:
            if not self.is_connected:
                raise RobotNotConnectedError(f"xarm {self.arm}: link is down")
            return fn()
        except RobotNotConnectedError:
            if self._api is None or self._estopped:
                raise
            self._reconnect()
            raise RobotLinkLostError(
                f"xarm {self.arm}: link dropped and was re-established; the command was not sent")

    def _reconnect(self, attempts: int | None = None) -> None:
        """Bring a dropped link back: connect again and rerun the enable sequence."""
        if time.monotonic() - self._last_reconnect < self.config.reconnect_interval:
            raise RobotLinkLostError(f"xarm {self.arm}: link is down (reconnect pending)")
        attempts = self.config.reconnect_attempts if attempts is None else attempts
        for attempt in range(1, attempts + 1):
            self._last_reconnect = time.monotonic()
            log.warning("xarm %s: link lost, reconnect attempt %d/%d", self.arm, attempt, attempts)
            try:
                self._api.connect()
                if self._api.connected:
                    self._enable()  # RobotCommandError / RobotConnectionError: try again
                    log.info("xarm %s: reconnected", self.arm)
                    return
            except (RobotConnectionError, RobotCommandError) as exc:
                log.warning("xarm %s: reconnect failed: %s", self.arm, exc)
            except Exception as exc:  # the SDK's bare Exception on a refused socket
                log.warning("xarm %s: reconnect failed: %s", self.arm, exc)
            if attempt < attempts:
                time.sleep(self.config.reconnect_interval)
        raise RobotLinkLostError(f"xarm {self.arm}: link lost, {attempts} reconnect attempts failed")

    # --- state ------------------------------------------------------------------------------
    def get_state(self) -> RobotState:
        with self._lock:
            if self._api is None:
                raise RobotNotConnectedError(f"xarm {self.arm!r} was never connected")
            if not self.is_connected and not self._estopped:
                try:
                    self._reconnect(attempts=1)
                except RobotLinkLostError:
                    return self._disconnected_state()
            try:
                joints = self._read_joints()
            except RobotNotConnectedError:
                return self._disconnected_state()
            err = self._controller_error()
            pose = self.kin.fk(joints)
            if self.config.gripper:
                gcode, pulse = self._api.get_gripper_position()
                if gcode == 0 and pulse is not None:
                    self._gripper = float(np.clip(1.0 - pulse / GRIPPER_OPEN_PULSE, 0.0, 1.0))
            state = ARM_STATES.get(self._api.state, "ready")
            return RobotState(
                arm=self.arm, joints=joints.astype(np.float32),
                ee_pose=pose.as_xyz_quat().astype(np.float32), gripper=self._gripper,
                mode=f"xarm-mode{self._api.mode}-{'estop' if self._estopped else state}",
                error=int(err), error_message=describe_controller_error(int(err)), connected=True)

    def _disconnected_state(self) -> RobotState:
        return RobotState(arm=self.arm, joints=np.zeros(6, np.float32),
                          ee_pose=np.array([0, 0, 0, 1, 0, 0, 0], np.float32),
                          mode="xarm-disconnected", error=0,
                          error_message="link to the controller is down", connected=False)

    def reference(self) -> Reference:
        with self._lock:
            def read() -> Reference:
                joints = self._read_joints()
                if self._streaming():
                    pos = self._target[:3] / 1000.0
                else:
                    pos = self.kin.fk(joints).position
                return Reference(joints, pos, matrix_to_quat(self.kin.fk(joints).rotation))
            return self._with_link(read)

    def _streaming(self) -> bool:
        return (self._target is not None and self._mode == MODE_CARTESIAN_ONLINE
                and time.monotonic() - self._target_time < self.config.streaming_window)

    # --- commands ---------------------------------------------------------------------------
    def send(self, command: RobotCommand) -> RobotCommand:
        with self._lock:
            if self._estopped:
                raise RobotCommandError("estop", "emergency stop is latched; reconnect to move")
            handler = {
                "ee_delta": self._ee_delta, "ee_target": self._ee_target, "joints": self._joints,
                "gripper": self._gripper_cmd, "stop": self._stop_cmd,
            }[command.kind]
            return self._with_link(lambda: handler(command))

    def _pose_now(self) -> np.ndarray:
        code, pose = self._api.get_position(is_radian=False)
        self._call("get_position", code)
        return np.asarray(pose[:6], dtype=np.float64)  # (6,) mm, deg

    def _move_to(self, target_mm_deg: np.ndarray, speed: float) -> None:
        if self._mode != MODE_CARTESIAN_ONLINE:
            self._set_mode(MODE_CARTESIAN_ONLINE)
        t = target_mm_deg
        code = self._api.set_position(
            x=float(t[0]), y=float(t[1]), z=float(t[2]), roll=float(t[3]), pitch=float(t[4]),
            yaw=float(t[5]), speed=speed * 1000.0, mvacc=self.config.tcp_acc * 1000.0,
            is_radian=False, wait=False)
        self._call("set_position", code)
        self._target = t.copy()
        self._target_time = time.monotonic()

    def _ee_delta(self, command: RobotCommand) -> RobotCommand:
        delta = np.asarray(command.value[:3], dtype=np.float64)
        base = self._target.copy() if self._streaming() else self._pose_now()
        target = base.copy()
        target[:3] += delta * 1000.0
        value = np.asarray(command.value, dtype=np.float64)
        if value.shape[0] == 6 and np.any(value[3:]):  # turn about the TCP by a base-frame rotation vector
            now = _rpy_to_matrix(np.radians(base[3:]))
            target[3:] = np.degrees(_matrix_to_rpy(rotvec_matrix(value[3:]) @ now))
            delta = np.concatenate([delta, value[3:]])
        speed = command.speed or self.config.tcp_speed
        self._move_to(target, speed)
        return RobotCommand(kind="ee_delta", value=delta, speed=speed, seq=command.seq)

    def _ee_target(self, command: RobotCommand) -> RobotCommand:
        value = np.asarray(command.value, dtype=np.float64)
        target = self._pose_now()
        target[:3] = value[:3] * 1000.0
        if value.shape[0] == 7:
            target[3:] = np.degrees(_matrix_to_rpy(quat_to_matrix(value[3:])))
        speed = command.speed or self.config.tcp_speed
        self._move_to(target, speed)
        return RobotCommand(kind="ee_target", value=value, speed=speed, seq=command.seq)

    def _joints(self, command: RobotCommand) -> RobotCommand:
        if self._mode != MODE_JOINT_ONLINE:
            self._set_mode(MODE_JOINT_ONLINE)
        value = np.asarray(command.value, dtype=np.float64)
        speed = command.speed or self.config.joint_speed
        code = self._api.set_servo_angle(
            angle=np.degrees(value).tolist(), speed=math.degrees(speed),
            mvacc=math.degrees(self.config.joint_acc), is_radian=False, wait=False)
        self._call("set_servo_angle", code)
        return RobotCommand(kind="joints", value=value, speed=speed, seq=command.seq)

    def _gripper_cmd(self, command: RobotCommand) -> RobotCommand:
        if not self.config.gripper:
            raise RobotCommandError("no_gripper", f"xarm {self.arm} has no gripper configured")
        closed = float(np.clip(command.value[0], 0.0, 1.0))
        code = self._api.set_gripper_position(GRIPPER_OPEN_PULSE * (1.0 - closed), wait=False)
        self._call("set_gripper_position", code)
        self._gripper = closed
        return RobotCommand(kind="gripper", value=np.array([closed]), seq=command.seq)

    def _stop_cmd(self, command: RobotCommand) -> RobotCommand:
        self._hold()
        return RobotCommand(kind="stop", value=np.zeros(0), seq=command.seq)

    def hold(self) -> None:
        with self._lock:
            if self.is_connected and not self._estopped:
                self._hold()

    def _hold(self) -> None:
        """Re-target the measured pose: mode 7 plans a stop right where the arm is."""
        if self._mode == MODE_CARTESIAN_ONLINE:
            self._move_to(self._pose_now(), self.config.tcp_speed)
        else:
            self._set_mode(MODE_CARTESIAN_ONLINE)  # a mode change stops joint motion
        self._target = None

    def emergency_stop(self) -> None:
        with self._lock:
            self._estopped = True
            self._target = None
            if self._api is not None and self._api.connected:
                self._api.emergency_stop()
            log.error("xarm %s: emergency stop", self.arm)


def _matrix_to_rpy(rotation: np.ndarray) -> np.ndarray:
    """(3, 3) rotation -> (3,) xArm roll, pitch, yaw (R = Rz(yaw) Ry(pitch) Rx(roll)), rad."""
    pitch = math.asin(-float(np.clip(rotation[2, 0], -1.0, 1.0)))
    roll = math.atan2(rotation[2, 1], rotation[2, 2])
    yaw = math.atan2(rotation[1, 0], rotation[0, 0])
    return np.array([roll, pitch, yaw])


def _rpy_to_matrix(rpy: np.ndarray) -> np.ndarray:
    """xArm roll, pitch, yaw (rad) -> (3, 3) rotation R = Rz(yaw) Ry(pitch) Rx(roll)."""
    r, p, y = (float(v) for v in rpy)
    rx = np.array([[1, 0, 0], [0, math.cos(r), -math.sin(r)], [0, math.sin(r), math.cos(r)]])
    ry = np.array([[math.cos(p), 0, math.sin(p)], [0, 1, 0], [-math.sin(p), 0, math.cos(p)]])
    rz = np.array([[math.cos(y), -math.sin(y), 0], [math.sin(y), math.cos(y), 0], [0, 0, 1]])
    return rz @ ry @ rx

"""The `xarm` backend: a UFACTORY xArm-6 through `xarm.wrapper.XArmAPI`.

The SDK works in millimetres and degrees and reports failure by return codes
(`xarm_codes.py`). Conversions to and from SI happen here and nowhere else.

Motion mode: 7, Cartesian online trajectory planning (firmware >= 1.11.0, checked at connect).
The planner sends one end-effector step per 0.1 s. Servo mode 1 executes only the latest target
with no velocity planning, at full speed (meant for >= 100 Hz streams). Position mode 0 queues
every target and stops at each. Mode 5 integrates velocities, so the fence could only be
checked on a prediction. Mode 7 takes absolute targets, lets a new target replace the one in
progress and plans each with our speed and acceleration limits: the fence and joint limits are
checked on exactly the pose that is sent. Joint commands switch to mode 6.

What the real controller does that this backend handles (see `tests/robot_bridge/fake_xarm.py`
for the SDK sources of each):
- Any controller error drops the arm to mode 0, and another client may re-enable it there. The
  mode is read from the controller's report before each motion command and after any error
  seen; when it is not ours, mode 7 is set again and the command is refused (`not_ready`): a
  target is never streamed in mode 0, where targets queue.
- A motion reply that carries a warning (W12 parameter error, W14 no solution) returns 0; the
  warning is read and the command refused (`controller_warning`, with the W code).
- The SDK's motion calls block, without timeout, while the arm is paused (state 3). The e-stop
  takes no lock that a motion call can hold, and reads of the state take none either.
- `clean_warn` returns 1 while an error stands: the enable sequence clears the error first.
- The gripper answers a bare int (102) on a fault, and reads time out (code 3): counted in
  `faults`, the state still published.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from dataclasses import dataclass
from typing import Any, Callable

import numpy as np

from services.common.checks import at_least, box, positive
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
from services.robot_bridge.safety import SafetyConfig
from services.robot_bridge.xarm_codes import (  # noqa: F401  (re-exported)
    API_CODES,
    CONTROLLER_ERRORS,
    describe_api_code,
    describe_controller_error,
    describe_controller_warning,
)
from services.robot_bridge.xarm_limits import ControllerLimits, serial_joint_limits

log = logging.getLogger(__name__)

MODE_CARTESIAN_ONLINE = 7
MODE_JOINT_ONLINE = 6
MIN_FIRMWARE = (1, 11, 0)  # mode 7 (Cartesian online trajectory planning)
MODE_SWITCH_TIMEOUT = 1.0  # s; the controller reports a new mode a report (0.2 s) later
GRIPPER_OPEN_PULSE = 850.0  # xArm Gripper: 850 fully open, 0 closed
ARM_STATES = {1: "moving", 2: "sleeping", 3: "paused", 4: "stopped", 5: "stopped"}
MAX_MODEL_TURN = 0.02  # rad; controller TCP orientation vs our FK


@dataclass
class XArmConfig:
    """xArm backend settings.

    Attributes:
        address: controller IP address.
        tcp_speed: default TCP speed, m/s, when a command gives none.
        tcp_acc: TCP acceleration, m/s^2 (also the deceleration of `hold`).
        joint_speed: default joint speed, rad/s.
        joint_acc: joint acceleration, rad/s^2.
        streaming_window: seconds after the last target during which the next ee_delta
            continues from that target rather than from the measured pose.
        gripper: True when an xArm Gripper is mounted.
        gripper_speed: xArm Gripper speed, r/min (1000..5000), set at connect.
        reconnect_attempts: tries to bring a dropped link back before giving up.
        reconnect_interval: seconds between reconnect tries.
        max_model_mismatch: largest allowed distance, m, between the controller's TCP position
            and our FK of its joints (a wrong TCP offset would void the fence).
        controller_limits: set the controller's reduced mode, TCP boundary and joint ranges
            at connect from the fields below (and read them back).
        fence_min: (3,) the bridge's fence, lower corner in `base`, m.
        fence_max: (3,) upper corner, m.
        max_tcp_speed: the bridge's TCP speed limit, m/s (the controller's reduced TCP speed).
        max_joint_speed: the bridge's joint speed limit, rad/s.
    """

    address: str = ""
    tcp_speed: float = 0.1
    tcp_acc: float = 1.0
    joint_speed: float = 0.5
    joint_acc: float = 5.0
    streaming_window: float = 0.3
    gripper: bool = False
    gripper_speed: float = 1500.0
    reconnect_attempts: int = 3
    reconnect_interval: float = 0.5
    max_model_mismatch: float = 0.005
    controller_limits: bool = True
    fence_min: tuple[float, float, float] = SafetyConfig.fence_min
    fence_max: tuple[float, float, float] = SafetyConfig.fence_max
    max_tcp_speed: float = SafetyConfig.max_speed
    max_joint_speed: float = SafetyConfig.max_joint_speed

    def __post_init__(self) -> None:
        positive(self, "tcp_speed", "tcp_acc", "joint_speed", "joint_acc", "streaming_window", "max_model_mismatch",
                 "gripper_speed", "max_tcp_speed", "max_joint_speed", finite=True)
        at_least(self, 0, "reconnect_attempts", "reconnect_interval")
        box(self, "fence_min", "fence_max")


def _default_api_factory(address: str) -> Any:
    from xarm.wrapper import XArmAPI

    return XArmAPI(address, is_radian=False, do_not_open=True)


def _code_of(ret: Any) -> int:
    """A write's code: the SDK returns a bare int, or (for set_fence_mode) the reply list."""
    return int(ret[0]) if isinstance(ret, (list, tuple)) else int(ret)


class XArmRobot(Robot):
    """An xArm-6 on the UFACTORY SDK, in Cartesian online-planning mode (7).

    Locks: `_lock` serialises commands, connect and reconnect (a motion call may block in the
    SDK while the arm is paused). `emergency_stop` takes no lock; `get_state` takes none to
    read, and reconnects only when the lock is free.

    Args:
        arm: the arm's name.
        config: backend settings.
        kinematics: our xArm-6 model (its TCP offset must equal the controller's); its joint
            limits are narrowed at connect to the arm's own (by serial).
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
        self._mode = -1  # the mode we set; the controller's own is `api.mode`
        self._error_seen = False  # an error was seen since we set the mode: it dropped to 0
        self._target: np.ndarray | None = None  # (6,) mm/deg pose last sent in mode 7
        self._target_time = 0.0
        self._target_speed = 0.0  # m/s
        self._gripper = 0.0
        self._estopped = False
        self._estops = 0  # e-stops so far: an operation that saw it change stops again
        self._last_reconnect = 0.0

    # --- lifecycle --------------------------------------------------------------------------
    @property
    def is_connected(self) -> bool:
        return self._api is not None and bool(self._api.connected)

    def connect(self) -> None:
        with self._lock:
            if self.is_connected and not self._estopped:
                raise RobotAlreadyConnectedError(f"xarm {self.arm!r} is already connected")
            estops = self._estops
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
            self._check_firmware()
            try:
                self._enable(estops)
            except RobotCommandError as exc:
                raise RobotConnectionError(f"xArm at {self.config.address} not ready: {exc}") from exc
            self._check_model()
            self._estopped = self._estops != estops  # an e-stop during connect stays latched
            log.info("xarm %s connected at %s (firmware v%s, serial %s), mode %d", self.arm,
                     self.config.address, ".".join(map(str, self._api.version_number)),
                     self._api.sn, self._mode)

    def _check_firmware(self) -> None:
        version = tuple(int(v) for v in self._api.version_number)
        if version < MIN_FIRMWARE:
            self._api.disconnect()
            raise RobotConfigurationError(
                f"xArm firmware v{'.'.join(map(str, version))}: mode 7 needs "
                f">= {'.'.join(map(str, MIN_FIRMWARE))}")

    def _enable(self, estops: int) -> None:
        """clean_error, clean_warn, controller limits, motion_enable, mode 7, state 0; gripper.

        `clean_warn` answers the reply's raw status, 1 while an error stands: so the error is
        cleared first (C31 collision, C35 boundary), and an error that stays (C1: the button is
        pushed in) is reported by name.
        """
        api = self._api
        code = _code_of(api.clean_error())
        if code == -1:
            self._call("clean_error", code)
        if code not in (0, 2):
            err = self._controller_error()
            raise RobotConnectionError(
                f"xArm still reports {describe_controller_error(err) or describe_api_code(code)} "
                f"after clean_error")
        self._call("clean_warn", _code_of(api.clean_warn()), allow=(0, 2))
        own = serial_joint_limits(api.sn)  # the arm's own joint limits: our checks use them too
        self.kin.narrow_limits(np.array([lo for lo, _ in own]), np.array([hi for _, hi in own]))
        if self.config.controller_limits:
            self._set_controller_limits()
        self._call("motion_enable", api.motion_enable(enable=True))
        self._set_mode(MODE_CARTESIAN_ONLINE, estops)
        err = self._controller_error()
        if err:
            raise RobotConnectionError(
                f"xArm still reports {describe_controller_error(err)} after clean_error")
        if self.config.gripper:
            self._call("set_gripper_enable", api.set_gripper_enable(True))
            self._call("set_gripper_mode", api.set_gripper_mode(0))
            self._call("set_gripper_speed", api.set_gripper_speed(self.config.gripper_speed))
        self._target = None

    def _set_controller_limits(self) -> None:
        """Reduced mode with the fence as TCP boundary and the joint limits by serial; read back."""
        api = self._api
        cfg = self.config
        limits = ControllerLimits.build(cfg.fence_min, cfg.fence_max, self.kin.lower, self.kin.upper,
                                        cfg.max_tcp_speed, cfg.max_joint_speed)
        self._call("set_reduced_tcp_boundary", _code_of(api.set_reduced_tcp_boundary(limits.boundary)),
                   allow=(0, 2))
        self._call("set_reduced_joint_range",
                   _code_of(api.set_reduced_joint_range(limits.joint_range, is_radian=True)), allow=(0, 2))
        self._call("set_reduced_max_tcp_speed", _code_of(api.set_reduced_max_tcp_speed(limits.max_tcp_speed)),
                   allow=(0, 2))
        self._call("set_reduced_max_joint_speed",
                   _code_of(api.set_reduced_max_joint_speed(limits.max_joint_speed, is_radian=True)),
                   allow=(0, 2))
        self._call("set_fence_mode", _code_of(api.set_fence_mode(True)), allow=(0, 2))
        self._call("set_reduced_mode", _code_of(api.set_reduced_mode(True)), allow=(0, 2))
        code, states = api.get_reduced_states(is_radian=True)
        self._call("get_reduced_states", code)
        wrong = limits.mismatches(list(states))
        if wrong:
            raise RobotConfigurationError(f"xArm at {cfg.address}: controller limits not as set: "
                                          + "; ".join(wrong))
        log.info("xarm %s: controller boundary %s mm (x_max, x_min, y_max, y_min, z_max, z_min), "
                 "reduced mode on", self.arm, limits.boundary)

    def _set_mode(self, mode: int, estops: int) -> None:
        self._call("set_mode", self._api.set_mode(mode))
        self._call("set_state", self._api.set_state(0))
        self._stop_again_if_estopped(estops)
        deadline = time.monotonic() + MODE_SWITCH_TIMEOUT
        while self._api.mode != mode and time.monotonic() < deadline:
            time.sleep(0.02)
        if self._api.mode != mode:
            raise RobotCommandError("not_ready", f"controller did not enter mode {mode} "
                                                 f"(reports {self._api.mode})")
        self._mode = mode
        self._error_seen = False
        self._target = None

    def _stop_again_if_estopped(self, estops: int) -> None:
        """An e-stop that came while this operation ran (it takes no lock) may have been undone
        by our set_state(0): stop again."""
        if self._estops != estops:
            self._api.emergency_stop()
            raise RobotCommandError("estop", "emergency stop during the command")

    def _check_model(self) -> None:
        joints = self._read_joints()
        code, pose = self._api.get_position(is_radian=False)
        self._call("get_position", code)
        ours = self.kin.fk(joints)
        theirs = np.asarray(pose[:3], dtype=np.float64) / 1000.0
        gap = float(np.linalg.norm(ours.position - theirs))
        turn = _angle(ours.rotation.T @ _rpy_to_matrix(np.radians(np.asarray(pose[3:6], dtype=np.float64))))
        if gap > self.config.max_model_mismatch or turn > MAX_MODEL_TURN:
            self._api.disconnect()
            raise RobotConfigurationError(
                f"controller TCP {theirs.round(4).tolist()} m differs from our FK "
                f"{ours.position.round(4).tolist()} m by {gap:.4f} m and {turn:.3f} rad: set "
                f"tcp_offset to the controller's (and its rotation to zero)")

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
            self._error_seen = True
            raise RobotCommandError("controller_error", f"{what}: {describe_controller_error(err)}", err)
        reason = {-2: "not_ready", 9: "not_ready", 102: "gripper_fault"}.get(code, "vendor_error")
        raise RobotCommandError(reason, f"{what}: {describe_api_code(code)}", code)

    def _err_warn(self) -> tuple[int, int]:
        """The controller's (error, warning) codes, read now; the last report's on a timeout."""
        code, value = self._api.get_err_warn_code()
        if code == 0:
            return int(value[0]), int(value[1])
        if code == -1:
            return 0, 0
        self.count_fault(f"read_code{code}", f"get_err_warn_code: {describe_api_code(code)}")
        return int(self._api.error_code), int(self._api.warn_code)

    def _controller_error(self) -> int:
        return self._err_warn()[0]

    def _read_joints(self) -> np.ndarray:
        code, angles = self._api.get_servo_angle(is_radian=False)
        if code not in (0, -1):
            self.count_fault(f"read_code{code}", f"get_servo_angle: {describe_api_code(code)}")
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
        estops = self._estops
        for attempt in range(1, attempts + 1):
            self._last_reconnect = time.monotonic()
            log.warning("xarm %s: link lost, reconnect attempt %d/%d", self.arm, attempt, attempts)
            try:
                self._api.connect()
                if self._api.connected:
                    self._enable(estops)  # RobotCommandError / RobotConnectionError: try again
                    log.info("xarm %s: reconnected", self.arm)
                    return
            except (RobotConnectionError, RobotCommandError) as exc:
                log.warning("xarm %s: reconnect failed: %s", self.arm, exc)
            except Exception as exc:  # the SDK's bare Exception on a refused socket
                log.warning("xarm %s: reconnect failed: %s", self.arm, exc)
            if self._estops != estops:
                break
            if attempt < attempts:
                time.sleep(self.config.reconnect_interval)
        raise RobotLinkLostError(f"xarm {self.arm}: link lost, {attempts} reconnect attempts failed")

    # --- state ------------------------------------------------------------------------------
    def get_state(self) -> RobotState:
        api = self._api
        if api is None:
            raise RobotNotConnectedError(f"xarm {self.arm!r} was never connected")
        if not self.is_connected:
            if self._estopped or not self._lock.acquire(blocking=False):
                return self._disconnected_state()
            try:
                self._reconnect(attempts=1)
            except RobotLinkLostError:
                return self._disconnected_state()
            finally:
                self._lock.release()
        try:
            joints = self._read_joints()
        except RobotNotConnectedError:
            return self._disconnected_state()
        err, _warn = self._err_warn()
        if err:
            self._error_seen = True
        pose = self.kin.fk(joints)
        if self.config.gripper:
            self._read_gripper(api)
        state = ARM_STATES.get(api.state, "ready")
        return RobotState(
            arm=self.arm, joints=joints.astype(np.float32),
            ee_pose=pose.as_xyz_quat().astype(np.float32), gripper=self._gripper,
            mode=f"xarm-mode{api.mode}-{'estop' if self._estopped else state}",
            error=int(err), error_message=describe_controller_error(int(err)), connected=True)

    def _read_gripper(self, api: Any) -> None:
        """Update the gripper reading; a fault (a bare 102) or a timeout keeps the last one."""
        ret = api.get_gripper_position()
        if isinstance(ret, (list, tuple)) and len(ret) == 2 and ret[0] == 0 and ret[1] is not None:
            self._gripper = float(np.clip(1.0 - float(ret[1]) / GRIPPER_OPEN_PULSE, 0.0, 1.0))
            return
        code = _code_of(ret) if isinstance(ret, (int, list, tuple)) and ret != [] else -99
        if code == -1:
            return
        kind = "gripper_fault" if code == 102 else f"gripper_read_code{code}"
        self.count_fault(kind, f"get_gripper_position: {describe_api_code(code)}")

    def _disconnected_state(self) -> RobotState:
        return RobotState(arm=self.arm, joints=np.zeros(6, np.float32),
                          ee_pose=np.array([0, 0, 0, 1, 0, 0, 0], np.float32),
                          mode="xarm-disconnected", error=0,
                          error_message="link to the controller is down", connected=False)

    def reference(self) -> Reference:
        with self._lock:
            def read() -> Reference:
                joints = self._read_joints()
                pose = self.kin.fk(joints)
                pos = self._target[:3] / 1000.0 if self._streaming() else pose.position
                return Reference(joints, pos, matrix_to_quat(pose.rotation))
            return self._with_link(read)

    def _streaming(self) -> bool:
        return (self._target is not None and self._mode == MODE_CARTESIAN_ONLINE
                and not self._error_seen and self._api.mode == MODE_CARTESIAN_ONLINE
                and time.monotonic() - self._target_time < self.config.streaming_window)

    # --- commands ---------------------------------------------------------------------------
    def send(self, command: RobotCommand) -> RobotCommand:
        with self._lock:
            if self._estopped:
                raise RobotCommandError("estop", "emergency stop is latched; reconnect to move")
            estops = self._estops
            handler = {
                "ee_delta": self._ee_delta, "ee_target": self._ee_target, "joints": self._joints,
                "gripper": self._gripper_cmd, "stop": self._stop_cmd,
            }[command.kind]
            return self._with_link(lambda: handler(command, estops))

    def _ensure_mode(self, mode: int, estops: int) -> None:
        """Be in `mode` before a motion command, as the controller reports it.

        A controller error drops the arm to mode 0, and another client can re-enable it there,
        where targets queue: when the controller's mode is not the one we set, set ours again
        and refuse this command (it was built on a pose from before the change).
        """
        reported = self._api.mode
        if self._mode == mode and reported == mode and not self._error_seen:
            return
        changed = self._mode == mode  # we had it: someone or something else changed it
        err, _ = self._err_warn()
        if err:
            self._error_seen = True
            raise RobotCommandError("controller_error", f"before the command: {describe_controller_error(err)}", err)
        if changed:
            log.warning("xarm %s: controller reports mode %d, not %d (an error or another client "
                        "changed it); setting mode %d again", self.arm, reported, mode, mode)
        self._set_mode(mode, estops)
        if changed:
            raise RobotCommandError("not_ready", f"the controller had left mode {mode} (reported "
                                                 f"mode {reported}); mode {mode} set again, command not sent")

    def _motion(self, what: str, send: Callable[[], Any], estops: int) -> None:
        """Send one motion call; a warning on its reply (which the SDK returns as 0) refuses it."""
        api = self._api
        if api.has_err_warn:  # a warning left from before would be taken for this command's
            err, warn = self._err_warn()
            if err:
                self._error_seen = True
                raise RobotCommandError("controller_error", f"{what}: {describe_controller_error(err)}", err)
            if warn:
                log.info("xarm %s: clearing %s before %s", self.arm, describe_controller_warning(warn), what)
                api.clean_warn()
        self._stop_again_if_estopped(estops)
        self._call(what, _code_of(send()))
        if api.has_err_warn:
            err, warn = self._err_warn()
            if err:
                self._error_seen = True
                self._target = None
                raise RobotCommandError("controller_error", f"{what}: {describe_controller_error(err)}", err)
            if warn:
                api.clean_warn()
                self._target = None
                raise RobotCommandError("controller_warning",
                                        f"{what}: {describe_controller_warning(warn)}; not executed", warn)

    def _pose_now(self) -> np.ndarray:
        code, pose = self._api.get_position(is_radian=False)
        self._call("get_position", code)
        return np.asarray(pose[:6], dtype=np.float64)  # (6,) mm, deg

    def _move_to(self, target_mm_deg: np.ndarray, speed: float, estops: int) -> None:
        self._ensure_mode(MODE_CARTESIAN_ONLINE, estops)
        t = target_mm_deg
        self._motion("set_position", lambda: self._api.set_position(
            x=float(t[0]), y=float(t[1]), z=float(t[2]), roll=float(t[3]), pitch=float(t[4]),
            yaw=float(t[5]), speed=speed * 1000.0, mvacc=self.config.tcp_acc * 1000.0,
            is_radian=False, wait=False), estops)
        self._target = t.copy()
        self._target_time = time.monotonic()
        self._target_speed = speed

    def _ee_delta(self, command: RobotCommand, estops: int) -> RobotCommand:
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
        self._move_to(target, speed, estops)
        return RobotCommand(kind="ee_delta", value=delta, speed=speed, seq=command.seq)

    def _ee_target(self, command: RobotCommand, estops: int) -> RobotCommand:
        value = np.asarray(command.value, dtype=np.float64)
        target = self._pose_now()
        target[:3] = value[:3] * 1000.0
        if value.shape[0] == 7:
            target[3:] = np.degrees(_matrix_to_rpy(quat_to_matrix(value[3:])))
        speed = command.speed or self.config.tcp_speed
        self._move_to(target, speed, estops)
        return RobotCommand(kind="ee_target", value=value, speed=speed, seq=command.seq)

    def _joints(self, command: RobotCommand, estops: int) -> RobotCommand:
        self._ensure_mode(MODE_JOINT_ONLINE, estops)
        value = np.asarray(command.value, dtype=np.float64)
        speed = command.speed or self.config.joint_speed
        self._motion("set_servo_angle", lambda: self._api.set_servo_angle(
            angle=np.degrees(value).tolist(), speed=math.degrees(speed),
            mvacc=math.degrees(self.config.joint_acc), is_radian=False, wait=False), estops)
        return RobotCommand(kind="joints", value=value, speed=speed, seq=command.seq)

    def _gripper_cmd(self, command: RobotCommand, estops: int) -> RobotCommand:
        if not self.config.gripper:
            raise RobotCommandError("no_gripper", f"xarm {self.arm} has no gripper configured")
        closed = float(np.clip(command.value[0], 0.0, 1.0))
        self._stop_again_if_estopped(estops)
        code = _code_of(self._api.set_gripper_position(GRIPPER_OPEN_PULSE * (1.0 - closed), wait=False))
        if code == 102:
            self.count_fault("gripper_fault", "set_gripper_position: API code 102")
        self._call("set_gripper_position", code)
        self._gripper = closed
        return RobotCommand(kind="gripper", value=np.array([closed]), seq=command.seq)

    def _stop_cmd(self, command: RobotCommand, estops: int) -> RobotCommand:
        self._hold(estops)
        return RobotCommand(kind="stop", value=np.zeros(0), seq=command.seq)

    def hold(self) -> None:
        with self._lock:
            if self.is_connected and not self._estopped:
                self._hold(self._estops)

    def _hold(self, estops: int) -> None:
        """Stop as soon as the acceleration limit allows, never turning back.

        In mode 7 the arm heads for the last target. Re-targeting the measured pose would make
        it brake past that pose and return (from 0.25 m/s at 1 m/s^2 the brake takes 31 mm).
        The new target is the point on the way to the last target where braking at `tcp_acc`
        from the last commanded speed ends; when the last target is nearer, the arm stops there
        anyway and nothing is sent.
        """
        if self._mode != MODE_CARTESIAN_ONLINE or self._api.mode != MODE_CARTESIAN_ONLINE:
            if self._mode == MODE_JOINT_ONLINE:
                self._set_mode(MODE_CARTESIAN_ONLINE, estops)  # a mode change stops joint motion
            self._target = None
            return
        if self._target is None or self._error_seen:
            return
        pose = self._pose_now()
        ahead = self._target[:3] - pose[:3]  # mm
        remaining = float(np.linalg.norm(ahead))
        brake = self._target_speed ** 2 / (2.0 * self.config.tcp_acc) * 1000.0  # mm
        if remaining > brake + 1e-6:
            stop = pose.copy()
            stop[:3] += ahead / remaining * brake
            self._move_to(stop, max(self._target_speed, 1e-3), estops)
        self._target = None

    def emergency_stop(self) -> None:
        """Stop now: `set_state(4)` through the SDK, with no lock a motion call could hold."""
        self._estopped = True
        self._estops += 1
        self._target = None
        api = self._api
        if api is not None and api.connected:
            api.emergency_stop()
        log.error("xarm %s: emergency stop", self.arm)


def _angle(rotation: np.ndarray) -> float:
    """The angle of a rotation matrix, rad."""
    return math.acos(float(np.clip((np.trace(rotation) - 1.0) / 2.0, -1.0, 1.0)))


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

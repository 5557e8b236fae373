"""The safety layer: every command to an arm is checked here, and only here, before it moves.

`SafetyGuard(robot, kinematics, config).handle(command) -> CommandAck` runs, in order:
e-stop latch, NaN / infinite values, command shape, staleness of the sender's stamp, rate
limit, connection, then per kind: step size (refused above `max_step`, clipped to the speed
limit), workspace fence (a box in `base`), joint limits and reachability through the xArm-6
IK. A refused command never reaches the backend. A watchdog thread holds the arm still when
no fresh motion command arrived within `watchdog_period` after the last one.

Reasons in CommandAck.reason (snake_case, then ": detail"): estop, nan, bad_command, stale,
rate_limit, not_connected, step_too_large, turn_too_large, outside_fence, joint_limit, no_ik_solution,
unsupported, and the backend's own (controller_error, not_ready, vendor_error, no_gripper,
link_lost, sim_error).
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections import Counter
from dataclasses import dataclass

import numpy as np

from services.common.checks import at_least, box, positive
from services.common.messages import COMMAND_KINDS, CommandAck, RobotCommand
from services.common.reach import FENCE_HI, FENCE_LO
from services.robot_bridge.kinematics import XArm6Kinematics, quat_to_matrix, rotvec_matrix
from services.robot_bridge.robot import (
    Robot,
    RobotCommandError,
    RobotConnectionError,
    RobotLinkLostError,
)

log = logging.getLogger(__name__)

MOTION_KINDS = {"ee_delta", "ee_target", "joints"}


@dataclass
class SafetyConfig:
    """Limits enforced on every command (SI units; defaults are conservative).

    Attributes:
        fence_min: (3,) lower corner of the allowed TCP box in `base`, m.
        fence_max: (3,) upper corner, m.
        max_step: a TCP step longer than this is refused, m.
        max_speed: TCP speed limit, m/s; a step is clipped to `max_speed * control_period`
            and a command's speed to `max_speed`.
        min_speed: floor of the speed derived from a step, m/s.
        control_period: seconds one ee step is meant to take.
        max_joint_step: a joints command moving any joint further is refused, rad.
        max_joint_speed: joint speed limit, rad/s.
        joint_margin: joint targets closer than this to a limit are refused, rad.
        check_joint_limits: check joint limits and reachability with the xArm-6 IK.
        watchdog_period: no fresh motion command this long after the last -> hold, s.
        max_command_age: commands stamped longer ago are stale, s.
        max_clock_ahead: commands stamped further ahead of the bridge's clock are refused as stale, s.
            Small: an accepted command's stamp is the floor for every later one (replays), so one
            stamped 0.45 s ahead made the bridge refuse every sender's fresh commands for that long
            (issue 40); now at most this long. Raise it only for senders on hosts with skewed clocks.
        min_command_interval: motion commands closer together are rate limited, s.
        max_turn: an ee_target whose orientation is further than this from the tool's is refused, rad.
    """

    fence_min: tuple[float, float, float] = FENCE_LO
    fence_max: tuple[float, float, float] = FENCE_HI
    max_step: float = 0.03
    max_speed: float = 0.25
    min_speed: float = 0.005
    control_period: float = 0.1
    max_joint_step: float = 0.2
    max_joint_speed: float = 1.0
    joint_margin: float = 0.02
    check_joint_limits: bool = True
    watchdog_period: float = 0.3
    max_command_age: float = 0.5
    max_clock_ahead: float = 0.05
    min_command_interval: float = 0.04
    max_turn: float = 0.2

    def __post_init__(self) -> None:
        box(self, "fence_min", "fence_max")
        positive(self, "max_step", "max_speed", "min_speed", "control_period", "max_joint_step", "max_joint_speed",
                 "watchdog_period", "max_command_age", "max_clock_ahead", "max_turn", finite=True)
        at_least(self, 0, "joint_margin", "min_command_interval", finite=True)
        if self.min_speed > self.max_speed:
            raise ValueError(f"min_speed must be <= max_speed, got {self.min_speed!r}")


class Refused(Exception):
    """A command the guard will not pass on."""

    def __init__(self, reason: str, detail: str = "") -> None:
        super().__init__(f"{reason}: {detail}" if detail else reason)
        self.reason = reason
        self.detail = detail


class SafetyGuard:
    """Checks, clips and forwards commands to one Robot; runs the watchdog.

    Args:
        robot: the backend (sim or xarm), connected by the caller.
        kinematics: the xArm-6 model used for joint limits and reachability.
        config: the limits.
        clock: wall clock for command stamps (seconds, like `RobotCommand.stamp`).
    """

    def __init__(self, robot: Robot, kinematics: XArm6Kinematics, config: SafetyConfig,
                 clock=time.time) -> None:
        self.robot = robot
        self.kin = kinematics
        self.config = config
        self._clock = clock
        self._lo = np.asarray(config.fence_min, dtype=np.float64)
        self._hi = np.asarray(config.fence_max, dtype=np.float64)
        self._lock = threading.RLock()
        self._estopped = False
        self._last_motion = -math.inf  # monotonic time of the last accepted motion command
        self._last_rate = -math.inf  # monotonic time of the last rate-checked command
        self._armed = False  # a motion command is in force and the watchdog watches it
        self.refusals: Counter[str] = Counter()
        self.accepted = 0
        self.watchdog_stops = 0
        self._last_order: tuple[float, int] | None = None  # (stamp, seq) of the last accepted command
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    # --- e-stop and watchdog ----------------------------------------------------------------
    @property
    def estopped(self) -> bool:
        return self._estopped

    @property
    def last_motion_time(self) -> float:
        """`time.monotonic()` of the last accepted motion command (-inf before the first)."""
        return self._last_motion

    def latch_estop(self) -> None:
        """Refuse motion from now on, without waiting for the lock (a Zenoh callback calls
        this; setting a bool is atomic). `emergency_stop` then stops the arm."""
        self._estopped = True
        self._armed = False

    def release_estop(self, source: str = "") -> bool:
        """Lift a latched e-stop: reconnect the backend (which re-enables an arm after an e-stop)
        and accept motion again. Returns False, changing nothing, when no e-stop is latched.

        Raises:
            RobotConnectionError: the arm could not be re-enabled (the e-stop stays latched).
        """
        with self._lock:
            if not self._estopped:
                return False
            self.robot.connect()
            self._armed = False
            self._estopped = False
        log.warning("e-stop on arm %s released%s; motion accepted again", self.robot.arm,
                    f" ({source})" if source else "")
        return True

    def emergency_stop(self, source: str = "") -> None:
        """Stop the arm at once and refuse every motion command from now on (latched)."""
        self.latch_estop()
        try:
            self.robot.emergency_stop()
        except Exception as exc:
            log.error("emergency stop on %s raised %r", self.robot.arm, exc)
        log.error("EMERGENCY STOP on arm %s%s; motion refused until an operator releases it", self.robot.arm,
                  f" ({source})" if source else "")

    def check_watchdog(self, now: float | None = None) -> bool:
        """Hold the arm if the last motion command is older than the watchdog period.

        Returns:
            True when the watchdog fired on this call.
        """
        now = time.monotonic() if now is None else now
        with self._lock:
            if not self._armed or now - self._last_motion < self.config.watchdog_period:
                return False
            self._armed = False
            self.watchdog_stops += 1
            n = self.watchdog_stops
        # Routine, not a fault: an end-effector step is over within one control period, so a
        # planner that thinks longer than the watchdog period leaves a still arm to hold. Logged
        # the first time and at powers of ten, each one at debug level.
        level = logging.INFO if n == 1 or _power_of_ten(n) else logging.DEBUG
        log.log(level, "watchdog: no command for arm %s in %.2f s, holding still (%d holds so far)", self.robot.arm,
                now - self._last_motion, n)
        try:
            self.robot.hold()
        except (RobotConnectionError, RobotCommandError) as exc:
            log.error("watchdog hold on %s failed: %s", self.robot.arm, exc)
        return True

    def start_watchdog(self) -> None:
        """Run `check_watchdog` on a daemon thread, 20 times per watchdog period."""
        if self._thread is not None:
            return
        self._stop.clear()
        interval = self.config.watchdog_period / 20.0

        def loop() -> None:
            while not self._stop.wait(interval):
                self.check_watchdog()

        self._thread = threading.Thread(target=loop, name=f"watchdog-{self.robot.arm}", daemon=True)
        self._thread.start()

    def stop_watchdog(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None

    # --- commands ---------------------------------------------------------------------------
    def handle(self, command: RobotCommand) -> CommandAck:
        """Check one command and, if safe, send it; never raises for a bad command.

        Returns:
            CommandAck with `accepted`, the `applied` command (after clipping) or the `reason`.
        """
        with self._lock:
            try:
                applied = self._check_and_send(command)
            except Refused as exc:
                self.refusals[exc.reason] += 1
                log.warning("arm %s refused %s seq %d: %s", self.robot.arm, command.kind,
                            command.seq, exc)
                return CommandAck(accepted=False, reason=str(exc))
            self.accepted += 1
            return CommandAck(accepted=True, applied=applied)

    def _check_and_send(self, command: RobotCommand) -> RobotCommand:
        cfg = self.config
        kind = command.kind
        if kind == "stop":
            # always allowed, even after an e-stop (it can only make the arm stiller)
            self._armed = False
            if self._estopped:
                return command  # the arm is already stopped harder than `stop` would
            return self._send(command)
        if self._estopped:
            raise Refused("estop", "emergency stop is latched")
        value = np.asarray(command.value, dtype=np.float64)
        if not np.isfinite(value).all() or (command.speed is not None
                                            and not math.isfinite(command.speed)):
            raise Refused("nan", "value or speed is NaN or infinite")
        if kind not in COMMAND_KINDS or value.ndim != 1 or value.shape[0] not in COMMAND_KINDS[kind]:
            raise Refused("bad_command", f"{kind} with a value of shape {value.shape}")
        age = self._clock() - command.stamp
        if age > cfg.max_command_age:
            raise Refused("stale", f"stamp is {age:+.3f} s old (limit {cfg.max_command_age} s)")
        if -age > cfg.max_clock_ahead:
            raise Refused("stale", f"stamp is {-age:.3f} s ahead of this bridge's clock (limit {cfg.max_clock_ahead} s)")
        order = (float(command.stamp), int(command.seq))
        if self._last_order is not None and order <= self._last_order:
            raise Refused("unsafe", f"stamp {order[0]:.6f} seq {order[1]} is not after the last accepted command's "
                                    f"({self._last_order[0]:.6f}, {self._last_order[1]}): replayed or out of order")
        now = time.monotonic()
        if kind in MOTION_KINDS or kind == "gripper":
            if now - self._last_rate < cfg.min_command_interval:
                raise Refused("rate_limit", f"{now - self._last_rate:.3f} s after the previous "
                                            f"command (min {cfg.min_command_interval} s)")
            self._last_rate = now
        if not self.robot.is_connected:
            raise Refused("not_connected", f"{self.robot.backend} arm is not connected")
        if kind == "gripper":
            g = float(np.clip(value[0], 0.0, 1.0))
            applied = self._send(RobotCommand(kind="gripper", value=np.array([g]), seq=command.seq,
                                              stamp=command.stamp))
            self._last_order = order
            return applied
        checked = {"ee_delta": self._check_ee_delta, "ee_target": self._check_ee_target,
                   "joints": self._check_joints}[kind](command, value)
        applied = self._send(checked)
        self._last_order = order
        self._last_motion = time.monotonic()
        self._armed = True
        return applied

    def _reference(self):
        try:
            return self.robot.reference()
        except RobotConnectionError as exc:
            raise Refused("not_connected", str(exc)) from None
        except RobotCommandError as exc:
            raise Refused(exc.reason, str(exc)) from None

    def _step_and_speed(self, step: np.ndarray, speed: float | None) -> tuple[np.ndarray, float]:
        """Refuse a too-long step; clip it (and the speed) to the speed limit."""
        cfg = self.config
        length = float(np.linalg.norm(step))
        if length > cfg.max_step:
            raise Refused("step_too_large", f"{length:.4f} m > max_step {cfg.max_step} m")
        reach = cfg.max_speed * cfg.control_period
        if length > reach:
            step = step * (reach / length)
            length = reach
        if speed is None:
            speed = length / cfg.control_period
        speed = float(np.clip(speed, cfg.min_speed, cfg.max_speed))
        return step, speed

    def _check_fence(self, target: np.ndarray) -> None:
        if not (np.all(target >= self._lo) and np.all(target <= self._hi)):
            raise Refused("outside_fence", f"target {np.round(target, 4).tolist()} m outside "
                                           f"{self._lo.tolist()}..{self._hi.tolist()}")

    def _check_reach(self, joints: np.ndarray, target: np.ndarray,
                     rotation: np.ndarray | None) -> None:
        if not self.config.check_joint_limits:
            return
        res = self.kin.ik(joints, target, rotation, margin=self.config.joint_margin)
        if not res.ok:
            raise Refused(res.reason, res.detail)

    def _check_ee_delta(self, command: RobotCommand, value: np.ndarray) -> RobotCommand:
        ref = self._reference()
        step, speed = self._step_and_speed(value[:3], command.speed)
        target = ref.position + step
        self._check_fence(target)
        rotation = quat_to_matrix(ref.quat)
        turn = value[3:] if value.shape[0] == 6 and np.any(value[3:] != 0.0) else None
        if turn is not None:  # a rotation vector in the base frame, about the tool's origin
            angle = float(np.linalg.norm(turn))
            if angle > self.config.max_turn:
                raise Refused("turn_too_large", f"{angle:.3f} rad > max_turn {self.config.max_turn} rad")
            rotation = rotvec_matrix(turn) @ rotation
        self._check_reach(ref.joints, target, rotation)
        out = step if turn is None else np.concatenate([step, turn])
        return RobotCommand(kind="ee_delta", value=out, speed=speed, seq=command.seq, stamp=command.stamp)

    def _check_ee_target(self, command: RobotCommand, value: np.ndarray) -> RobotCommand:
        ref = self._reference()
        step = value[:3] - ref.position
        clipped, speed = self._step_and_speed(step, command.speed)
        target = ref.position + clipped
        self._check_fence(target)
        rotation = quat_to_matrix(value[3:]) if value.shape[0] == 7 else quat_to_matrix(ref.quat)
        turn = _angle(quat_to_matrix(ref.quat).T @ rotation)
        if turn > self.config.max_turn:
            raise Refused("turn_too_large", f"{turn:.3f} rad > max_turn {self.config.max_turn} rad")
        self._check_reach(ref.joints, target, rotation)
        out = target if value.shape[0] == 3 else np.concatenate([target, value[3:]])
        return RobotCommand(kind="ee_target", value=out, speed=speed, seq=command.seq,
                            stamp=command.stamp)

    def _check_joints(self, command: RobotCommand, value: np.ndarray) -> RobotCommand:
        cfg = self.config
        ref = self._reference()
        violations = self.kin.limit_violations(value, cfg.joint_margin)
        if violations:
            raise Refused("joint_limit", "; ".join(violations))
        jump = float(np.max(np.abs(value - ref.joints)))
        if jump > cfg.max_joint_step:
            raise Refused("step_too_large", f"joint move {jump:.3f} rad > max_joint_step "
                                            f"{cfg.max_joint_step} rad")
        target = self.kin.fk(value).position
        self._check_fence(target)
        if float(np.linalg.norm(target - ref.position)) > cfg.max_step:
            raise Refused("step_too_large", "joint move shifts the TCP by more than max_step")
        speed = float(min(command.speed or cfg.max_joint_speed, cfg.max_joint_speed))
        return RobotCommand(kind="joints", value=value, speed=speed, seq=command.seq,
                            stamp=command.stamp)

    def _send(self, command: RobotCommand) -> RobotCommand:
        try:
            return self.robot.send(command)
        except RobotLinkLostError as exc:
            raise Refused("link_lost", str(exc)) from None
        except RobotConnectionError as exc:
            raise Refused("not_connected", str(exc)) from None
        except RobotCommandError as exc:
            raise Refused(exc.reason, str(exc)) from None


def _power_of_ten(n: int) -> bool:
    while n >= 10 and n % 10 == 0:
        n //= 10
    return n == 1


def _angle(R: np.ndarray) -> float:
    """The angle of a rotation matrix, radians."""
    return math.acos(float(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0)))


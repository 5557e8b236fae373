"""`pf robot-bridge`: the only process allowed to move an arm.

One instance per arm. It connects the backend (sim or xarm), then:
- publishes RobotState on `pf/robot/<arm>/state` at `state_rate` (>= 10 Hz);
- serves `pf/robot/<arm>/command` (RobotCommand -> CommandAck) through the SafetyGuard, on one
  worker thread (Zenoh's callback threads only enqueue; commands run in arrival order);
- latches an e-stop on any sample on `pf/robot/<arm>/estop` (the latch is set in the Zenoh
  callback itself, the arm is stopped by a dedicated thread at once); a query on
  `pf/robot/<arm>/release` lifts it (re-enabling the arm; the router's access control lets only
  an operator ask);
- runs the command watchdog, and publishes Stats (accepted, refusals by reason, watchdog stops)
  every ``stats_period`` on `pf/stats/robot_bridge/<instance>` (the skeleton of every service:
  `services.common.service`).
"""

from __future__ import annotations

import logging
import queue
import threading
import time

from services.common import keys
from services.common.bus import Bus, PendingQuery
from services.common.codec import WireError
from services.common.messages import CommandAck, RobotCommand, RobotState
from services.common.service import Service, serve
from services.robot_bridge.kinematics import KinematicsConfig, XArm6Kinematics
from services.robot_bridge.robot import Robot, RobotCommandError, RobotConnectionError
from services.robot_bridge.safety import SafetyGuard
from services.robot_bridge.settings import BridgeSettings

log = logging.getLogger(__name__)

SERVICE = "robot_bridge"
COMMAND_QUEUE = 8


def make_robot(settings: BridgeSettings, bus: Bus, kin: XArm6Kinematics) -> Robot:
    """The backend named by `settings.backend`."""
    if settings.backend == "sim":
        from services.robot_bridge.sim_backend import SimConfig, SimRobot

        return SimRobot(settings.arm, bus, kin,
                        SimConfig(scene=settings.scene, timeout=settings.sim_timeout))
    from services.robot_bridge.xarm_backend import XArmConfig, XArmRobot

    return XArmRobot(settings.arm, XArmConfig(
        address=settings.xarm_address, gripper=settings.gripper,
        fence_min=tuple(settings.fence_min), fence_max=tuple(settings.fence_max),
        max_tcp_speed=settings.max_speed, max_joint_speed=settings.max_joint_speed), kin)


def connect_with_retry(robot: Robot, timeout: float) -> None:
    """Keep trying `robot.connect()` for `timeout` seconds (the simulator may start later)."""
    deadline = time.monotonic() + timeout
    while True:
        try:
            robot.connect()
            return
        except RobotConnectionError as exc:
            if time.monotonic() >= deadline:
                raise
            log.info("waiting for arm %s: %s", robot.arm, exc)
            time.sleep(0.5)


class Bridge(Service):
    """The running bridge: bus wiring around one SafetyGuard (the skeleton: `services.common.service`).

    Args:
        settings: the bridge settings.
        bus: an open Bus.
        robot: a connected backend.
        kin: the xArm-6 model.
    """

    NAME = SERVICE

    def __init__(self, settings: BridgeSettings, bus: Bus, robot: Robot, kin: XArm6Kinematics):
        super().__init__(bus, settings.stats_period)
        self.settings = settings
        self.robot = robot
        self.guard = SafetyGuard(robot, kin, settings.safety_config())
        self._commands: queue.Queue[PendingQuery[RobotCommand] | None] = queue.Queue(COMMAND_QUEUE)
        self._estop = threading.Event()
        self.state_pub = bus.publisher(keys.robot_state(settings.arm), RobotState)
        self.published = 0
        arm = settings.arm
        bus.subscribe(keys.robot_estop(arm), None, self._on_estop)
        bus.queryable_deferred(keys.robot_command(arm), RobotCommand, self._on_command)
        bus.queryable(keys.robot_release(arm), None, self._on_release)

    # --- lifecycle --------------------------------------------------------------------------
    def start(self) -> None:
        super().start()
        arm = self.settings.arm
        self.guard.start_watchdog()
        self.spawn(self._command_loop, f"commands-{arm}", essential=True)
        self.spawn(self._estop_loop, f"estop-{arm}", essential=True)
        log.info("robot bridge for arm %s (%s) serving %s", arm, self.robot.backend,
                 keys.robot_command(arm))

    def stop(self) -> None:
        self.stopping.set()
        self._estop.set()
        self.guard.stop_watchdog()
        try:
            self._commands.put_nowait(None)
        except queue.Full:
            pass
        super().stop()

    def close(self) -> None:
        self.robot.disconnect()

    def _on_estop(self, _payload: bytes, key: str) -> None:
        self.guard.latch_estop()  # refuse motion at once, even while a command is running
        self._estop.set()

    def _estop_loop(self) -> None:
        while True:
            self._estop.wait()
            if self.stopping.is_set():
                return
            self._estop.clear()
            self.guard.emergency_stop(source=keys.robot_estop(self.settings.arm))

    def _on_release(self, _request: None, key: str) -> CommandAck:
        try:
            released = self.guard.release_estop(source=key)
        except RobotConnectionError as exc:
            return CommandAck(accepted=False, reason=f"not_ready: {exc}")
        return CommandAck(accepted=True) if released else CommandAck(accepted=False,
                                                                     reason="not_estopped: no e-stop is latched")

    def _on_command(self, pending: PendingQuery[RobotCommand]) -> None:
        try:
            self._commands.put_nowait(pending)
        except queue.Full:
            raise WireError("overloaded", f"{COMMAND_QUEUE} commands already waiting") from None

    def _command_loop(self) -> None:
        while True:
            pending = self._commands.get()
            if pending is None:
                return
            try:
                pending.reply(self.guard.handle(pending.request))
            except Exception as exc:  # never let one command kill the loop
                log.exception("command handling failed")
                pending.reply_error("internal", f"{type(exc).__name__}: {exc}")

    # --- state ------------------------------------------------------------------------------
    def publish_state(self) -> RobotState | None:
        try:
            state = self.robot.get_state()
        except (RobotConnectionError, RobotCommandError) as exc:  # a read timed out, the link is down
            self.bus.faults.count("state_unavailable", str(exc))
            return None
        except Exception as exc:  # a backend bug must not end the bridge: count it, keep serving
            self.bus.faults.count(f"state_failed:{type(exc).__name__}", repr(exc))
            return None
        state.arm = self.settings.arm
        if self.guard.estopped:
            state.mode = "estop"
        self.state_pub.put(state)
        self.published += 1
        return state

    # --- reporting ------------------------------------------------------------------------
    def counters(self) -> dict[str, int]:
        g = self.guard
        return {"accepted": g.accepted, "watchdog_stops": g.watchdog_stops, "states_published": self.published,
                **{f"refused_{k}": v for k, v in g.refusals.items()},
                **{f"arm_fault_{k}": v for k, v in self.robot.faults.items()}}

    def info(self) -> dict:
        return {"arm": self.settings.arm, "backend": self.robot.backend, "estop": self.guard.estopped}

    def run(self, stop: threading.Event) -> None:
        """Publish state at the configured rate until `stop` is set."""
        period = 1.0 / self.settings.state_rate
        next_tick = time.monotonic()
        while not stop.is_set():
            self.publish_state()
            next_tick += period
            delay = next_tick - time.monotonic()
            if delay < 0:  # fell behind (a slow backend): do not try to catch up in a burst
                next_tick = time.monotonic()
                delay = 0.0
            stop.wait(delay)


def main(settings: BridgeSettings, bus: Bus, stop: threading.Event | None = None) -> None:
    """Service entry: connect the backend, serve until a signal (or `stop`) ends it."""
    kin = XArm6Kinematics(KinematicsConfig(tcp_offset=tuple(settings.tcp_offset)))
    robot = make_robot(settings, bus, kin)
    connect_with_retry(robot, settings.connect_timeout)
    serve(Bridge(settings, bus, robot, kin), stop)

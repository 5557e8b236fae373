"""The `sim` backend: the simulated arm behind `pf/sim/<scene>/robot/<arm>`.

The simulator's queryable takes a RobotCommand and answers with the RobotState after applying
it; an empty payload reads the state. The simulated end effector is a free (mocap) tool, not a
jointed arm, so this backend tracks a virtual xArm-6 whose TCP follows the tool (IK from the
previous joints, tool pointing down): the bridge's joint-limit and reachability checks then
mean in simulation what they mean on the real arm, and the published RobotState carries
those joints.
"""

from __future__ import annotations

import logging
import threading
from dataclasses import dataclass

import numpy as np

from services.common import keys
from services.common.bus import Bus, NoReply, RemoteError
from services.common.codec import WireError
from services.common.messages import RobotCommand, RobotState
from services.robot_bridge.kinematics import XArm6Kinematics, matrix_to_quat
from services.robot_bridge.robot import (
    Reference,
    Robot,
    RobotAlreadyConnectedError,
    RobotCommandError,
    RobotConnectionError,
    RobotLinkLostError,
    RobotNotConnectedError,
)

log = logging.getLogger(__name__)

TOOL_DOWN = np.diag([1.0, -1.0, -1.0])  # flange z along -z of `base`, as at the zero pose
HOME_SEED = np.array([0.0, -0.2, -0.9, 0.0, 1.1, 0.0])  # a tool-down pose in front of the base


@dataclass
class SimConfig:
    """Sim backend settings.

    Attributes:
        scene: the simulator's scene name (`<scene>` key chunk).
        timeout: seconds to wait for the simulator's reply.
        track_joints: publish the joints of a virtual xArm-6 that follows the simulated tool
            (the simulator's own joints are used when False).
    """

    scene: str = "default"
    timeout: float = 1.0
    track_joints: bool = True

    def __post_init__(self) -> None:
        keys.chunk(self.scene, "scene")
        if not self.timeout > 0:
            raise ValueError(f"timeout must be > 0, got {self.timeout!r}")


class SimRobot(Robot):
    """A simulated arm driven over the bus.

    Args:
        arm: the arm's name (the `<arm>` chunk of the simulator's key).
        bus: an open Bus.
        kinematics: the xArm-6 model for the virtual joints.
        config: backend settings.
    """

    backend = "sim"

    def __init__(self, arm: str, bus: Bus, kinematics: XArm6Kinematics, config: SimConfig) -> None:
        super().__init__(arm)
        self.bus = bus
        self.kin = kinematics
        self.config = config
        self.key = keys.sim_robot(config.scene, arm)
        self._connected = False
        self._estopped = False
        self._joints = HOME_SEED.copy()
        self._tracked = False
        # The simulator queues an ee_delta and applies it over the next period; its reply shows
        # the pose before that. `_pending` is what was sent and not yet seen to move the tool.
        self._pending = np.zeros(3)
        self._last_pos: np.ndarray | None = None
        self._lock = threading.RLock()

    @property
    def is_connected(self) -> bool:
        return self._connected

    def connect(self) -> None:
        with self._lock:
            if self._connected and not self._estopped:
                raise RobotAlreadyConnectedError(f"sim arm {self.arm!r} is already connected")
            try:
                state = self.bus.query(self.key, None, RobotState, timeout=self.config.timeout)
            except NoReply as exc:
                raise RobotConnectionError(f"no simulator answers on {self.key}") from exc
            except (RemoteError, WireError) as exc:
                raise RobotConnectionError(f"simulator on {self.key} failed: {exc}") from exc
            self._connected = True
            self._estopped = False
            self._tracked = False
            self._track(state)
            log.info("sim arm %s connected on %s, tool at %s", self.arm, self.key,
                     np.round(state.ee_pose[:3], 3).tolist())

    def disconnect(self) -> None:
        with self._lock:
            self._connected = False

    # --- queued motion ---------------------------------------------------------------------
    def _observe(self, state: RobotState) -> None:
        """Account for queued motion: moving tool consumes `_pending`; an idle one has none."""
        pos = np.asarray(state.ee_pose[:3], dtype=np.float64)
        moved = np.zeros(3) if self._last_pos is None else pos - self._last_pos
        self._last_pos = pos
        if state.mode != "moving":
            self._pending = np.zeros(3)
        elif np.any(self._pending):
            left = self._pending - moved
            # moved past what was pending (clipping, an ee_target): nothing left to account for
            self._pending = left if float(left @ self._pending) > 0.0 else np.zeros(3)

    # --- virtual joints ---------------------------------------------------------------------
    def _track(self, state: RobotState) -> RobotState:
        """Replace the state's joints with the virtual xArm-6 that reaches the tool."""
        if not self.config.track_joints:
            self._joints = np.asarray(state.joints, dtype=np.float64)
            return state
        tool = np.asarray(state.ee_pose[:3], dtype=np.float64)
        res = self.kin.ik(self._joints, tool, TOOL_DOWN)
        if not res.ok and not self._tracked:
            res = self.kin.ik(HOME_SEED, tool, TOOL_DOWN)
        if res.ok:
            self._joints = res.joints
            self._tracked = True
        elif self._tracked:
            log.warning("sim arm %s: tool at %s is out of the xArm-6's reach (%s)", self.arm,
                        np.round(tool, 3).tolist(), res.reason)
            self._tracked = False
        state.joints = self._joints.astype(np.float32)
        return state

    # --- state ------------------------------------------------------------------------------
    def _query(self, command: RobotCommand | None) -> RobotState:
        try:
            state = self.bus.query(self.key, command, RobotState, timeout=self.config.timeout)
            self._observe(state)
            return state
        except NoReply as exc:
            raise RobotLinkLostError(f"simulator on {self.key} did not answer") from exc
        except RemoteError as exc:
            raise RobotCommandError("sim_error", f"{exc.code}: {exc.message}") from exc
        except WireError as exc:
            raise RobotCommandError("sim_error", f"bad reply: {exc.message}") from exc

    def get_state(self) -> RobotState:
        with self._lock:
            self._require_connected()
            try:
                state = self._track(self._query(None))
            except RobotLinkLostError as exc:
                return RobotState(arm=self.arm, joints=self._joints.astype(np.float32),
                                  ee_pose=np.array([0, 0, 0, 1, 0, 0, 0], np.float32),
                                  mode="sim-unreachable", error_message=str(exc), connected=False)
            state.arm = self.arm
            if self._estopped:
                state.mode = "estop"
            return state

    def reference(self) -> Reference:
        with self._lock:
            self._require_connected()
            state = self._track(self._query(None))
            rotation = self.kin.fk(self._joints).rotation
            if self.config.track_joints:
                position = np.asarray(state.ee_pose[:3], dtype=np.float64)
            else:
                position = self.kin.fk(self._joints).position
            return Reference(self._joints.copy(), position + self._pending, matrix_to_quat(rotation))

    # --- commands ---------------------------------------------------------------------------
    def send(self, command: RobotCommand) -> RobotCommand:
        with self._lock:
            self._require_connected()
            if self._estopped and command.kind != "stop":
                raise RobotCommandError("estop", "emergency stop is latched; reconnect to move")
            self._track(self._query(command))
            if command.kind == "ee_delta":
                self._pending = self._pending + np.asarray(command.value[:3], dtype=np.float64)
            elif command.kind in ("ee_target", "stop"):
                self._pending = np.zeros(3)
            return command

    def hold(self) -> None:
        """The simulated tool stays where it is between commands; tell the simulator anyway."""
        with self._lock:
            if not self._connected:
                return
            try:
                self._query(RobotCommand(kind="stop", value=np.zeros(0)))
            except (RobotCommandError, RobotLinkLostError) as exc:
                log.debug("sim arm %s: stop not taken: %s", self.arm, exc)

    def emergency_stop(self) -> None:
        with self._lock:
            self._estopped = True
        self.hold()
        log.error("sim arm %s: emergency stop", self.arm)

    def _require_connected(self) -> None:
        if not self._connected:
            raise RobotNotConnectedError(f"sim arm {self.arm!r} is not connected")

"""One small Robot interface in front of every arm, simulated or real.

Callers (the safety layer, the service) never reach around it to a vendor SDK. A backend
receives commands that the safety layer has already checked and clipped; it converts them to
its own units and calls, and returns the command it really applied.

Units are SI (m, rad) on both sides of this interface; vendor units stay inside a backend.
"""

from __future__ import annotations

import abc
import logging
from collections import Counter
from dataclasses import dataclass

import numpy as np

from services.common.messages import RobotCommand, RobotState

log = logging.getLogger(__name__)


class RobotConnectionError(ConnectionError):
    """Base of every connection problem with an arm."""


class RobotNotConnectedError(RobotConnectionError):
    """An operation needs a connected robot and there is none."""


class RobotAlreadyConnectedError(RobotConnectionError):
    """`connect()` on a robot that is already connected."""


class RobotLinkLostError(RobotConnectionError):
    """The link dropped and could not be brought back."""


class RobotConfigurationError(RobotConnectionError):
    """The arm answers but does not match what the bridge was configured for."""


class RobotCommandError(RuntimeError):
    """The arm (or simulator) refused or failed a command.

    Attributes:
        code: vendor code (xArm API or controller code), 0 when none applies.
        reason: short snake_case reason for the CommandAck.
    """

    def __init__(self, reason: str, message: str, code: int = 0) -> None:
        super().__init__(message)
        self.reason = reason
        self.code = code


@dataclass
class Reference:
    """Where the next end-effector step starts from.

    Attributes:
        joints: (6,) joint angles, rad (the IK seed).
        position: (3,) TCP position in `base`, m (ee_delta is added to this).
        quat: (4,) TCP orientation (w, x, y, z).
    """

    joints: np.ndarray
    position: np.ndarray
    quat: np.ndarray


class Robot(abc.ABC):
    """An arm: connect, read state, send checked commands.

    Args:
        arm: the arm's name (the `<arm>` key chunk).
    """

    backend = "abstract"

    def __init__(self, arm: str) -> None:
        self.arm = arm
        self.faults: Counter[str] = Counter()  # kind -> count; the bridge publishes them in Stats

    def count_fault(self, kind: str, detail: str) -> None:
        """Count a fault the arm keeps working through (a gripper fault, a read timeout); log
        it the first time and at every power of ten."""
        self.faults[kind] += 1
        n = self.faults[kind]
        if n == 1 or (n % 10 == 0 and str(n).rstrip("0") == "1"):
            log.warning("%s arm %s: %s (%s, %d so far)", self.backend, self.arm, detail, kind, n)

    # --- lifecycle --------------------------------------------------------------------------
    @property
    @abc.abstractmethod
    def is_connected(self) -> bool:
        """True while the link to the arm is up."""

    @abc.abstractmethod
    def connect(self) -> None:
        """Open the link and make the arm ready to move.

        Raises:
            RobotAlreadyConnectedError: when already connected.
            RobotConnectionError: when the arm cannot be reached or readied.
        """

    @abc.abstractmethod
    def disconnect(self) -> None:
        """Leave the arm still and close the link (safe to call twice)."""

    def __enter__(self) -> "Robot":
        self.connect()
        return self

    def __exit__(self, *exc) -> None:
        self.disconnect()

    # --- state and commands -----------------------------------------------------------------
    @abc.abstractmethod
    def get_state(self) -> RobotState:
        """The arm's current state, SI units.

        Raises:
            RobotNotConnectedError: when not connected.
        """

    @abc.abstractmethod
    def reference(self) -> Reference:
        """Where the next `ee_delta` starts: the last target while streaming, else the arm."""

    @abc.abstractmethod
    def send(self, command: RobotCommand) -> RobotCommand:
        """Execute a checked command.

        Args:
            command: kind ee_delta (value (3,) m), ee_target ((3,) or (7,)), joints ((6,) rad),
                gripper ((1,) 0 open .. 1 closed) or stop.

        Returns:
            The command as really applied.

        Raises:
            RobotNotConnectedError: when not connected.
            RobotCommandError: when the arm refuses or fails the command.
        """

    @abc.abstractmethod
    def hold(self) -> None:
        """Stop moving and hold the current pose (watchdog, `stop` command)."""

    @abc.abstractmethod
    def emergency_stop(self) -> None:
        """Stop at once; the arm needs a fresh `connect()` to move again."""

    def _require_connected(self) -> None:
        if not self.is_connected:
            raise RobotNotConnectedError(f"{self.backend} arm {self.arm!r} is not connected")

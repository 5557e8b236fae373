"""The planner's link to the robot bridge: ee_delta commands and the bridge's liveness.

The bridge is present while its RobotState (published at >= 10 Hz) is fresh; a command that
gets no ack also counts as "bridge gone". Either way the controller holds.
"""

from __future__ import annotations

import logging

import numpy as np

from services.common import keys
from services.common.bus import Bus, NoReply, RemoteError
from services.common.codec import WireError
from services.common.messages import CommandAck, RobotCommand, RobotState

log = logging.getLogger(__name__)


class RobotUnavailable(RuntimeError):
    """The bridge did not answer a command, or its state is stale."""


class BridgeLink:
    """Commands for one or more arms through ``pf/robot/<arm>/command``.

    Args:
        bus: an open Bus.
        arms: arm names in action order (arm i takes action columns 3i:3i+3).
        timeout: seconds to wait for each ack.
        state_max_age: the bridge counts as gone when an arm's RobotState is older than this.
    """

    def __init__(self, bus: Bus, arms: list[str], timeout: float = 0.5, state_max_age: float = 0.5) -> None:
        self.bus = bus
        self.arms = list(arms)
        self.timeout = timeout
        self.state_max_age = state_max_age
        self._states = {arm: bus.subscribe_latest(keys.robot_state(arm), RobotState) for arm in self.arms}
        self._seq = 0

    def present(self) -> tuple[bool, str]:
        """(every arm's state is fresh and connected, reason if not)."""
        for arm, latest in self._states.items():
            age = latest.age()
            if age > self.state_max_age:
                return False, f"no fresh state from arm {arm} ({age:.1f} s)"
            msg = latest.get()
            if msg is not None and not msg.connected:
                return False, f"arm {arm} reports disconnected"
        return True, ""

    def send(self, action: np.ndarray) -> list[CommandAck]:
        """Send the (A,) action, 3 columns per arm, as ee_delta commands; returns the acks.

        Raises:
            RobotUnavailable: an arm did not answer in time or answered with an error.
        """
        acks = []
        self._seq += 1
        for i, arm in enumerate(self.arms):
            cmd = RobotCommand(kind="ee_delta", value=np.asarray(action[3 * i:3 * i + 3], dtype=np.float64),
                               seq=self._seq)
            try:
                acks.append(self.bus.query(keys.robot_command(arm), cmd, CommandAck, timeout=self.timeout))
            except NoReply:
                raise RobotUnavailable(f"arm {arm}: no ack within {self.timeout:.2f} s") from None
            except (RemoteError, WireError) as exc:
                raise RobotUnavailable(f"arm {arm}: {exc}") from None
        return acks

    def stop(self) -> None:
        """Best effort: a stop command to every arm."""
        for arm in self.arms:
            try:
                self.bus.query(keys.robot_command(arm), RobotCommand(kind="stop", value=np.zeros(0)),
                               CommandAck, timeout=self.timeout)
            except Exception as exc:  # the bridge may be the thing that is gone
                log.debug("stop to %s failed: %r", arm, exc)

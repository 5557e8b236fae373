"""The planner's link to the robot bridge: ee_delta commands and the bridge's liveness.

The bridge is present while its RobotState (published at >= 10 Hz) is fresh; a command that
gets no ack also counts as "bridge gone". Either way the controller holds, and /readyz lists
``problems()`` as its reasons.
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

    def problems(self) -> list[tuple[str, str]]:
        """``(code, detail)`` for every arm whose state is missing, stale or disconnected (empty: all fine).

        Codes: ``robot_state_missing`` (no RobotState yet), ``robot_state_stale`` (older than
        ``state_max_age``), ``robot_disconnected`` (the bridge reports its arm disconnected).
        """
        out = []
        for arm, latest in self._states.items():
            msg, age = latest.get(), latest.age()
            if msg is None:
                out.append(("robot_state_missing", f"no RobotState from arm {arm} yet"))
            elif age > self.state_max_age:
                out.append(("robot_state_stale", f"arm {arm}'s newest RobotState is {age:.1f} s old "
                                                  f"(bound {self.state_max_age:.1f} s)"))
            elif not msg.connected:
                out.append(("robot_disconnected", f"arm {arm} reports disconnected"))
        return out

    def state(self, arm: str) -> RobotState | None:
        """The newest RobotState of ``arm`` (None before the first)."""
        return self._states[arm].get()

    def present(self) -> tuple[bool, str]:
        """(every arm's state is fresh and connected, the first problem if not)."""
        problems = self.problems()
        return (False, problems[0][1]) if problems else (True, "")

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

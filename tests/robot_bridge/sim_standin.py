"""A small in-test stand-in for the simulator's arm queryable `pf/sim/<scene>/robot/<arm>`.

It follows the SPEC contract: RobotCommand -> RobotState after applying it, empty payload ->
the current state. The tool is a free point that moves by each ee_delta (no physics).
"""

from __future__ import annotations

import threading

import numpy as np

from services.common import keys
from services.common.bus import Bus
from services.common.codec import WireError
from services.common.messages import RobotCommand, RobotState


class SimArmStandIn:
    """One simulated tool served on `pf/sim/<scene>/robot/<arm>`."""

    def __init__(self, bus: Bus, scene: str, arm: str, start=(0.45, 0.0, 0.10)):
        self.arm = arm
        self.pos = np.array(start, dtype=np.float64)
        self.received: list[RobotCommand] = []
        self.reads = 0
        self._lock = threading.Lock()
        bus.queryable(keys.sim_robot(scene, arm), RobotCommand, self._serve, allow_empty=True)

    def _serve(self, command: RobotCommand | None, key: str) -> RobotState:
        with self._lock:
            if command is None:
                self.reads += 1
            else:
                self.received.append(command)
                if command.kind == "ee_delta":
                    self.pos = self.pos + np.asarray(command.value[:3])
                elif command.kind == "ee_target":
                    self.pos = np.asarray(command.value[:3], dtype=np.float64)
                elif command.kind != "stop":
                    raise WireError("bad_request", f"the stand-in does not do {command.kind}")
            return RobotState(arm=self.arm, joints=np.zeros(6, np.float32),
                              ee_pose=np.array([*self.pos, 1, 0, 0, 0], np.float32),
                              mode="sim")

    def motions(self) -> list[RobotCommand]:
        with self._lock:
            return [c for c in self.received if c.kind != "stop"]

    def stops(self) -> list[RobotCommand]:
        with self._lock:
            return [c for c in self.received if c.kind == "stop"]

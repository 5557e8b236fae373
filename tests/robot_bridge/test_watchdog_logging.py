"""Watchdog holds are routine on a slow planner (issue 18, item 3): INFO the first time and at
powers of ten, DEBUG otherwise, never a warning."""

from __future__ import annotations

import logging
import time

from tests.robot_bridge.test_safety import ee, guard


def test_routine_holds_are_info_once_then_at_powers_of_ten(caplog):
    g, robot = guard(watchdog_period=0.3)
    caplog.set_level(logging.DEBUG, logger="services.robot_bridge.safety")
    for _ in range(100):
        g.handle(ee(0.001))
        assert g.check_watchdog(time.monotonic() + 0.31)
    holds = [r for r in caplog.records if "watchdog: no command for arm" in r.getMessage()]
    assert len(holds) == 100 and len(robot.holds) == 100
    assert not [r for r in holds if r.levelno >= logging.WARNING]
    info = [r.getMessage() for r in holds if r.levelno == logging.INFO]
    assert len(info) == 3 and [m.endswith(f"({n} holds so far)") for m, n in zip(info, (1, 10, 100))] == [True] * 3

"""A simulation late at start-up is routine (issue 18, item 3): INFO once while the system starts,
WARNING only when it is still late after the grace period (then every 100th period)."""

from __future__ import annotations

import logging

from services.sim.service import Lateness


class Clock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def test_late_at_start_is_info_once_and_late_later_is_a_warning(caplog):
    caplog.set_level(logging.DEBUG, logger="services.sim.service")
    clock = Clock()
    late = Lateness(grace_s=15.0, clock=clock)
    late.start()
    for _ in range(50):  # the first seconds: other services start on the same cores
        clock.t += 0.1
        late.late(1.0)
    records = [r for r in caplog.records if "slower than real-time" in r.getMessage()]
    assert [r.levelno for r in records] == [logging.INFO]
    assert "while the system starts" in records[0].getMessage()
    clock.t += 20.0  # it persists past the grace
    for _ in range(150):
        late.late(1.0)
    records = [r for r in caplog.records if "slower than real-time" in r.getMessage()]
    assert [r.levelno for r in records] == [logging.INFO, logging.WARNING, logging.WARNING]
    assert "(51 periods late)" in records[1].getMessage() and "(150 periods late)" in records[2].getMessage()
    assert late.count == 200 and late.at_start == 50 and late.persisting == 150

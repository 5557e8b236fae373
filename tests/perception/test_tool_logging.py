"""Tool points waiting for the first RobotState are routine at start-up (issue 18, item 3): INFO
once and counted as ``tool_waiting``; a state that went stale, or none past the grace period, is
the fault ``tool_pose_missing`` at WARNING."""

from __future__ import annotations

import logging
import time
import types

import numpy as np

from services.common import keys
from services.common.messages import RobotState
from services.perception.config import PerceptionConfig
from services.perception.service import PerceptionService
from services.perception.settings import PerceptionSettings
from services.perception.sources import Frame
from tests.conftest import wait_routed, wait_until
from tests.perception.conftest import OBJECTS

RESULT = types.SimpleNamespace(objects=[], concatenated=lambda: (np.zeros((0, 3), np.float32),
                                                                  np.zeros(0, np.uint8), np.zeros(0, np.uint16)))


def _warnings(caplog, arm="left"):
    return [r for r in caplog.records if r.levelno >= logging.WARNING and f"tool_pose_missing:{arm}" in r.getMessage()]


def _service(bus) -> PerceptionService:
    config = PerceptionConfig(objects=OBJECTS, tools=({"arm": "left"},))
    return PerceptionService(PerceptionSettings(scene="table", cam="left"), config, bus)


def _snapshot(svc: PerceptionService, seq: int):
    return svc.snapshot(Frame(seq=seq, stamp=time.time(), left=None, right=None, calib=None), RESULT)


def test_waiting_for_the_first_state_is_info_then_a_stale_state_warns(bus_pair, caplog):
    server, client = bus_pair
    caplog.set_level(logging.INFO)
    svc = _service(server)
    for seq in range(5):
        assert _snapshot(svc, seq).ee_points.shape == (0, 3)
    waits = [r for r in caplog.records if "wait for its first RobotState" in r.getMessage()]
    assert len(waits) == 1 and waits[0].levelno == logging.INFO
    assert not _warnings(caplog) and svc.counts["tool_waiting:left"] == 5 and not svc.counts["tool_pose_missing:left"]
    pose = np.array([0.4, 0.1, 0.004, 1, 0, 0, 0], np.float32)
    assert wait_routed(client, keys.robot_state("left"))
    client.put(keys.robot_state("left"), RobotState(arm="left", joints=np.zeros(6, np.float32), ee_pose=pose))
    assert wait_until(lambda: _snapshot(svc, 9).ee_points.shape[0] > 0, 5.0)
    time.sleep(0.6)  # the tracker's max_age: the state went stale, which is a fault even at start-up
    assert _snapshot(svc, 10).ee_points.shape == (0, 3)
    assert len(_warnings(caplog)) == 1 and svc.counts["tool_pose_missing:left"] == 1


def test_no_state_past_the_grace_period_warns(bus_pair, caplog):
    server, _ = bus_pair
    caplog.set_level(logging.INFO)
    svc = _service(server)
    svc.tool_grace_s = 0.2
    _snapshot(svc, 0)
    assert not _warnings(caplog)
    time.sleep(0.3)
    _snapshot(svc, 1)
    assert len(_warnings(caplog)) == 1 and svc.counts["tool_waiting:left"] == 1

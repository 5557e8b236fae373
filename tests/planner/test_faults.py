"""One log line per kind of failed control step: the first, then the 10th, 100th, ...

The bridge going down used to log an ``IndexError`` traceback on every step: perception then
publishes snapshots without tool points, and the contact gate reduced over zero of them. Such a
snapshot now holds the planner with a reason; a bridge that never acknowledges, and a step that
raises, are counted the same way (an exception's traceback only the first time of its type).
"""

from __future__ import annotations

import logging
import threading

import numpy as np
import pytest
import torch

from services.common import keys
from services.common.messages import ParticleSnapshot, RobotState
from services.planner.controller import Controller, ControllerConfig
from services.planner.dynamics import ContactGate, LocalDynamics
from services.planner.mppi import MPPIConfig
from services.planner.robot import BridgeLink
from services.planner.toys import PushModel
from tests.planner.helpers import toy_cost
from tests.conftest import wait_until
from tests.planner.test_controller import FakeWorld, shifted_goal

torch.set_num_threads(1)


def planner_lines(caplog) -> list[logging.LogRecord]:
    return [r for r in caplog.records if r.name.startswith("services.planner") and r.levelno >= logging.INFO]


def controller(world, robot=None, dynamics=None, period: float = 0.1) -> Controller:
    mppi = MPPIConfig(horizon=3, num_samples=16, action_dim=3, noise_sigma=0.01, action_low=-0.01,
                      action_high=0.01, iterations=1)
    dynamics = dynamics or ContactGate(LocalDynamics(PushModel(radius=0.02)), radius=0.015)
    ctl = Controller(ControllerConfig(scene="test", model="push", control_period=period, settle_time=0.0,
                                      snapshot_max_age=0.5), mppi,
                     toy_cost(no_pass_materials=()), dynamics, world.snapshots, robot or world)
    ctl.set_goal(shifted_goal(world, 0.05, tolerance=1e-4))
    ctl.start()
    return ctl


def test_a_snapshot_without_tool_points_holds_with_one_log_line(caplog) -> None:
    caplog.set_level(logging.INFO, logger="services.planner")
    world = FakeWorld()
    world.snap = ParticleSnapshot(**{**world.snap.__dict__, "ee_points": np.zeros((0, 3), np.float32),
                                     "ee_arm": np.zeros(0, np.uint8)})  # what perception sends without the bridge
    ctl = controller(world)
    caplog.clear()
    for _ in range(9):
        ctl.step()  # raised IndexError here before
    assert ctl.state == "holding" and "no tool points for arm arm0" in ctl.reason and not world.sent
    lines = planner_lines(caplog)
    assert len(lines) == 1 and lines[0].levelno == logging.WARNING, [r.getMessage() for r in lines]
    assert "hold_no_tool" in lines[0].getMessage() and not lines[0].exc_info
    for _ in range(6):
        ctl.step()
    lines = planner_lines(caplog)
    assert len(lines) == 2 and "10 so far" in lines[1].getMessage(), [r.getMessage() for r in lines]
    assert ctl.counters["hold_no_tool"] == 1 and ctl.faults["hold_no_tool"] == 15
    assert "Traceback" not in caplog.text


class Broken(LocalDynamics):
    """A dynamics with a bug: raises IndexError every call; ends the loop after ``calls`` calls."""

    def __init__(self, calls: int, stop: threading.Event) -> None:
        super().__init__(PushModel(radius=0.02))
        self.calls, self.stop, self.n = calls, stop, 0

    def __call__(self, state, actions):
        self.n += 1
        if self.n >= self.calls:
            self.stop.set()
        return torch.zeros(0)[1]  # IndexError


def test_a_step_that_raises_logs_its_traceback_once_then_counts(caplog) -> None:
    caplog.set_level(logging.INFO, logger="services.planner")
    world = FakeWorld()
    stop = threading.Event()
    ctl = controller(world, dynamics=Broken(15, stop), period=0.002)
    caplog.clear()
    ctl.run(stop)  # returns once the 15th step has raised
    assert ctl.counters["step_error"] == 15 and ctl.faults["step_error:IndexError"] == 15
    lines = planner_lines(caplog)
    assert len(lines) == 2, [r.getMessage() for r in lines]
    first, tenth = (r.getMessage() for r in lines)
    assert "Traceback" in first and "IndexError" in first and "torch.zeros(0)[1]" in first
    assert "10 so far" in tenth and "Traceback" not in tenth
    assert "control step failed: IndexError" in ctl.reason and ctl.state == "planning"


@pytest.mark.timeout(60)
def test_a_bridge_that_never_acknowledges_logs_once_then_at_powers_of_ten(bus_pair, caplog) -> None:
    caplog.set_level(logging.INFO, logger="services.planner")
    planner_bus, bridge_bus = bus_pair  # the "bridge" publishes its state but serves no command queryable
    link = BridgeLink(planner_bus, ["arm0"], timeout=0.05, state_max_age=0.5)
    states = bridge_bus.publisher(keys.robot_state("arm0"), RobotState)
    done = threading.Event()

    def publish() -> None:
        while not done.wait(0.05):
            states.put(RobotState(arm="arm0", joints=np.zeros(6, np.float32),
                                  ee_pose=np.array([0, 0, 0, 1, 0, 0, 0], np.float32)))

    thread = threading.Thread(target=publish, daemon=True)
    thread.start()
    try:
        assert wait_until(lambda: link.present()[0], 10.0), link.problems()
        world = FakeWorld()
        ctl = controller(world, robot=link)
        caplog.clear()
        for _ in range(12):  # a new frame each period, as a camera gives: the planner plans once per snapshot
            world.snap = type(world.snap)(**{**world.snap.__dict__, "seq": world.snap.seq + 1})
            ctl.step()
        assert ctl.state == "holding" and "no ack" in ctl.reason, ctl.reason
        assert ctl.counters["hold_robot"] == 1 and ctl.faults["hold_robot"] == 12
        lines = planner_lines(caplog)
        assert len(lines) == 2, [r.getMessage() for r in lines]
        assert "no ack" in lines[0].getMessage() and "10 so far" in lines[1].getMessage()
        assert "Traceback" not in caplog.text
    finally:
        done.set()
        thread.join(2.0)


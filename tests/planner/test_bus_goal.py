"""A goal over the bus is checked as the HTTP API checks it (issue 18, item 3): a pose goal for an
object the snapshot lacks is refused with the ids there are, counted and logged; a good one is
taken. `pf planner`'s own wiring (``service.build``) on real Zenoh sessions."""

from __future__ import annotations

import logging

import numpy as np
import pytest

from services.common import keys
from services.common.messages import Goal
from services.planner.service import build, goal_problem
from services.planner.settings import PlannerSettings
from tests.conftest import wait_routed, wait_until
from tests.planner.test_readiness import ARM, MODEL, SCENE, StandInWorld


def pose_goal(object_id: int) -> Goal:
    return Goal(scene=SCENE, object_ids=np.array([object_id], np.uint16), object_pose=np.eye(4)[None], tolerance=0.01)


@pytest.fixture
def planner(bus_pair):
    planner_bus, world_bus = bus_pair
    world = StandInWorld(world_bus)
    settings = PlannerSettings(scene=SCENE, model=MODEL, arm=[ARM], http_port=0, settle_time=0.0, samples=8,
                               horizon=2, iterations=1)
    controller, _ = build(settings, planner_bus)
    assert wait_routed(world_bus, keys.planner_goal(SCENE))
    assert wait_routed(world_bus, keys.particles(SCENE))
    try:
        yield controller, world_bus
    finally:
        world.close()


def test_a_bus_goal_for_an_unknown_object_is_refused_with_the_ids(planner, caplog):
    controller, world_bus = planner
    caplog.set_level(logging.WARNING, logger="services.planner.controller")
    assert wait_until(lambda: controller.status().snapshot_seq is not None, 10)
    world_bus.put(keys.planner_goal(SCENE), pose_goal(5))
    assert wait_until(lambda: controller.faults["goal_refused:unknown_object"] == 1, 10)
    assert controller.goal is None and controller.counters["goals"] == 0
    assert controller.status().faults == {"goal_refused:unknown_object": 1}

    def refusals() -> list[str]:
        return [r.getMessage() for r in caplog.records if "goal_refused:unknown_object" in r.getMessage()]

    # the count is visible before the subscriber's thread has written its log line: wait for the line too
    assert wait_until(refusals, 10), caplog.text
    said = refusals()
    assert len(said) == 1 and "object 5 is not in the current snapshot; objects there: [0]" in said[0], said
    world_bus.put(keys.planner_goal(SCENE), pose_goal(0))
    assert wait_until(lambda: controller.goal is not None, 10)
    assert int(controller.goal.object_ids[0]) == 0 and controller.faults["goal_refused:unknown_object"] == 1


def test_goal_problem_checks_pose_goals_only_and_only_against_a_snapshot():
    assert goal_problem(pose_goal(3), [1, 2]) == "object 3 is not in the current snapshot; objects there: [1, 2]"
    assert goal_problem(pose_goal(1), [1, 2]) == ""
    assert goal_problem(pose_goal(3), None) == ""  # no snapshot yet: the controller checks when it plans
    assert goal_problem(Goal(points=np.zeros((2, 3), np.float32)), [1]) == ""

"""What the live view draws, from the controller with the analytic push world: the tool paths of the
best samples, the drift of the model's one-step prediction, the plan history, the pose goal's cloud."""

from __future__ import annotations

import math

import numpy as np
import torch

from services.common.messages import Goal
from services.planner.controller import Controller, ControllerConfig
from services.planner.history import tool_centres
from services.planner.costs import goal_cost
from services.planner.dynamics import Dynamics, LocalDynamics
from services.common.geometry import pose_matrix
from services.planner.mppi import MPPIConfig
from services.planner.state import PlanState
from services.planner.toys import PushModel
from tests.planner.helpers import SYNC, toy_cost
from tests.planner.test_controller import FakeWorld, shifted_goal


class Offset(Dynamics):
    """The push model, then every particle moved by ``offset`` metres in x: wrong by that much."""

    def __init__(self, offset: float) -> None:
        self.inner = LocalDynamics(PushModel(radius=0.02))
        self.offset = offset

    def __call__(self, state, actions):
        out = self.inner(state, actions)
        return out + torch.tensor([self.offset, 0.0, 0.0])


def controller(world: FakeWorld, dynamics: Dynamics, **config) -> Controller:
    mppi = MPPIConfig(horizon=4, num_samples=32, action_dim=3, noise_sigma=(0.01, 0.01, 1e-6),
                      action_low=(-0.015, -0.015, 0.0), action_high=(0.015, 0.015, 0.0), iterations=1)
    return Controller(ControllerConfig(scene="test", model="push", **{**SYNC, **config}), mppi, toy_cost(no_pass_materials=()),
                      dynamics, world.snapshots, world)


def run(ctl: Controller, goal: Goal, steps: int) -> None:
    ctl.set_goal(goal)
    ctl.start()
    for _ in range(steps):
        ctl.step()


def test_tool_centres_start_at_the_tool_and_add_up_the_steps() -> None:
    ee = np.array([[0.0, 0.0, 0.0], [0.02, 0.0, 0.0], [1.0, 1.0, 1.0]])
    arm = np.array([0, 0, 1])
    actions = np.array([[[0.01, 0, 0, 0, 0.01, 0], [0.01, 0, 0, 0, 0.01, 0]]])  # (1, H=2, A=6)
    paths = tool_centres(ee, arm, actions, 2)
    assert paths.shape == (1, 2, 3, 3)
    np.testing.assert_allclose(paths[0, 0], [[0.01, 0, 0], [0.02, 0, 0], [0.03, 0, 0]])
    np.testing.assert_allclose(paths[0, 1, -1], [1.0, 1.02, 1.0])


def test_a_true_model_shows_no_drift_and_a_wrong_one_is_flagged() -> None:
    world = FakeWorld()
    true = controller(world, LocalDynamics(PushModel(radius=0.02)), drift_threshold=0.005)
    run(true, shifted_goal(world, 0.04, 0.001), 4)
    assert true.iteration == 4
    assert true.status().drift_m < 1e-4 and true.counters["drift_flagged"] == 0

    world = FakeWorld()
    wrong = controller(world, Offset(0.02), drift_threshold=0.005)
    run(wrong, shifted_goal(world, 0.04, 0.001), 4)
    status = wrong.status()
    assert status.drift_m > 0.01 and wrong.counters["drift_flagged"] == wrong.iteration - 1 == 3
    view = wrong.plan_view()
    assert view.drift_flagged and view.drift_m == status.drift_m and view.still_m is not None
    first = wrong.plan_view(wrong.plans[0].iteration)
    assert first.drift_m is None and not first.drift_flagged  # nothing to compare the first plan with


def test_candidates_history_and_past_plans() -> None:
    world = FakeWorld()
    ctl = controller(world, LocalDynamics(PushModel(radius=0.02)), candidates=5, history=3)
    run(ctl, shifted_goal(world, 0.04, 0.001), 5)
    view = ctl.plan_view()
    costs = [c.cost for c in view.candidates]
    assert len(costs) == 5 and costs == sorted(costs)
    for c in view.candidates:  # (arms, H+1, 3), starting at the tool's centre
        path = np.asarray(c.path)
        assert path.shape == (1, 5, 3)
        np.testing.assert_allclose(path[0, 0], np.mean(view.tool, axis=0), atol=1e-4)
    assert np.asarray(view.plan_path).shape == (1, 5, 3)
    history = ctl.plan_history()
    assert [h.iteration for h in history] == [3, 4, 5]  # the newest 3 kept
    assert ctl.plan_view(3).iteration == 3 and ctl.plan_view(1) is None
    assert ctl.plan_view(3).snapshot_seq < ctl.plan_view(5).snapshot_seq
    assert len(view.material) == len(view.object_id) == len(view.current) == 25


def test_a_pose_goal_is_drawn_as_the_object_at_the_goal_pose() -> None:
    world = FakeWorld()
    state = PlanState.from_snapshot(world.snap)
    goal = Goal(object_ids=np.array([0]), object_pose=pose_matrix(0.05, 0.02, math.radians(30))[None],
                tolerance=0.01)
    cloud = goal_cost(toy_cost(), goal, state).goal_cloud(state).numpy()
    sel = world.snap.object_id == 0
    assert cloud.shape == (int(sel.sum()), 3)
    np.testing.assert_allclose(cloud[:, :2].mean(axis=0), [0.05, 0.02], atol=1e-5)
    np.testing.assert_allclose(cloud[:, 2], world.snap.points[sel][:, 2], atol=1e-6)  # moved in the plane only
    spread = np.linalg.norm(world.snap.points[sel][:, :2] - world.snap.points[sel][:, :2].mean(axis=0), axis=1)
    moved = np.linalg.norm(cloud[:, :2] - cloud[:, :2].mean(axis=0), axis=1)
    np.testing.assert_allclose(np.sort(moved), np.sort(spread), atol=1e-5)  # rigidly

"""The closed loop with in-memory fakes: reaching, holding and resuming, staleness, stop, timeout."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from services.common.messages import CommandAck, Goal, RobotCommand
from services.planner.controller import Controller, ControllerConfig
from services.planner.dynamics import LocalDynamics, ModelUnavailable
from services.planner.mppi import MPPIConfig
from services.planner.toys import PushModel
from tests.planner.helpers import SYNC, grid_snapshot, toy_cost

torch.set_num_threads(1)
PUSHER = [(-0.06, y, 0.01) for y in np.linspace(-0.036, 0.036, 7)]


class FakeWorld:
    """The "real" world (the analytic push model), its snapshot stream and a robot bridge."""

    def __init__(self) -> None:
        self.snap = grid_snapshot(5, ee=PUSHER)
        self.model = PushModel(radius=0.02)
        self.age = 0.0
        self.bridge_up = True
        self.sent: list[np.ndarray] = []
        self.stops = 0

    def snapshots(self):
        return self.snap, self.age

    def present(self):
        return (True, "") if self.bridge_up else (False, "no fresh state")

    def send(self, action):
        self.sent.append(action)
        s = self.snap
        new = self.model.rollout(s.points[None], s.material, s.ee_points[None], s.ee_arm, action[None, None])[0, 0]
        self.snap = type(s)(**{**s.__dict__, "seq": s.seq + 1, "points": new.numpy(),
                               "ee_points": (s.ee_points + action).astype(np.float32)})
        return [CommandAck(accepted=True, applied=RobotCommand(kind="ee_delta", value=action.astype(np.float64)))]

    def stop(self):
        self.stops += 1


class FlakyDynamics(LocalDynamics):
    def __init__(self, model) -> None:
        super().__init__(model)
        self.up = True

    def __call__(self, state, actions):
        if not self.up:
            raise ModelUnavailable("no_reply", "gone")
        return super().__call__(state, actions)


def make(world: FakeWorld, timeout: float = 60.0):
    dynamics = FlakyDynamics(PushModel(radius=0.02))
    mppi = MPPIConfig(horizon=5, num_samples=48, action_dim=3, noise_sigma=(0.01, 0.01, 1e-6),
                      action_low=(-0.015, -0.015, 0.0), action_high=(0.015, 0.015, 0.0), iterations=2)
    plans = []
    ctl = Controller(ControllerConfig(scene="test", model="push", timeout=timeout, **SYNC), mppi,
                     toy_cost(no_pass_materials=()), dynamics, world.snapshots, world, plans.append)
    return ctl, dynamics, plans


def reachable_goal(world: FakeWorld, steps: int, tolerance: float) -> Goal:
    """The pile as pushed by `steps` straight 1 cm pushes (a state the planner never saw)."""
    s = world.snap
    push = np.zeros((1, steps, 3), np.float32)
    push[..., 0] = 0.01
    final = world.model.rollout(s.points[None], s.material, s.ee_points[None], s.ee_arm, push)[0, -1]
    return Goal(points=final.numpy(), tolerance=tolerance)


def shifted_goal(world: FakeWorld, dx: float, tolerance: float) -> Goal:
    return Goal(points=(world.snap.points + np.float32([dx, 0, 0])).astype(np.float32), tolerance=tolerance)


def test_start_needs_a_goal() -> None:
    ctl, _, _ = make(FakeWorld())
    with pytest.raises(ValueError, match="goal"):
        ctl.start()
    assert ctl.state == "idle"


def test_loop_pushes_the_pile_to_the_goal_and_reports_reached() -> None:
    world = FakeWorld()
    ctl, _, plans = make(world)
    ctl.set_goal(reachable_goal(world, steps=6, tolerance=0.006))
    ctl.start()
    for _ in range(30):
        ctl.step()
        if ctl.state == "reached":
            break
    status = ctl.status()
    assert status.state == "reached", status.reason
    assert status.error_m <= 0.006 and status.iteration == len(world.sent) > 0
    assert status.cost < 0.5 and status.best_cost <= status.cost
    assert plans and plans[-1].state == "reached" and plans[-1].predicted.shape == (25, 3)
    plan = ctl.plan_view()
    assert plan.goal is not None and len(plan.current) == 25 and len(plan.predicted) == 25
    assert plan.snapshot_seq == ctl.last_plan.snapshot_seq and plan.compute_s == ctl.last_plan.compute_s > 0


class Counting(FlakyDynamics):
    """Counts the batches rolled out."""

    def __init__(self, model) -> None:
        super().__init__(model)
        self.calls = 0

    def __call__(self, state, actions):
        self.calls += 1
        return super().__call__(state, actions)


def test_plans_at_most_once_per_snapshot_even_when_the_plan_was_not_sent() -> None:
    from services.planner.robot import RobotUnavailable

    world = FakeWorld()
    ctl, _, _ = make(world)
    ctl.dynamics = ctl._mppi.dynamics = dynamics = Counting(PushModel(radius=0.02))
    ctl.set_goal(shifted_goal(world, 0.05, tolerance=0.001))
    ctl.start()
    send = world.send

    def away(action):
        raise RobotUnavailable("no ack")

    world.send = away
    ctl.step()  # planned, the bridge did not take it: holding
    planned = dynamics.calls
    assert planned == 3 and ctl.state == "holding" and not world.sent  # 2 iterations + the plan's evaluation
    world.send = send
    for _ in range(3):  # the same snapshot: no second plan from it, however fast the loop
        ctl.step()
    assert dynamics.calls == planned and ctl.counters["already_planned"] == 3 and not world.sent
    world.snap = type(world.snap)(**{**world.snap.__dict__, "seq": world.snap.seq + 1})  # the camera's next
    ctl.step()
    assert dynamics.calls == 2 * planned and len(world.sent) == 1
    assert ctl.status().plan_rate_hz == 0.0  # two plans: too few for a rate yet


def test_never_acts_twice_on_one_snapshot_nor_on_a_stale_one() -> None:
    world = FakeWorld()
    ctl, _, _ = make(world)
    ctl.set_goal(shifted_goal(world, 0.05, tolerance=0.001))
    ctl.start()
    used = world.snap
    ctl.step()
    assert len(world.sent) == 1
    world.snap = used  # no snapshot has arrived since the command
    ctl.step()
    assert len(world.sent) == 1 and ctl.counters["no_new_snapshot"] == 1
    world.snap = type(world.snap)(**{**world.snap.__dict__, "seq": world.snap.seq + 1})
    world.age = 0.6  # older than snapshot_max_age = 0.5
    ctl.step()
    assert len(world.sent) == 1 and ctl.state == "holding" and "stale" in ctl.reason
    world.age = 0.0
    ctl.step()
    assert len(world.sent) == 2 and ctl.state == "planning"


def test_holds_while_the_model_or_the_bridge_is_gone_and_resumes() -> None:
    world = FakeWorld()
    ctl, dynamics, _ = make(world)
    ctl.set_goal(shifted_goal(world, 0.05, tolerance=0.001))
    ctl.start()
    ctl.step()
    dynamics.up = False
    world.snap = type(world.snap)(**{**world.snap.__dict__, "seq": world.snap.seq + 1})
    for _ in range(3):
        ctl.step()
    assert ctl.state == "holding" and "world model" in ctl.reason and len(world.sent) == 1
    dynamics.up = True
    ctl.step()
    assert ctl.state == "planning" and len(world.sent) == 2
    world.bridge_up = False
    ctl.step()
    assert ctl.state == "holding" and "robot bridge" in ctl.reason and len(world.sent) == 2
    world.bridge_up = True
    ctl.step()
    assert ctl.state == "planning" and len(world.sent) == 3
    assert ctl.counters["hold_model"] == 1 and ctl.counters["hold_robot"] == 1


def test_stop_and_timeout() -> None:
    world = FakeWorld()
    ctl, _, _ = make(world)
    ctl.set_goal(shifted_goal(world, 0.05, tolerance=0.001))
    ctl.start()
    ctl.step()
    ctl.stop()
    assert ctl.state == "stopped" and world.stops == 1
    ctl.step()
    assert len(world.sent) == 1
    ctl, _, _ = make(world, timeout=1e-3)
    ctl.set_goal(shifted_goal(world, 0.05, tolerance=0.001))
    ctl.start()
    import time

    time.sleep(0.01)
    ctl.step()
    assert ctl.state == "failed" and "timeout" in ctl.reason


def test_a_goal_for_a_missing_object_fails_cleanly() -> None:
    world = FakeWorld()
    ctl, _, _ = make(world)
    pose = np.eye(4)[None]
    ctl.set_goal(Goal(object_ids=np.array([7], np.uint16), object_pose=pose, tolerance=0.01))
    ctl.start()
    ctl.step()
    assert ctl.state == "failed" and "7" in ctl.reason and not world.sent


def test_a_new_goal_while_planning_replaces_the_cost() -> None:
    world = FakeWorld()
    ctl, _, plans = make(world)
    ctl.set_goal(reachable_goal(world, steps=6, tolerance=0.001))
    ctl.start()
    for _ in range(5):
        ctl.step()
    assert ctl.status().cost < 0.95  # progress towards the first goal
    ctl.set_goal(shifted_goal(world, -0.1, tolerance=0.001))  # somewhere else entirely
    assert ctl.state == "planning"
    ctl.step()
    status = ctl.status()
    assert status.cost == pytest.approx(1.0, abs=1e-5)  # normalised against the state it was set in
    assert status.counters["goals"] == 2 and len(status.cost_history) == 1


class SlowDynamics(LocalDynamics):
    """The push model, ``delay`` seconds per rollout (a world model on a loaded machine)."""

    def __init__(self, delay: float) -> None:
        super().__init__(PushModel(radius=0.02))
        self.delay = delay

    def __call__(self, state, actions):
        import time

        time.sleep(self.delay)
        return super().__call__(state, actions)


def test_a_snapshot_that_ages_past_the_bound_while_planning_is_not_acted_on() -> None:
    world = FakeWorld()
    mppi = MPPIConfig(horizon=3, num_samples=16, action_dim=3, noise_sigma=0.01, action_low=-0.01, action_high=0.01,
                      iterations=2)  # two rollouts and the plan's evaluation: >= 0.18 s of planning
    ctl = Controller(ControllerConfig(scene="test", model="push", snapshot_max_age=0.5, settle_time=0.0), mppi,
                     toy_cost(no_pass_materials=()), SlowDynamics(0.06), world.snapshots, world)
    ctl.set_goal(shifted_goal(world, 0.05, tolerance=0.001))
    ctl.start()
    world.age = 0.4  # fresh when planning starts, 0.58 s or older when the plan is ready
    ctl.step()
    assert not world.sent and ctl.state == "holding" and "plan dropped" in ctl.reason, ctl.reason
    assert ctl.counters["stale_plan_dropped"] == 1 and ctl.model_fault(10.0)[0] == "too_slow"
    world.age = 0.0  # the same planning time from a fresh snapshot is in time
    world.snap = type(world.snap)(**{**world.snap.__dict__, "seq": world.snap.seq + 1})
    ctl.step()
    assert len(world.sent) == 1 and ctl.state == "planning" and ctl.model_fault(10.0) is None

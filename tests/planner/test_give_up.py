"""A diverging goal gives up (issue 18, item 3): with a stand-in world whose pile slides away from
the goal at every step whatever the arm does, the planner finishes ``failed`` once the error has
been over ``give_up_growth`` x its best for ``give_up_steps`` steps, with a reason saying so."""

from __future__ import annotations

import time

import numpy as np
import pytest

from services.common.messages import Goal
from services.planner.controller import Controller, ControllerConfig
from services.planner.mppi import MPPIConfig
from services.planner.settings import PlannerSettings
from services.planner.toys import PushModel
from tests.planner.helpers import SYNC, toy_cost
from tests.planner.test_controller import FakeWorld, FlakyDynamics

DRIFT = 0.01  # m per step, away from the goal


class DriftingWorld(FakeWorld):
    """The pile slides DRIFT m along +x after every command (and the tool with it, so it stays in
    reach of the planner's model): nothing the planner does brings it back."""

    def send(self, action):
        acks = super().send(action)
        s = self.snap
        self.snap = type(s)(**{**s.__dict__, "points": (s.points + np.float32([DRIFT, 0, 0])),
                               "ee_points": (s.ee_points + np.float32([DRIFT, 0, 0]))})
        return acks


def make(world, **config) -> Controller:
    mppi = MPPIConfig(horizon=3, num_samples=16, action_dim=3, noise_sigma=(0.01, 0.01, 1e-6),
                      action_low=(-0.015, -0.015, 0.0), action_high=(0.015, 0.015, 0.0), iterations=1)
    return Controller(ControllerConfig(scene="test", model="push", **{**SYNC, **config}), mppi, toy_cost(no_pass_materials=()),
                      FlakyDynamics(PushModel(radius=0.02)), world.snapshots, world)


def pose_goal(x: float, tolerance: float = 0.005) -> Goal:
    pose = np.eye(4)
    pose[0, 3] = x
    return Goal(object_ids=np.array([0], np.uint16), object_pose=pose[None], tolerance=tolerance, yaw_tolerance=3.0)


def run(ctl: Controller, steps: int) -> list[float]:
    errors = []
    for _ in range(steps):
        ctl.step()
        errors.append(ctl.error_m)
        if ctl.state != "planning":
            break
    return errors


def test_a_goal_whose_error_keeps_growing_fails_with_the_reason():
    world = DriftingWorld()
    ctl = make(world, give_up_growth=3.0, give_up_steps=10)
    ctl.set_goal(pose_goal(-0.04))  # 4 cm behind the pile, which slides 1 cm further away per step
    ctl.start()
    errors = run(ctl, 60)
    assert ctl.state == "failed", (ctl.reason, errors)
    assert ctl.reason.startswith("diverging: goal error") and "3 x its best 4.0 cm for 10 steps" in ctl.reason
    assert ctl.counters["gave_up_diverging"] == 1
    # the error first passed 3 x 4 cm at 13 cm; ten steps over it and it gives up
    over = [e for e in errors if e > 3 * errors[0]]
    assert len(over) == 10 and errors[0] == pytest.approx(0.04, abs=1e-3) and errors[-1] == pytest.approx(0.22, abs=2e-3)
    assert len(world.sent) == len(errors) - 1  # no command from the step that gave up


def test_give_up_steps_0_keeps_planning():
    world = DriftingWorld()
    ctl = make(world, give_up_steps=0)
    ctl.set_goal(pose_goal(-0.04))
    ctl.start()
    errors = run(ctl, 25)
    assert ctl.state == "planning" and len(errors) == 25 and errors[-1] > 5 * errors[0]


def test_a_new_goal_starts_the_count_afresh():
    world = DriftingWorld()
    ctl = make(world, give_up_growth=3.0, give_up_steps=10)
    ctl.set_goal(pose_goal(-0.04))
    ctl.start()
    run(ctl, 15)  # six steps over 3 x its best: not yet
    assert ctl.state == "planning"
    # 1.2 cm behind where the pile is now: the new goal's best is 1.2 cm, not the old goal's 4 cm
    ctl.set_goal(pose_goal(float(world.snap.points[:, 0].mean()) - 0.012))
    errors = run(ctl, 30)
    # over 3 x 1.2 cm from its fourth step (4.2 cm), ten steps in a row at the 13th
    assert ctl.state == "failed" and len(errors) == 13, (ctl.reason, errors)
    assert "its best 1.2 cm" in ctl.reason


def test_the_settings_and_the_config_refuse_bad_values():
    with pytest.raises(ValueError, match="give_up_growth"):
        ControllerConfig(give_up_growth=1.0)
    with pytest.raises(ValueError, match="give_up_steps"):
        ControllerConfig(give_up_steps=-1)
    assert PlannerSettings().loop.give_up_growth == 3.0 and PlannerSettings().loop.give_up_steps == 10
    with pytest.raises(ValueError):
        PlannerSettings(give_up_growth=0.5)


class Clock:
    """The controller's monotonic clock, advanced by hand: a slow model costs no real waiting."""

    def __init__(self) -> None:
        self.now = 1000.0

    def monotonic(self) -> float:
        return self.now

    def __getattr__(self, name):  # time.time and the rest: the real ones
        return getattr(time, name)


class SlowDynamics(FlakyDynamics):
    """The same model, each rollout taking ``delay`` s longer on ``clock``: a loaded machine."""

    def __init__(self, model, delay: float, clock: Clock) -> None:
        super().__init__(model)
        self.delay, self.clock = delay, clock

    def __call__(self, state, actions):
        self.clock.now += self.delay
        return super().__call__(state, actions)


def test_max_steps_fails_after_that_many_commands_with_the_reason():
    world = DriftingWorld()
    ctl = make(world, give_up_steps=0, max_steps=7)
    ctl.set_goal(pose_goal(-0.04))
    ctl.start()
    errors = run(ctl, 30)
    assert ctl.state == "failed" and ctl.reason.startswith("not reached after 7 commands (--max-steps 7")
    assert len(world.sent) == 7 and len(errors) == 8 and ctl.counters["gave_up_steps"] == 1
    # a new goal (or a restart) gets its own 7
    ctl.set_goal(pose_goal(float(world.snap.points[:, 0].mean()) - 0.04))
    ctl.start()
    run(ctl, 30)
    assert ctl.state == "failed" and len(world.sent) == 14


def test_max_steps_is_the_same_episode_on_a_slow_machine(monkeypatch):
    """The bound counts commands, not seconds: a model 50x slower per step sends the same commands
    (the world waits for the planner), where a wall-clock timeout would have cut it short."""
    from services.planner import controller, step

    runs = {}
    for label, delay in (("fast", 0.001), ("slow", 0.05)):
        clock = Clock()
        monkeypatch.setattr(controller, "time", clock)
        monkeypatch.setattr(step, "time", clock)  # the guards' clock (snapshot age, settling)
        world = DriftingWorld()
        mppi = MPPIConfig(horizon=3, num_samples=16, action_dim=3, noise_sigma=(0.01, 0.01, 1e-6),
                          action_low=(-0.015, -0.015, 0.0), action_high=(0.015, 0.015, 0.0), iterations=1, seed=3)
        ctl = Controller(ControllerConfig(scene="test", model="push", give_up_steps=0, max_steps=6, timeout=1e6, **SYNC),
                         mppi, toy_cost(no_pass_materials=()), SlowDynamics(PushModel(radius=0.02), delay, clock),
                         world.snapshots, world)
        ctl.set_goal(pose_goal(-0.04))
        ctl.start()
        run(ctl, 30)
        runs[label] = (ctl.state, np.stack(world.sent))
    assert runs["fast"][0] == runs["slow"][0] == "failed"
    np.testing.assert_allclose(runs["fast"][1], runs["slow"][1])


def test_max_steps_settings_refuse_bad_values():
    with pytest.raises(ValueError, match="max_steps"):
        ControllerConfig(max_steps=-1)
    with pytest.raises(ValueError):
        PlannerSettings(max_steps=-2)
    assert PlannerSettings().loop.max_steps == 0 and ControllerConfig().max_steps == 0

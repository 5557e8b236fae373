"""The control loop's timing rules against a world that moves on its own clock.

The world here is asynchronous as the real system is: a command is a step the arm executes over
the world's next period, and the camera's snapshots arrive a latency after they were taken. The
dynamics is a slow stand-in (it sleeps) for a world model on a loaded machine. The controller runs
its own ``run`` loop on a thread, as `pf planner` does.
"""

from __future__ import annotations

import threading
import time

import numpy as np
import torch

from services.common.messages import CommandAck, Goal, RobotCommand
from services.planner.controller import Controller, ControllerConfig
from services.planner.dynamics import LocalDynamics
from services.planner.mppi import MPPIConfig
from services.planner.toys import PushModel
from tests.planner.helpers import grid_snapshot, toy_cost

torch.set_num_threads(1)
PERIOD = 0.02  # the world's period and the controller's control period (s)
LATENCY = 0.03  # from a snapshot being taken to it arriving at the planner (s)
PUSHER = [(-0.06, y, 0.01) for y in np.linspace(-0.036, 0.036, 7)]
FAR_TOOL = (0.3, 0.3, 0.01)  # a second arm's tool, well away from the pile


class AsyncWorld:
    """Push model world: commands queue and are applied at the end of the next world period;
    snapshots are taken every period and delivered ``LATENCY`` later.

    ``applied_at[seq]``: how many commands the world had fully applied when snapshot ``seq`` was taken.
    """

    def __init__(self, arms: int = 1, refuse_arm: int | None = None) -> None:
        self.model = PushModel(radius=0.02)
        snap = grid_snapshot(5, ee=PUSHER + [FAR_TOOL] * (arms - 1))
        ee_arm = np.array([0] * len(PUSHER) + list(range(1, arms)), np.uint8)  # every arm has a tool
        self.snap = type(snap)(**{**snap.__dict__, "ee_arm": ee_arm})
        self.arms, self.refuse_arm = arms, refuse_arm
        self.lock = threading.Lock()
        self.pending: list[np.ndarray] = []
        self.applied = 0
        self.frame = 0
        self.applied_at: dict[int, int] = {}
        self.sent = 0
        self.stops = 0
        self.in_flight: list[tuple[float, object]] = []  # (arrival time, snapshot)
        self.latest: tuple[object, float] | None = None  # (snapshot, arrival time)
        self.done = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        while not self.done.wait(PERIOD):
            now = time.monotonic()
            with self.lock:
                for action in self.pending:  # the steps queued during this period are executed
                    s = self.snap
                    new = self.model.rollout(s.points[None], s.material, s.ee_points[None], s.ee_arm,
                                             action[None, None])[0, 0]
                    moved = s.ee_points + action.reshape(-1, 3)[s.ee_arm]  # each tool by its arm's step
                    self.snap = type(s)(**{**s.__dict__, "points": new.numpy(), "ee_points": moved.astype(np.float32)})
                    self.applied += 1
                self.pending.clear()
                self.frame += 1
                self.applied_at[self.frame] = self.applied
                shot = type(self.snap)(**{**self.snap.__dict__, "seq": self.frame})
                self.in_flight.append((now + LATENCY, shot))
                while self.in_flight and self.in_flight[0][0] <= now:
                    arrival, snap = self.in_flight.pop(0)
                    self.latest = (snap, arrival)

    # the controller's snapshot source and robot link
    def snapshots(self):
        with self.lock:
            if self.latest is None:
                return None, float("inf")
            snap, arrival = self.latest
            return snap, time.monotonic() - arrival

    def present(self):
        return True, ""

    def send(self, action: np.ndarray):
        acks = []
        with self.lock:
            self.sent += 1
            for arm in range(self.arms):
                if arm == self.refuse_arm:
                    acks.append(CommandAck(accepted=False, reason="unsafe"))
                else:
                    acks.append(CommandAck(accepted=True, applied=RobotCommand(kind="ee_delta",
                                                                               value=action[3 * arm:3 * arm + 3])))
            self.pending.append(np.asarray(action, np.float32))
        return acks

    def stop(self) -> None:
        with self.lock:
            self.stops += 1
            self.pending.clear()


class SlowRecordingDynamics(LocalDynamics):
    """The push model, ``delay`` seconds per rollout; records the snapshot behind every plan."""

    def __init__(self, delay: float) -> None:
        super().__init__(PushModel(radius=0.02))
        self.delay = delay

    def __call__(self, state, actions):
        time.sleep(self.delay)
        return super().__call__(state, actions)


def run_loop(world: AsyncWorld, config: ControllerConfig, delay: float, until, arms: int = 1,
             timeout: float = 20.0) -> tuple[Controller, list[int]]:
    """Run the controller's own loop until ``until(ctl, world)`` holds (at most ``timeout`` s);
    returns it and, per command sent, how many commands the world had applied when the snapshot
    behind that command was taken, minus the commands sent before it (0: planned on the world
    after every previous step)."""
    dynamics = SlowRecordingDynamics(delay)
    a = 3 * arms
    mppi = MPPIConfig(horizon=3, num_samples=16, action_dim=a, noise_sigma=0.01, action_low=-0.01,
                      action_high=0.01, iterations=1)
    ctl = Controller(config, mppi, toy_cost(no_pass_materials=()), dynamics, world.snapshots, world)
    behind: list[tuple[int, int]] = []
    last_read = [0]  # seq of the newest snapshot the controller read: the one its next command is planned on
    snapshots, send = ctl.snapshots, world.send

    def reading():
        snap, age = snapshots()
        if snap is not None:
            last_read[0] = snap.seq
        return snap, age

    def recording_send(action):
        behind.append((last_read[0], world.sent))
        return send(action)

    ctl.snapshots, ctl.robot.send = reading, recording_send
    goal = Goal(points=(world.snap.points + np.float32([0.05, 0, 0])).astype(np.float32), tolerance=1e-4)
    ctl.set_goal(goal)
    ctl.start()
    world.thread.start()
    stop = threading.Event()
    loop = threading.Thread(target=ctl.run, args=(stop,), daemon=True)
    loop.start()
    deadline = time.monotonic() + timeout
    while not until(ctl, world) and time.monotonic() < deadline:
        stop.wait(0.01)
    stop.set()
    loop.join(5)
    world.done.set()
    world.thread.join(5)
    return ctl, [world.applied_at[seq] - sent_before for seq, sent_before in behind]


def test_without_the_settle_rule_commands_are_planned_on_a_world_that_has_moved_on() -> None:
    # The failure the rule exists for, shown on the same world: planning (5 ms) is faster than
    # the step's period plus the latency, so the next command is planned on a snapshot taken
    # before the previous step was executed.
    world = AsyncWorld()
    config = ControllerConfig(scene="t", model="push", control_period=PERIOD, snapshot_max_age=1.0, settle_time=0.0)
    ctl, lag = run_loop(world, config, delay=0.005, until=lambda c, w: w.sent >= 10)
    assert len(lag) >= 5
    assert min(lag) < 0, lag  # some command was computed for a world missing the previous steps


def test_every_command_is_planned_on_the_world_after_the_previous_step_with_a_slow_model() -> None:
    world = AsyncWorld()
    settle = PERIOD + LATENCY + PERIOD  # one period to run the step, the latency, one period of frame spacing
    config = ControllerConfig(scene="t", model="push", control_period=PERIOD, snapshot_max_age=1.0,
                              settle_time=settle)
    for delay in (0.005, 0.08):  # a fast model, and one far slower than the control period
        world = AsyncWorld()
        ctl, lag = run_loop(world, config, delay=delay, until=lambda c, w: w.sent >= 4)
        assert len(lag) >= 3, (delay, ctl.status().counters)
        assert all(x == 0 for x in lag), (delay, lag)  # exactly the world after every previous step
        assert ctl.status().counters.get("unsettled_snapshot", 0) > 0


def test_a_plan_slower_than_the_snapshot_bound_sends_nothing() -> None:
    world = AsyncWorld()
    config = ControllerConfig(scene="t", model="push", control_period=PERIOD, snapshot_max_age=0.1, settle_time=0.06)
    ctl, lag = run_loop(world, config, delay=0.12,
                        until=lambda c, w: c.counters["stale_plan_dropped"] >= 3)
    counters = ctl.status().counters
    assert lag == [] and world.sent == 0, counters
    assert counters["stale_plan_dropped"] >= 2 and ctl.state == "holding"


def test_a_step_one_arm_refused_is_stopped_on_every_arm() -> None:
    world = AsyncWorld(arms=2, refuse_arm=1)
    config = ControllerConfig(scene="t", model="push", arms=("left", "right"), control_period=PERIOD,
                              snapshot_max_age=1.0, settle_time=PERIOD + LATENCY + PERIOD)
    ctl, lag = run_loop(world, config, delay=0.005, until=lambda c, w: w.sent >= 3, arms=2)
    counters = ctl.status().counters
    assert world.sent >= 1 and counters["partial_command_stopped"] == world.sent == world.stops, counters


def test_settle_time_must_leave_room_for_a_fresh_snapshot() -> None:
    import pytest

    with pytest.raises(ValueError, match="settle_time"):
        ControllerConfig(snapshot_max_age=0.2, settle_time=0.3)

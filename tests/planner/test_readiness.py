"""/readyz tells the truth: `pf planner`'s own wiring (``service.build``) on real Zenoh sessions.

The test's session is the rest of the system: it publishes particles and the arm's state, serves
the arm's command queryable, and stands in for the world model (info and rollout queryables whose
rollouts can answer, refuse as ``overloaded``, or never answer). Each condition is made to hold in
turn; /readyz must then answer 503 and name it, and 200 with no reasons once it is gone.
"""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
import torch
from fastapi.testclient import TestClient

from services.common import keys
from services.common.codec import WireError
from services.common.messages import (CommandAck, Goal, ModelCard, ParticleSnapshot, RobotCommand, RobotState,
                                      RolloutReply, RolloutRequest)
from services.planner.service import build
from services.planner.settings import PlannerSettings
from tests.conftest import wait_routed, wait_until
from tests.planner.helpers import grid_snapshot

torch.set_num_threads(1)
SCENE, ARM, MODEL = "ready", "arm0", "standin"
BOUND = 0.6  # snapshot_max_age of the planner under test (s)


class StandInWorld:
    """Particles and RobotState at 20 Hz, an arm that accepts every command, and a world model
    whose rollouts predict "nothing moves" (``mode="ok"``), answer ``overloaded``, or are held
    unanswered (``"silent"``)."""

    def __init__(self, bus) -> None:
        self.bus = bus
        self.snap = grid_snapshot(4, scene=SCENE)
        self.particles_on = self.state_on = True
        self.mode = "ok"
        self.commands = 0
        self.held: list = []  # silent rollouts, kept so that they stay unanswered
        self._seq = 0
        self._stop = threading.Event()
        bus.queryable(keys.robot_command(ARM), RobotCommand, self._command)
        bus.queryable(keys.worldmodel_info(MODEL), None, lambda _req, _key: ModelCard(
            name=MODEL, kind="stand-in", materials=[2], action_dim=3, max_batch=64, max_horizon=10,
            max_particles=100, device="cpu"))
        bus.queryable_deferred(keys.worldmodel_rollout(MODEL), RolloutRequest, self._rollout)
        self._particles = bus.publisher(keys.particles(SCENE), ParticleSnapshot)
        self._state = bus.publisher(keys.robot_state(ARM), RobotState)
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _command(self, cmd: RobotCommand, _key: str) -> CommandAck:
        self.commands += cmd.kind == "ee_delta"
        return CommandAck(accepted=True, applied=cmd)

    def _rollout(self, pending) -> None:
        if self.mode == "overloaded":
            raise WireError("overloaded", "stand-in: queue full")
        if self.mode == "silent":
            self.held.append(pending)
            return
        req = pending.request
        b, h, _ = req.actions.shape
        points = np.asarray(req.state.points, np.float32)
        pending.reply(RolloutReply(model=MODEL, states=np.broadcast_to(points, (b, h, *points.shape)).copy(),
                                   compute_s=0.0))

    def _run(self) -> None:
        while not self._stop.wait(0.05):
            self._seq += 1
            if self.particles_on:
                self._particles.put(ParticleSnapshot(**{**self.snap.__dict__, "seq": self._seq, "stamp": time.time()}))
            if self.state_on:
                self._state.put(RobotState(arm=ARM, joints=np.zeros(6, np.float32),
                                           ee_pose=np.array([0, 0, 0, 1, 0, 0, 0], np.float32)))

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2.0)


@pytest.fixture
def planner(bus_pair):
    planner_bus, world_bus = bus_pair
    world = StandInWorld(world_bus)
    settings = PlannerSettings(scene=SCENE, model=MODEL, arm=[ARM], http_port=0, snapshot_max_age=BOUND,
                               settle_time=0.0, rollout_timeout=0.4, command_timeout=0.4, samples=8, horizon=2,
                               iterations=1, contact_gate=0.0, reapproach=False)
    controller, app = build(settings, planner_bus)
    for key, query in ((keys.worldmodel_rollout(MODEL), True), (keys.robot_command(ARM), True),
                       (keys.particles(SCENE), False), (keys.robot_state(ARM), False)):
        assert wait_routed(planner_bus if query else world_bus, key, query=query)
    try:
        yield controller, TestClient(app, base_url="http://127.0.0.1"), world
    finally:
        world.close()


def codes(client: TestClient) -> list[str]:
    r = client.get("/readyz")
    body = r.json()
    assert (r.status_code == 200) == body["ready"] == (body["reasons"] == []), (r.status_code, body)
    assert all(set(reason) == {"code", "detail"} and reason["detail"] for reason in body["reasons"]), body
    return [reason["code"] for reason in body["reasons"]]


def becomes(client: TestClient, expected: list[str], timeout: float = 5.0) -> None:
    assert wait_until(lambda: codes(client) == expected, timeout), (expected, client.get("/readyz").json())


def test_readyz_names_each_reason_while_it_holds_and_is_200_without_any(planner) -> None:
    controller, client, world = planner
    becomes(client, [])
    assert client.get("/readyz").json() == {"ready": True, "reasons": []}

    world.particles_on = False  # perception gone
    becomes(client, ["snapshot_stale"])
    assert f"(bound {BOUND:g} s)" in client.get("/readyz").json()["reasons"][0]["detail"]
    world.particles_on = True
    becomes(client, [])

    world.snap = ParticleSnapshot(**{**world.snap.__dict__, "ee_points": np.zeros((0, 3), np.float32),
                                     "ee_arm": np.zeros(0, np.uint8)})  # perception has no pose for the arm
    becomes(client, ["snapshot_no_tool"])
    world.snap = grid_snapshot(4, scene=SCENE)
    becomes(client, [])

    world.state_on = False  # the bridge gone
    becomes(client, ["robot_state_stale"])
    world.state_on = True
    becomes(client, [])

    # The world model refuses rollouts as overloaded while its info query still answers.
    controller.set_goal(Goal(points=(world.snap.points + np.float32([0.03, 0, 0])).astype(np.float32),
                             tolerance=1e-4))
    controller.start()
    world.mode = "overloaded"
    controller.step()
    assert controller.state == "holding" and world.commands == 0
    assert codes(client) == ["model_overloaded"]
    world.mode = "ok"
    assert wait_until(lambda: (controller.step(), world.commands)[1] > 0, 5.0), controller.status()
    assert codes(client) == []  # a plan came back in time: the fault is over

    world.mode = "silent"  # jammed: no reply within the rollout timeout
    n = world.commands
    assert wait_until(lambda: (controller.step(), controller.state)[1] == "holding", 5.0), controller.status()
    assert world.commands == n and "no_reply" in controller.reason
    assert codes(client) == ["model_timeout"]
    world.mode = "ok"
    assert wait_until(lambda: (controller.step(), world.commands)[1] > n, 5.0), controller.status()
    becomes(client, [])
    assert client.get("/healthz").status_code == 200  # alive all along


def test_readyz_says_the_world_model_is_gone(bus_pair) -> None:
    planner_bus, _ = bus_pair  # nothing serves particles, the arm or the model
    settings = PlannerSettings(scene=SCENE, model="nobody", arm=[ARM], http_port=0, snapshot_max_age=BOUND,
                               settle_time=0.0, rollout_timeout=0.3)
    _, app = build(settings, planner_bus)
    client = TestClient(app, base_url="http://127.0.0.1")
    assert codes(client) == ["model_unreachable", "robot_state_missing", "no_snapshot"]
    assert client.get("/readyz").status_code == 503

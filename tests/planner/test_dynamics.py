"""The two dynamics callables agree, and a missing or refusing model surfaces as the right error;
each is a ``Dynamics``, and the contact gate passes the protocol through."""

from __future__ import annotations

import pytest
import torch

from services.planner.costs import RemoteCosts
from services.planner.dynamics import (ContactGate, Dynamics, LocalDynamics, ModelUnavailable, ZenohDynamics,
                                       snapshot_of)
from services.planner.state import PlanState
from services.worldmodel.batcher import BatcherConfig
from services.worldmodel.service import Limits, ModelServer, RolloutService
from tests.planner.helpers import grid_snapshot, tiny_particleformer, toy_cost, wait_served

torch.set_num_threads(1)


def test_zenoh_and_local_dynamics_agree(bus_pair) -> None:
    server_bus, client = bus_pair
    model = tiny_particleformer()
    service = RolloutService(server_bus, {"tiny": ModelServer("tiny", model, Limits(64, 10, 500), BatcherConfig())})
    wait_served(client, "tiny")
    try:
        state = PlanState.from_snapshot(grid_snapshot(4))
        actions = torch.randn(6, 3, 3, generator=torch.Generator().manual_seed(0)) * 0.01
        local = LocalDynamics(model)(state, actions)
        remote = ZenohDynamics(client, "tiny", "trajectory", timeout=10.0)
        assert remote.ping()
        torch.testing.assert_close(remote(state, actions), local, atol=1e-5, rtol=1e-5)
        assert 0.0 < remote.last_compute_s < 10.0  # the service's own time, as its reply says
        final = ZenohDynamics(client, "tiny", "final", timeout=10.0)(state, actions)
        assert final.shape == (6, 1, 16, 3)
        torch.testing.assert_close(final[:, 0], local[:, -1], atol=1e-5, rtol=1e-5)
        # A state built without a snapshot is sent as one.
        bare = PlanState(state.points, state.material, state.object_id, state.ee_points, state.ee_arm)
        assert snapshot_of(bare).objects[0].material == 2
        torch.testing.assert_close(remote(bare, actions), local, atol=1e-5, rtol=1e-5)
        with pytest.raises(ValueError, match="refused"):
            remote(PlanState.from_snapshot(grid_snapshot(4, material=4)), actions)
    finally:
        service.close()


def test_the_service_computes_the_same_task_cost_as_the_planner(bus_pair) -> None:
    from services.planner.costs import PlanningCost, RemoteCosts

    server_bus, client = bus_pair
    model = tiny_particleformer()
    service = RolloutService(server_bus, {"tiny": ModelServer("tiny", model, Limits(64, 10, 500), BatcherConfig())})
    wait_served(client, "tiny")
    try:
        state = PlanState.from_snapshot(grid_snapshot(4, material=1))
        actions = torch.randn(8, 3, 3, generator=torch.Generator().manual_seed(1)) * 0.02
        cost = PlanningCost(toy_cost(), goal_points=state.points + torch.tensor([0.03, 0.01, 0.0]), reference=state)
        remote = ZenohDynamics(client, "tiny", "cost", timeout=10.0)
        assert remote(state, actions).shape == (8, 1, 16, 3)  # no task given yet: final states
        remote.set_remote_task(cost.remote_task())
        costs = remote(state, actions)
        assert isinstance(costs, RemoteCosts) and costs.task.shape == (8,)
        final = LocalDynamics(model)(state, actions)[:, -1:]  # (B, 1, N, 3)
        torch.testing.assert_close(cost(state, actions, costs), cost(state, actions, final), atol=1e-4, rtol=1e-4)
        assert remote(state, actions[:1]).shape == (1, 1, 16, 3)  # the plan's own evaluation: a cloud
        pose = PlanningCost(toy_cost(), goal_pose=(0, torch.eye(4)))
        assert pose.remote_task() is None
    finally:
        service.close()


def test_a_missing_model_is_unavailable(bus_pair) -> None:
    _, client = bus_pair
    remote = ZenohDynamics(client, "nobody", timeout=0.3)
    assert not remote.ping()
    with pytest.raises(ModelUnavailable) as exc:
        remote(PlanState.from_snapshot(grid_snapshot(3)), torch.zeros(2, 2, 3))
    assert exc.value.code == "no_reply"


def test_the_service_wires_an_in_process_model_from_a_checkpoint(bus_pair, tmp_path) -> None:
    from fastapi.testclient import TestClient

    from services.common import keys
    from services.common.messages import Stats
    from services.planner.service import PlannerService
    from services.planner.settings import PlannerSettings
    from tests.planner.helpers import save_tiny_checkpoint

    server_bus, client = bus_pair
    ckpt = save_tiny_checkpoint(tmp_path / "tiny.pt")
    settings = PlannerSettings(scene="wire", model="tiny", dynamics="local", checkpoint=str(ckpt), http_port=0)
    service = PlannerService(settings, server_bus)
    controller, app = service.controller, service.app
    gate = controller.dynamics  # the contact gate is on by default
    assert isinstance(gate, ContactGate) and gate.radius == settings.contact_gate
    assert isinstance(gate.dynamics, LocalDynamics) and gate.name == "pf-tiny"
    http = TestClient(app, base_url="http://127.0.0.1")
    ready = http.get("/readyz").json()  # the model is in process; no particles, no arm yet
    assert [r["code"] for r in ready["reasons"]] == ["robot_state_missing", "no_snapshot"], ready
    from services.common.bus import BusError
    from tests.conftest import wait_until

    def idle() -> bool:  # the stats queryable's declaration reaches the client asynchronously
        try:
            stats = client.query(keys.service_stats("planner", server_bus.instance), None, Stats, timeout=1.0)
        except BusError:
            return False
        return stats.info["state"] == "idle"

    assert wait_until(idle, 10.0)


class Drifting(Dynamics):
    """A 'model' that moves every particle by +1 cm per step whatever the tool does."""

    name = "drift"

    def __init__(self) -> None:
        self.rolled: list[int] = []  # the batch size of each call

    def __call__(self, state, actions):
        b, h, _ = actions.shape
        self.rolled.append(b)
        steps = torch.arange(1, h + 1, dtype=torch.float32)[None, :, None, None] * torch.tensor([0.01, 0.0, 0.0])
        return state.points.expand(b, h, -1, -1) + steps


def test_contact_gate_keeps_objects_still_where_no_tool_path_comes_near() -> None:
    state = PlanState.from_snapshot(grid_snapshot(5, ee=((-0.06, 0.0, 0.01),)))  # patch spans +-0.024 m
    gate = ContactGate(Drifting(), radius=0.015)
    actions = torch.zeros(3, 4, 3)
    actions[0, :, 0] = 0.01  # towards the patch: within reach at the 3rd step
    actions[1, :, 1] = 0.01  # sideways, away from the patch's edge
    actions[2, :, 0] = -0.01  # away from it
    out = gate(state, actions)
    assert gate.reachable(state, actions).tolist() == [True, False, False] and gate.gated == 2
    torch.testing.assert_close(out[0], Drifting()(state, actions)[0])
    torch.testing.assert_close(out[1:], state.points.expand(2, 4, -1, -1))
    assert gate.ping() and gate.name == "drift"  # the rest of the dynamics' API passes through
    assert gate.dynamics.rolled == [1]  # the gate decides first: only the reachable sample was rolled out
    gate(state, actions[1:])
    assert gate.dynamics.rolled == [1] and gate.gated == 4  # none reachable: the model is not called at all
    costs = RemoteCosts(torch.ones(3))

    class CostsOnly(Dynamics):
        name, remote_costs = "costs", True

        def __call__(self, s, a):
            return costs

    gate.dynamics = CostsOnly()
    assert gate(state, actions) is costs
    with pytest.raises(ValueError, match="radius"):
        ContactGate(Drifting(), radius=0.0)


class TaskRecorder(LocalDynamics):
    """The push model, claiming to compute task costs remotely: records the tasks it is given."""

    def __init__(self, remote_costs: bool) -> None:
        from services.planner.toys import PushModel

        super().__init__(PushModel(radius=0.02))
        self.remote_costs = remote_costs
        self.tasks: list = []

    def set_remote_task(self, task) -> None:
        self.tasks.append(task)


def test_every_dynamics_is_a_dynamics_and_the_gate_passes_the_protocol_through(bus_pair) -> None:
    _, client = bus_pair
    local = LocalDynamics(tiny_particleformer())
    assert local.ping() and not local.remote_costs and local.name == "pf-tiny"
    for return_, remote in (("trajectory", False), ("final", False), ("cost", True)):
        assert ZenohDynamics(client, "tiny", return_).remote_costs is remote
    for dynamics in (local, ZenohDynamics(client, "tiny"), ContactGate(local, 0.01), Drifting()):
        assert isinstance(dynamics, Dynamics)

    class Duck:  # no remote_costs, no set_remote_task: not a Dynamics
        name = "duck"

        def __call__(self, state, actions):
            return state.points

        def ping(self) -> bool:
            return True

    assert not isinstance(Duck(), Dynamics)
    inner = TaskRecorder(remote_costs=True)
    gate = ContactGate(inner, 0.01)
    assert gate.remote_costs and gate.name == inner.name and gate.ping()
    gate.set_remote_task(None)
    assert inner.tasks == [None]


@pytest.mark.parametrize("remote_costs", [True, False])
def test_the_controller_gives_the_task_only_to_a_dynamics_that_computes_costs(remote_costs) -> None:
    from services.planner.controller import Controller, ControllerConfig
    from services.planner.mppi import MPPIConfig
    from tests.planner.test_controller import FakeWorld, shifted_goal

    world = FakeWorld()
    recorder = TaskRecorder(remote_costs)
    mppi = MPPIConfig(horizon=3, num_samples=16, action_dim=3, noise_sigma=0.01, action_low=-0.01, action_high=0.01,
                      iterations=1)
    ctl = Controller(ControllerConfig(scene="test", model="push", settle_time=0.0, snapshot_max_age=0.5), mppi, toy_cost(no_pass_materials=()),
                     ContactGate(recorder, radius=0.015), world.snapshots, world)
    ctl.set_goal(shifted_goal(world, 0.03, tolerance=0.001))
    ctl.start()
    ctl.step()
    ctl.step()
    assert ctl.iteration == 2
    if not remote_costs:
        assert recorder.tasks == []
        return
    (goal, weights), = recorder.tasks  # once per goal, when its cost is built
    assert goal.shape == (25, 3) and set(weights) == {"chamfer", "hausdorff"}

"""World-model replicas behind one model key: routing, addressing, failover and spreading.

Topology as `pf up` has it: a Zenoh router on loopback and every session a client of it
(explicit endpoints, scouting off). The first tests serve two in-process replicas (each a
``RolloutService`` on its own session); the last runs two `pf worldmodel` processes and plans
with MPPI through ``ZenohDynamics`` while one of them is SIGKILLed in the middle of a query.
"""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import threading
import time
from collections import Counter

import numpy as np
import pytest
import torch

from services.common import keys
from services.common.bus import Bus, NoReply
from services.common.messages import ModelCard, RolloutReply, RolloutRequest, Stats
from services.common.settings import ServiceSettings
from services.planner.costs import CostConfig, PlanningCost
from services.planner.dynamics import ZenohDynamics
from services.planner.mppi import MPPI, MPPIConfig
from services.planner.state import PlanState
from services.worldmodel.batcher import BatcherConfig
from services.worldmodel.service import Limits, ModelServer, RolloutService
from tests.conftest import spawn, wait_until
from tests.planner.helpers import grid_snapshot, save_tiny_checkpoint, tiny_particleformer

torch.set_num_threads(1)
MODEL = "tiny"
ROLLOUT, INFO = keys.worldmodel_rollout(MODEL), keys.worldmodel_info(MODEL)


def client_settings(endpoint: str) -> ServiceSettings:
    return ServiceSettings(mode="client", connect=[endpoint], multicast_scouting=False)


@contextlib.contextmanager
def router(endpoint: str):
    with Bus.open(ServiceSettings(mode="router", listen=[endpoint], multicast_scouting=False), "router"):
        yield


def request(b: int = 4, seed: int = 0) -> RolloutRequest:
    u = (np.random.default_rng(seed).standard_normal((b, 3, 3)) * 0.01).astype(np.float32)
    return RolloutRequest(state=grid_snapshot(4), actions=u, return_="final")


def served(service: RolloutService) -> int:
    return service.counters().get(f"{MODEL}.requests", 0)


@pytest.fixture
def two_in_process(endpoint):
    """(client bus, {zid: RolloutService}) with two replicas of one model behind a router."""
    model = tiny_particleformer()
    with router(endpoint), Bus.open(client_settings(endpoint), "worldmodel", "rep-a") as bus_a, \
            Bus.open(client_settings(endpoint), "worldmodel", "rep-b") as bus_b, \
            Bus.open(client_settings(endpoint), "test", "client") as client:
        services = {}
        for bus in (bus_a, bus_b):
            server = ModelServer(MODEL, model, Limits(64, 10, 500), BatcherConfig(max_batch=64, max_wait_s=0.002))
            services[bus.zid] = RolloutService(bus, {MODEL: server}, stats_period=0)
        try:
            assert wait_until(lambda: len(client.repliers(INFO)) == 2, 10.0), client.repliers(INFO)
            yield client, services
        finally:
            for service in services.values():
                service.close()


def test_a_plain_query_is_answered_by_exactly_one_replica(two_in_process) -> None:
    client, services = two_in_process
    assert sorted(services) == client.repliers(INFO)
    repliers = []
    for i in range(8):
        pending = client.ask(ROLLOUT, request(seed=i), RolloutReply, timeout=10.0)
        assert pending.result().states.shape == (4, 16, 3)
        repliers.append(pending.replier)
    # each query computed once (not once per replica, as without `complete`), by the replica that sent the reply
    assert sum(served(s) for s in services.values()) == 8
    assert {z: served(s) for z, s in services.items() if served(s)} == dict(Counter(repliers))
    # and the info key too: one card per plain query
    assert client.query(INFO, None, ModelCard, timeout=5.0).name == MODEL


def test_a_query_naming_a_replica_is_answered_by_that_one_only(two_in_process) -> None:
    client, services = two_in_process
    for zid, service in services.items():
        before = {z: served(s) for z, s in services.items()}
        for i in range(3):
            pending = client.ask(ROLLOUT, request(seed=i), RolloutReply, timeout=10.0, replica=zid)
            pending.result()
            assert pending.replier == zid
        after = {z: served(s) for z, s in services.items()}
        assert {z: after[z] - before[z] for z in services} == {z: 3 if z == zid else 0 for z in services}
    t0 = time.monotonic()
    with pytest.raises(NoReply):  # nobody of that name: every replica drops it at once
        client.query(ROLLOUT, request(), RolloutReply, timeout=5.0, replica="0" * 32)
    assert time.monotonic() - t0 < 4.0


def test_a_batch_is_spread_over_the_replicas_and_matches_one_query(two_in_process) -> None:
    client, services = two_in_process
    state = PlanState.from_snapshot(grid_snapshot(4))
    u = torch.from_numpy(request(b=9).actions)
    whole = ZenohDynamics(client, MODEL, "trajectory", timeout=10.0)(state, u)
    spread = ZenohDynamics(client, MODEL, "trajectory", timeout=10.0, chunks=2)
    before = {z: served(s) for z, s in services.items()}
    out = spread(state, u)
    assert out.shape == whole.shape == (9, 3, 16, 3)
    torch.testing.assert_close(out, whole, atol=1e-5, rtol=0)  # the parts come back in order
    assert all(served(s) - before[z] == 1 for z, s in services.items())  # one part each
    counts = spread.counters()
    assert counts["rollout_spread"] == 1 and counts["replicas_known"] == 2
    assert sorted(k for k in counts if k.startswith("served.")) == sorted(f"served.{z[:8]}" for z in services)


def test_a_retry_goes_to_another_replica_when_one_refuses(two_in_process) -> None:
    client, services = two_in_process
    dynamics = ZenohDynamics(client, MODEL, "final", timeout=10.0, chunks=2)
    state = PlanState.from_snapshot(grid_snapshot(4))
    u = torch.from_numpy(request(b=6).actions)
    closing = next(iter(services))
    services[closing].servers[MODEL].batcher.close()  # answers not_ready from now on
    out = dynamics(state, u)
    assert out.shape == (6, 1, 16, 3)
    assert client.faults["rollout_retry"] == 1
    assert dynamics.replicas.served[closing] == 0
    assert closing not in dynamics.replicas.healthy()  # sits out its cooldown: the next call asks one replica
    dynamics(state, u)
    assert client.faults["rollout_retry"] == 1


# --- two `pf worldmodel` processes, one SIGKILLed mid-query -----------------------------------


def plan_loop(dynamics: ZenohDynamics, stop: threading.Event, log: list, errors: list) -> None:
    """MPPI planning steps back to back: (start, end, replicas that served it) of each."""
    state = PlanState.from_snapshot(grid_snapshot(4))
    cost = PlanningCost(CostConfig(no_pass_materials=()), goal_points=state.points + torch.tensor([0.03, 0, 0]),
                        reference=state)
    config = MPPIConfig(horizon=3, num_samples=16, action_dim=3, iterations=1, noise_sigma=(0.01, 0.01, 1e-6),
                        action_low=(-0.02, -0.02, 0.0), action_high=(0.02, 0.02, 0.0))
    mppi = MPPI(dynamics, cost, config)
    while not stop.is_set():
        before, started = Counter(dynamics.replicas.served), time.monotonic()
        try:
            result = mppi.command(state)
            assert torch.isfinite(result.actions).all()
        except Exception as exc:  # a failed plan: what the test asserts never happens
            errors.append(repr(exc))
            continue
        log.append((started, time.monotonic(), Counter(dynamics.replicas.served) - before))


def stats_of(bus: Bus, instance: str) -> Stats:
    return bus.query(keys.service_stats("worldmodel", instance), None, Stats, timeout=5.0)


@pytest.mark.timeout(180)
@pytest.mark.parametrize("chunks", [1, 2])
def test_a_replica_killed_mid_query_costs_no_plan(tmp_path, endpoint, chunks) -> None:
    ckpt = save_tiny_checkpoint(tmp_path / "tiny.pt")
    env = {"OMP_NUM_THREADS": "1", "PF_LOG_LEVEL": "WARNING"}
    with router(endpoint), Bus.open(client_settings(endpoint), "test", "planner") as bus:
        procs = {name: spawn("worldmodel", "--model", f"{MODEL}={ckpt}", "--mode", "client", "--connect", endpoint,
                             "--instance", name, "--torch-threads", "1", "--stats-period", "0", env=env)
                 for name in ("wm-a", "wm-b")}
        stop = threading.Event()
        thread = None
        try:
            assert wait_until(lambda: len(bus.repliers(INFO)) == 2, 90.0), \
                {n: p.poll() for n, p in procs.items()}
            zid = {name: stats_of(bus, name).info["zid"] for name in procs}
            dynamics = ZenohDynamics(bus, MODEL, "trajectory", timeout=20.0, chunks=chunks)
            log: list = []
            errors: list = []
            thread = threading.Thread(target=plan_loop, args=(dynamics, stop, log, errors), daemon=True)
            thread.start()
            # with chunks=2, wait until the planner has found both replicas (a plan served by both): before
            # that it spreads over the one it knows, and the victim may drop out of the next plan unasked
            assert wait_until(lambda: len(log) >= 3 and (chunks == 1 or len(log[-1][2]) == 2), 60.0), errors
            # the victim: a replica that served the latest plan, the one Zenoh routes plain queries to now
            # (it may have routed earlier ones elsewhere); with chunks=2 both serve every plan
            victim = next(n for n in procs if log[-1][2][zid[n]] > 0)
            survivor = next(n for n in procs if n != victim)
            # freeze it, so the next query to it stays in flight, then kill it in the middle of that query
            os.kill(procs[victim].pid, signal.SIGSTOP)
            frozen_at = len(log)
            time.sleep(1.0)
            assert len(log) <= frozen_at + 1, "planning went on: no query was waiting on the frozen replica"
            procs[victim].send_signal(signal.SIGKILL)
            killed_at = time.monotonic()
            survivor_before = stats_of(bus, survivor).counters[f"{MODEL}.requests"]
            assert wait_until(lambda: sum(start > killed_at for start, _, _ in log) >= 5, 60.0), errors
            stop.set()
            thread.join(30.0)
            assert errors == []  # no failed plan
            # the query the replica died in was sent again (else: which replicas served each plan)
            assert bus.faults["rollout_retry"] >= 1, \
                (victim, zid, frozen_at, [sorted(z[:8] for z in served) for _, _, served in log])
            after = [served for start, _, served in log if start > killed_at]
            assert all(set(s) == {zid[survivor]} for s in after), after  # the survivor served every plan since
            assert max(end - start for start, end, _ in log) < dynamics.timeout  # the killed query within budget
            assert stats_of(bus, survivor).counters[f"{MODEL}.requests"] - survivor_before >= 5
            assert bus.repliers(INFO) == [zid[survivor]]
        finally:
            stop.set()
            if thread is not None:
                thread.join(30.0)
            for proc in procs.values():
                if proc.poll() is None:
                    proc.send_signal(signal.SIGCONT)
                    proc.terminate()
                with contextlib.suppress(subprocess.TimeoutExpired):
                    proc.wait(10.0)
                if proc.poll() is None:
                    proc.kill()
                    proc.wait(5.0)

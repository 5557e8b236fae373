"""The bus over real Zenoh sessions on tcp/127.0.0.1 (scouting off, free ports)."""

from __future__ import annotations

import queue
import signal
import subprocess
import threading
import time

import numpy as np
import pytest

from services.common import keys, samples
from services.common import messages as m
from services.common.bus import Bus, NoReply, RemoteError
from services.common.buscheck import CHECK_ROOT, same
from services.common.codec import WireError
from tests.conftest import peer_settings, spawn, wait_routed, wait_until
from tests.common.test_messages import MALFORMED


def test_pub_sub_and_query_in_process(bus_pair):
    server, client = bus_pair
    got = queue.Queue()
    server.subscribe(keys.PARTICLES_ALL, m.ParticleSnapshot, lambda msg, k: got.put((k, msg)))
    server.queryable(keys.sim_control("s"), m.SimControl,
                     lambda req, k: m.SimStatus(scene="s", task=req.task or "box", frame=7, sim_time=0.7,
                                                paused=False, real_time_factor=1.0))
    assert wait_routed(client, keys.particles("lab")) and wait_routed(client, keys.sim_control("s"), query=True)
    snap = samples.snapshot(scene="lab")
    client.publisher(keys.particles("lab"), m.ParticleSnapshot).put(snap)
    key, back = got.get(timeout=2)
    assert key == "pf/particles/lab" and same(snap, back)
    status = client.query(keys.sim_control("s"), m.SimControl(command="load", task="rope"), m.SimStatus)
    assert status.task == "rope" and status.frame == 7


def test_no_replier_and_error_reply_are_distinct(bus_pair):
    server, client = bus_pair

    def refuse(req, k):
        raise WireError("unsafe", "outside the fence")

    server.queryable(keys.robot_command("left"), m.RobotCommand, refuse)
    assert wait_routed(client, keys.robot_command("left"), query=True)
    cmd = m.RobotCommand(kind="ee_delta", value=np.array([5.0, 0, 0]))
    with pytest.raises(RemoteError) as err:
        client.query(keys.robot_command("left"), cmd, m.CommandAck)
    assert err.value.code == "unsafe" and "fence" in err.value.message
    t0 = time.monotonic()
    with pytest.raises(NoReply):
        client.query(keys.robot_command("nobody"), cmd, m.CommandAck, timeout=0.3)
    assert time.monotonic() - t0 < 2.0


def test_handler_exceptions_are_counted_and_service_keeps_serving(bus_pair):
    server, client = bus_pair
    calls = []

    def flaky(req, k):
        calls.append(req.seq)
        if req.seq % 2:
            raise RuntimeError("boom")
        return m.CommandAck(accepted=True, applied=req)

    server.queryable(keys.robot_command("a"), m.RobotCommand, flaky)
    seen = queue.Queue()

    def sub_handler(msg, k):
        if msg.seq == 1:
            raise KeyError("bad handler")
        seen.put(msg.seq)

    server.subscribe(keys.planner_plan("s"), m.Plan, sub_handler)
    assert wait_routed(client, keys.planner_plan("s")) and wait_routed(client, keys.robot_command("a"), query=True)
    for seq in range(6):
        cmd = m.RobotCommand(kind="stop", value=np.zeros(0), seq=seq)
        if seq % 2:
            with pytest.raises(RemoteError) as err:
                client.query(keys.robot_command("a"), cmd, m.CommandAck)
            assert err.value.code == "internal"
        else:
            assert client.query(keys.robot_command("a"), cmd, m.CommandAck).accepted
    plan = samples.all_messages()[7]
    for seq in (1, 2):
        plan.seq = seq
        client.put(keys.planner_plan("s"), plan)
    assert seen.get(timeout=2) == 2
    assert server.counters["handler_error:RuntimeError"] == 3
    assert server.counters["handler_error:KeyError"] == 1


def test_bad_samples_are_counted_not_delivered(bus_pair):
    server, client = bus_pair
    got = queue.Queue()
    server.subscribe(keys.particles("x"), m.ParticleSnapshot, lambda msg, k: got.put(msg))
    assert wait_routed(client, keys.particles("x"))
    for kind in ("garbage", "nan", "mismatched_rows"):
        client.put_raw(keys.particles("x"), MALFORMED[kind])
    client.put(keys.particles("x"), samples.snapshot(scene="x"))
    assert got.get(timeout=2).scene == "x"
    assert got.empty()
    assert server.counters["bad_message:ParticleSnapshot"] == 3


def test_deferred_queryable_replies_from_a_worker_thread(bus_pair):
    server, client = bus_pair
    work: queue.Queue = queue.Queue(maxsize=2)

    def enqueue(pending):
        try:
            work.put_nowait(pending)
        except queue.Full:
            raise WireError("overloaded", "queue full") from None

    def worker():
        while True:
            pending = work.get()
            if pending is None:
                return
            req = pending.request
            if req.actions.shape[0] > 4:
                pending.reply_error("bad_request", "batch too large")
            else:
                pending.reply(m.RolloutReply(model="toy", costs=req.actions.sum(axis=(1, 2)), compute_s=0.0))

    t = threading.Thread(target=worker, daemon=True)
    t.start()
    server.queryable_deferred(keys.worldmodel_rollout("toy"), m.RolloutRequest, enqueue)
    assert wait_routed(client, keys.worldmodel_rollout("toy"), query=True)
    snap = samples.snapshot(n=20)
    req = m.RolloutRequest(state=snap, actions=np.ones((3, 2, 3), np.float32))
    reply = client.query(keys.worldmodel_rollout("toy"), req, m.RolloutReply)
    np.testing.assert_allclose(reply.costs, [6, 6, 6])
    big = m.RolloutRequest(state=snap, actions=np.ones((9, 2, 3), np.float32))
    with pytest.raises(RemoteError, match="batch too large"):
        client.query(keys.worldmodel_rollout("toy"), big, m.RolloutReply)
    work.put(None)


def test_latest_keeps_the_newest(bus_pair):
    server, client = bus_pair
    latest = server.subscribe_latest(keys.robot_state("a"), m.RobotState)
    assert latest.get() is None and latest.age() == float("inf")
    assert wait_routed(client, keys.robot_state("a"))
    for i in range(5):
        client.put(keys.robot_state("a"), m.RobotState(joints=np.full(6, i, np.float32), ee_pose=np.zeros(7, np.float32)))
    assert wait_until(lambda: latest.received == 5, 2.0)
    assert latest.get().joints[0] == 4 and latest.age() < 2.0


def test_a_publisher_knows_when_a_subscriber_matches_it(bus_pair):
    server, client = bus_pair
    pub = client.publisher(keys.particles("m"), m.ParticleSnapshot)
    time.sleep(0.2)
    assert not pub.matched
    sub = server.subscribe(keys.particles("m"), m.ParticleSnapshot, lambda msg, k: None)
    assert wait_until(lambda: pub.matched, 5.0)
    sub.undeclare()
    assert wait_until(lambda: not pub.matched, 5.0)


def test_liveliness_token_lists_the_service(bus_pair):
    server, client = bus_pair
    assert "pf/alive/test/server" in client.alive()


@pytest.fixture
def echo_process(endpoint):
    proc = spawn("bus", "echo", "--listen", endpoint, "--instance", "echo1")
    try:
        with Bus.open(peer_settings(connect=endpoint), "test", "client") as client:
            assert wait_until(lambda: "pf/alive/buscheck/echo1" in client.alive(), 10.0), "echo did not start"
            yield proc, client
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.wait(5)


def test_pub_sub_and_query_across_processes(echo_process):
    proc, client = echo_process
    snap = samples.snapshot(n=300, scene="lab")
    back = queue.Queue()
    client.subscribe(f"{CHECK_ROOT}/ParticleSnapshot/back", m.ParticleSnapshot, lambda msg, k: back.put(msg))
    assert wait_routed(client, f"{CHECK_ROOT}/ParticleSnapshot")
    client.put(f"{CHECK_ROOT}/ParticleSnapshot", snap)
    assert same(snap, back.get(timeout=3))
    echo = client.query(f"{CHECK_ROOT}/ParticleSnapshot/echo", snap, m.ParticleSnapshot)
    assert same(snap, echo)


def test_malformed_queries_get_error_replies_while_good_ones_are_served(echo_process):
    proc, client = echo_process
    key = f"{CHECK_ROOT}/ParticleSnapshot/echo"
    cases = dict(MALFORMED)
    cases["oversized"] = b"\x00" * (m.ParticleSnapshot.MAX_BYTES + 1)
    cases["empty"] = b""
    good = samples.snapshot(n=50)
    for kind, payload in cases.items():
        replies = list(client.session.get(key, payload=payload, timeout=3.0))
        assert len(replies) == 1, kind
        assert replies[0].err is not None, kind
        err = m.ErrorReply.decode(replies[0].err.payload.to_bytes())
        assert err.code == "bad_request", (kind, err)
        assert same(good, client.query(key, good, m.ParticleSnapshot, timeout=3.0)), kind
    assert proc.poll() is None


def test_service_with_callback_subscriber_exits_quickly_on_sigterm(echo_process):
    proc, client = echo_process
    t0 = time.monotonic()
    proc.send_signal(signal.SIGTERM)
    try:
        proc.wait(timeout=2.0)
    except subprocess.TimeoutExpired:
        pytest.fail("service did not exit within 2 s of SIGTERM")
    assert time.monotonic() - t0 < 2.0
    assert proc.returncode == 0
    out = proc.stdout.read()
    assert "stopping on SIGTERM" in out

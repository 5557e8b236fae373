"""`pf up` as an attacker on the same machine meets it: real processes (router, sim, perception,
bridge) with the logins and access control of ``services.common.security``.

What is tried: connecting without a login; an viewer (logged in, not authorised) driving the
simulated arm past the bridge's fence or sending commands; the operator sending a command past
the fence and replaying an accepted one. What must hold: no listener on every interface, the
router the only listener, nothing unauthorised gets through, the arm never leaves the fence.
"""

from __future__ import annotations

import subprocess
import time

import numpy as np
import psutil
import pytest

from services.common import keys
from services.common.bus import Bus, NoReply
from services.common.messages import CommandAck, ParticleSnapshot, RobotCommand, RobotState
from services.common.settings import ServiceSettings
from tests.conftest import wait_until
from tests.launcher.up_helpers import start_up, stop_up

FENCE_X = 0.75  # BridgeSettings.fence_max[0]


@pytest.fixture(scope="module")
def system(tmp_path_factory):
    creds = tmp_path_factory.mktemp("up") / "credentials"
    proc, _ = start_up(creds)  # perception on: the whole world but the planner
    try:
        yield proc, creds
    finally:
        stop_up(proc)


def listeners(proc: subprocess.Popen) -> dict[int, list[tuple[str, int]]]:
    """pid -> listening (ip, port) of the launcher and every process under it."""
    out = {}
    root = psutil.Process(proc.pid)
    for p in [root, *root.children(recursive=True)]:
        try:
            conns = [(c.laddr.ip, c.laddr.port) for c in p.net_connections(kind="inet")
                     if c.status == psutil.CONN_LISTEN]
        except psutil.NoSuchProcess:
            continue
        if conns:
            out[p.pid] = conns
    return out


def router_endpoint(proc: subprocess.Popen) -> str:
    for p in psutil.Process(proc.pid).children(recursive=True):
        cmd = p.cmdline()
        if "router" in cmd and "--listen" in cmd:
            return cmd[cmd.index("--listen") + 1]
    raise AssertionError("no router process")


def login(proc, creds, identity: str | None) -> ServiceSettings:
    return ServiceSettings(mode="client", connect=[router_endpoint(proc)], router_timeout=3.0,
                           credentials=str(creds) if identity else "", identity=identity or "")


def test_only_the_router_listens_and_only_on_loopback(system):
    proc, _ = system
    found = listeners(proc)
    assert len(found) == 1, found  # sim and bridge are clients: they listen nowhere
    (addrs,) = found.values()
    assert all(ip == "127.0.0.1" for ip, _ in addrs), addrs


def test_every_service_gets_what_it_needs_through_the_access_control(system):
    proc, creds = system
    with Bus.open(login(proc, creds, "viewer"), "tool") as viewer:
        snaps = viewer.subscribe_latest(keys.particles("demo"), ParticleSnapshot)
        # perception sees the camera (from sim) and the arm's state (from the bridge): its snapshots
        # carry the tool's points, and the box's
        assert wait_until(lambda: (s := snaps.get()) is not None and len(s.ee_points) > 0, 30.0)
        snap = snaps.get()
        assert snap.source == "perception" and len(snap.points) > 0


def test_no_login_no_session(system):
    proc, _ = system
    with pytest.raises(ConnectionError):
        with Bus.open(login(proc, None, None), "tool"):
            pass


def test_an_viewer_moves_nothing_and_the_operator_stays_inside_the_fence(system):
    proc, creds = system
    past_fence = RobotCommand(kind="ee_target", value=np.array([0.95, 0.0, 0.1]))
    with Bus.open(login(proc, creds, "viewer"), "tool") as viewer:
        states = viewer.subscribe_latest(keys.robot_state("left"), RobotState)
        assert states.wait(10.0) is not None  # an viewer may watch
        for key in (keys.sim_robot("demo", "left"), keys.robot_command("left")):
            with pytest.raises(NoReply):
                viewer.query(key, past_fence, CommandAck, timeout=1.5)
        with Bus.open(login(proc, creds, "operator"), "tool") as operator:
            stamp = time.time()
            ack = operator.query(keys.robot_command("left"), RobotCommand(kind="ee_target", value=past_fence.value,
                                                                          stamp=stamp, seq=1), CommandAck, timeout=3.0)
            assert not ack.accepted and ack.reason.startswith(("outside_fence", "step_too_large")), ack.reason
            time.sleep(0.1)  # the bridge's rate limit
            step = RobotCommand(kind="ee_delta", value=np.array([0.005, 0.0, 0.0]), stamp=time.time(), seq=2)
            ack = operator.query(keys.robot_command("left"), step, CommandAck, timeout=3.0)
            assert ack.accepted, ack.reason
            time.sleep(0.1)  # the bridge's rate limit
            again = operator.query(keys.robot_command("left"), step, CommandAck, timeout=3.0)
            assert not again.accepted and again.reason.startswith("unsafe"), again.reason  # a replay
        xs: list[float] = []
        viewer.subscribe(keys.robot_state("left"), RobotState, lambda st, k: xs.append(float(st.ee_pose[0])))
        assert wait_until(lambda: len(xs) >= 15, 10.0)  # 1.5 s of states at 10 Hz after the commands
        assert max(xs) < FENCE_X, max(xs)
        assert wait_until(lambda: states.age() < 0.5, 2.0)  # the bridge still publishes

"""The bridge service over real Zenoh on loopback, with a stand-in simulator arm."""

from __future__ import annotations

import signal
import threading
import time

import numpy as np
import pytest

from services.common import keys
from services.common.bus import Bus, RemoteError
from services.common.messages import CommandAck, RobotCommand, RobotState
from services.robot_bridge import service
from services.robot_bridge.kinematics import XArm6Kinematics
from services.robot_bridge.settings import BridgeSettings
from tests.conftest import free_port, peer_settings, spawn, wait_until
from tests.robot_bridge.sim_standin import SimArmStandIn

SCENE = "bench"
KIN = XArm6Kinematics()


def bridge_settings(endpoint: str, arm: str, **extra) -> BridgeSettings:
    values = dict(connect=[endpoint], multicast_scouting=False, arm=arm, backend="sim",
                  scene=SCENE, connect_timeout=5.0, min_command_interval=0.0)
    return BridgeSettings(**{**values, **extra})


class RunningBridge:
    """`service.main` on its own thread with its own Zenoh session."""

    def __init__(self, settings: BridgeSettings):
        self.settings = settings
        self.stop = threading.Event()
        self.error: BaseException | None = None
        self.thread = threading.Thread(target=self._run, daemon=True)

    def _run(self):
        try:
            with Bus.open(self.settings, service.SERVICE) as bus:
                service.main(self.settings, bus, self.stop)
        except BaseException as exc:  # surfaced by the test
            self.error = exc

    def __enter__(self):
        self.thread.start()
        return self

    def __exit__(self, *exc):
        self.stop.set()
        self.thread.join(timeout=5.0)
        assert not self.thread.is_alive()
        if self.error is not None:
            raise self.error


@pytest.fixture
def world():
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with Bus.open(peer_settings(listen=endpoint), "test", "world") as bus:
        yield endpoint, bus


def send(bus: Bus, arm: str, cmd: RobotCommand) -> CommandAck:
    return bus.query(keys.robot_command(arm), cmd, CommandAck, timeout=3.0)


def ee(x=0.0, y=0.0, z=0.0, **kw) -> RobotCommand:
    return RobotCommand(kind="ee_delta", value=np.array([x, y, z]), **kw)


def wait_ready(bus: Bus, arm: str, timeout: float = 10.0) -> None:
    latest = bus.subscribe_latest(keys.robot_state(arm), RobotState)
    assert latest.wait(timeout) is not None, "no RobotState published"


def test_state_commands_refusals_watchdog_and_estop(world):
    endpoint, bus = world
    sim = SimArmStandIn(bus, SCENE, "left")
    states: list[float] = []
    bus.subscribe(keys.robot_state("left"), RobotState, lambda m, k: states.append(time.monotonic()))
    # the fence floor sits 5 mm under the tool (which starts at z = 0.10)
    settings = bridge_settings(endpoint, "left", watchdog_period=0.3, fence_min=[0.15, -0.4, 0.095])
    with RunningBridge(settings):
        wait_ready(bus, "left")
        # RobotState at >= 10 Hz
        n0 = len(states)
        time.sleep(1.0)
        assert len(states) - n0 >= 10, f"{len(states) - n0} states in 1 s"

        # a safe step moves the simulated tool by exactly the applied step
        start = sim.pos.copy()
        ack = send(bus, "left", ee(0.01, -0.005, 0.0))
        assert ack.accepted, ack.reason
        np.testing.assert_allclose(sim.pos - start, ack.applied.value, atol=1e-9)
        np.testing.assert_allclose(ack.applied.value, [0.01, -0.005, 0.0])
        # the state published afterwards shows the new pose and xArm-6 joints that reach it
        latest = bus.subscribe_latest(keys.robot_state("left"), RobotState)
        assert wait_until(lambda: (s := latest.get()) is not None
                          and np.allclose(s.ee_pose[:3], sim.pos, atol=1e-6), 2.0)
        state = latest.get()
        assert state.connected and state.arm == "left"
        np.testing.assert_allclose(KIN.fk(state.joints).position, sim.pos, atol=1e-4)

        # the watchdog sends a stop within its period after the last command
        t_cmd = time.monotonic()
        assert wait_until(lambda: len(sim.stops()) >= 1, 2.0)
        assert time.monotonic() - t_cmd < 0.3 + 0.25

        # unsafe commands are refused and never reach the simulator
        n_motion = len(sim.motions())
        refused = {
            "outside_fence": ee(z=-0.01),  # through the floor
            "step_too_large": ee(0.2),
            "stale": ee(0.001, stamp=time.time() - 10.0),
        }
        for reason, cmd in refused.items():
            ack = send(bus, "left", cmd)
            assert not ack.accepted and ack.reason.startswith(reason), ack.reason
        # NaN cannot even be decoded: the wire contract answers bad_request
        with pytest.raises(RemoteError) as err:
            send(bus, "left", ee(float("nan")))
        assert err.value.code == "bad_request"
        assert len(sim.motions()) == n_motion

        # e-stop: any sample on the estop key latches it
        bus.put_raw(keys.robot_estop("left"))
        assert wait_until(lambda: not send(bus, "left", ee(0.001)).accepted, 2.0)
        ack = send(bus, "left", ee(0.001))
        assert ack.reason.startswith("estop")
        latest = bus.subscribe_latest(keys.robot_state("left"), RobotState)
        assert wait_until(lambda: (s := latest.get()) is not None and s.mode == "estop", 2.0)
        assert len(sim.motions()) == n_motion

        # an operator's release re-enables the arm; a second release has nothing to lift
        ack = bus.query(keys.robot_release("left"), None, CommandAck, timeout=3.0)
        assert ack.accepted, ack.reason
        assert wait_until(lambda: send(bus, "left", ee(0.001)).accepted, 2.0)
        assert len(sim.motions()) == n_motion + 1
        again = bus.query(keys.robot_release("left"), None, CommandAck, timeout=3.0)
        assert not again.accepted and again.reason.startswith("not_estopped")
        # and a new e-stop latches again
        bus.put_raw(keys.robot_estop("left"))
        assert wait_until(lambda: not send(bus, "left", ee(0.001)).accepted, 2.0)


def test_two_arms_are_two_instances(world):
    endpoint, bus = world
    left = SimArmStandIn(bus, SCENE, "left", start=(0.45, 0.15, 0.1))
    right = SimArmStandIn(bus, SCENE, "right", start=(0.45, -0.15, 0.1))
    with RunningBridge(bridge_settings(endpoint, "left")), \
            RunningBridge(bridge_settings(endpoint, "right")):
        wait_ready(bus, "left")
        wait_ready(bus, "right")
        assert send(bus, "left", ee(y=0.01)).accepted
        assert send(bus, "right", ee(y=-0.01)).accepted
        assert len(left.motions()) == 1 and len(right.motions()) == 1
        np.testing.assert_allclose(left.pos, [0.45, 0.16, 0.1], atol=1e-9)
        np.testing.assert_allclose(right.pos, [0.45, -0.16, 0.1], atol=1e-9)
        alive = bus.alive()
        assert keys.alive("robot_bridge", "left") in alive
        assert keys.alive("robot_bridge", "right") in alive


def test_cli_subprocess_serves_and_stops_on_sigterm(world):
    endpoint, bus = world
    sim = SimArmStandIn(bus, SCENE, "solo")
    proc = spawn("robot-bridge", "--arm", "solo", "--backend", "sim", "--scene", SCENE,
                 "--connect", endpoint, "--no-multicast-scouting", "--connect-timeout", "20",
                 "--min-command-interval", "0.5")
    try:
        wait_ready(bus, "solo", timeout=30.0)
        ack = send(bus, "solo", ee(x=0.005))
        assert ack.accepted, ack.reason
        assert len(sim.motions()) == 1
        ack = send(bus, "solo", ee(x=0.005))  # within 0.5 s of the previous one
        assert not ack.accepted and ack.reason.startswith("rate_limit"), ack.reason
        time.sleep(0.55)
        ack = send(bus, "solo", ee(x=1.0))
        assert not ack.accepted and ack.reason.startswith("step_too_large"), ack.reason
        proc.send_signal(signal.SIGTERM)
        out, _ = proc.communicate(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, out
    assert "refused ee_delta" in out and "step_too_large" in out, out  # every refusal is logged


def test_no_simulator_fails_cleanly(world):
    endpoint, _ = world
    settings = bridge_settings(endpoint, "ghost", connect_timeout=0.5, sim_timeout=0.2)
    with pytest.raises(ConnectionError, match="no simulator"):
        with RunningBridge(settings):
            time.sleep(1.5)


def test_settings_validation():
    with pytest.raises(ValueError, match="xarm_address"):
        BridgeSettings(backend="xarm")
    with pytest.raises(ValueError, match="state_rate"):
        BridgeSettings(state_rate=5.0)
    with pytest.raises(ValueError, match="fence_min"):
        BridgeSettings(fence_min=[1.0, 0.0, 0.0], fence_max=[0.5, 1.0, 1.0])
    assert BridgeSettings(arm="right").instance == "right"

"""The sim backend drives the real simulator (`pf sim`, MuJoCo) over real Zenoh."""

from __future__ import annotations

import signal
import time

import numpy as np

from services.common import keys
from services.common.bus import Bus
from services.common.messages import ParticleSnapshot, RobotState
from tests.conftest import free_port, peer_settings, spawn, wait_until
from tests.robot_bridge.test_service import KIN, RunningBridge, bridge_settings, ee, send

SCENE = "rbsim"


def test_bridge_moves_the_simulated_pusher():
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    sim = spawn("sim", "--task", "box_pushing", "--scene", SCENE, "--seed", "0",
                "--listen", endpoint, "--no-multicast-scouting")
    try:
        with Bus.open(peer_settings(connect=endpoint), "test", "operator") as bus:
            key = keys.sim_robot(SCENE, "left")
            assert wait_until(lambda: _read(bus, key) is not None, 60.0), "pf sim did not come up"
            start = _read(bus, key).ee_pose[:3].astype(np.float64)
            snaps = bus.subscribe_latest(keys.particles(SCENE), ParticleSnapshot)
            assert snaps.wait(10.0) is not None
            tool_before = snaps.get().ee_points.mean(axis=0)

            # the fence's x floor sits 15 mm behind the pusher
            settings = bridge_settings(endpoint, "left", scene=SCENE,
                                       fence_min=[start[0] - 0.015, -0.4, 0.0])
            with RunningBridge(settings):
                state = bus.subscribe_latest(keys.robot_state("left"), RobotState)
                assert state.wait(20.0) is not None
                # virtual xArm-6 joints that reach the pusher
                np.testing.assert_allclose(KIN.fk(state.get().joints).position, start, atol=1e-3)

                # two 10 mm steps back-to-back: the second is refused, because the first is
                # still queued in the simulator and both would end 5 mm past the fence
                assert send(bus, "left", ee(x=-0.01)).accepted
                ack = send(bus, "left", ee(x=-0.01))
                assert not ack.accepted and ack.reason.startswith("outside_fence"), ack.reason

                # sideways steps at 10 Hz move the pusher by what was applied
                applied = np.zeros(3)
                for _ in range(5):
                    time.sleep(0.1)
                    ack = send(bus, "left", ee(y=0.008))
                    assert ack.accepted, ack.reason
                    applied += ack.applied.value
                expected = start + [-0.01, 0.0, 0.0] + applied
                assert wait_until(lambda: np.allclose(_read(bus, key).ee_pose[:3], expected,
                                                      atol=1e-4), 3.0), _read(bus, key).ee_pose
                # the pusher's particles in the ground-truth snapshot moved the same way
                assert wait_until(lambda: np.allclose(snaps.get().ee_points.mean(axis=0) - tool_before,
                                                      expected - start, atol=1e-3), 3.0)
                assert state.wait(1.0) is not None
    finally:
        sim.send_signal(signal.SIGTERM)
        try:
            sim.communicate(timeout=10)
        except Exception:
            sim.kill()


def _read(bus: Bus, key: str) -> RobotState | None:
    try:
        return bus.query(key, None, RobotState, timeout=1.0)
    except Exception:
        return None

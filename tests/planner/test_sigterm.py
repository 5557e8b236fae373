"""`pf planner` stops at once on SIGTERM, even in the middle of a planning step.

`docker compose down` sends SIGTERM and kills what is still running 10 s later (exit 137): a
planner waiting on a world-model rollout (up to ``--rollout-timeout``, 10 s in the compose file)
must not wait it out. The world model here is this test, which receives the rollout query and never
answers it, so the signal always lands mid-step.
"""

from __future__ import annotations

import signal
import subprocess
import time

import httpx
import pytest

from services.common import keys
from services.common.bus import Bus
from services.common.messages import RolloutRequest
from tests.conftest import free_port, peer_settings, spawn, wait_until
from tests.planner.test_integration import ARM, MODEL, SCENE, World


@pytest.mark.timeout(120)
def test_sigterm_mid_planning_step_exits_0_within_two_seconds() -> None:
    t_ep, port = f"tcp/127.0.0.1:{free_port()}", free_port()
    held = []  # rollout queries that never get a reply
    with Bus.open(peer_settings(listen=t_ep), "test", "world") as bus:
        world = World(bus)
        bus.queryable_deferred(keys.worldmodel_rollout(MODEL), RolloutRequest, held.append)
        planner = spawn("planner", "--scene", SCENE, "--model", MODEL, "--arm", ARM, "--connect", t_ep,
                        "--http-port", str(port), "--samples", "16", "--horizon", "3", "--iterations", "1",
                        "--rollout-timeout", "10.0", "--rollout-return", "cost", "--timeout", "600",
                        env={"OMP_NUM_THREADS": "1"})
        try:
            url = f"http://127.0.0.1:{port}"

            def serving() -> bool:
                try:
                    return httpx.get(url + "/healthz", timeout=1.0).status_code == 200
                except httpx.HTTPError:
                    return False

            assert wait_until(serving, 60.0), "planner HTTP API not up"
            r = httpx.post(url + "/goal", json={"shift": [0.05, 0.0, 0.0], "tolerance": 1e-4, "start": True})
            assert r.status_code == 200 and r.json()["state"] == "planning"
            assert wait_until(lambda: held, 20.0), "no rollout query reached the world model"
            assert planner.poll() is None
            t0 = time.monotonic()
            planner.send_signal(signal.SIGTERM)
            try:
                code = planner.wait(5.0)
            except subprocess.TimeoutExpired:
                pytest.fail("the planner did not exit within 5 s of SIGTERM mid-step")
            took = time.monotonic() - t0
            out = planner.stdout.read()
            assert code == 0, out[-2000:]
            assert took < 2.0, f"{took:.2f} s from SIGTERM to exit"
            assert "planner stopping on SIGTERM" in out and "planner stopped; counters" in out
        finally:
            world.close()
            if planner.poll() is None:
                planner.kill()
                planner.wait(5.0)

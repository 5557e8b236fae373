"""`pf planner` and `pf worldmodel` as real processes over real Zenoh, with this test as world and bridge.

Topology (explicit endpoints, scouting off): the planner listens on P and connects to the test's
endpoint T; the world model connects to P and T, so a restarted world model reconnects by itself.
The planner asks the service for costs (``--rollout-return cost``, the least data per query).
The world model serves a real ParticleFormer checkpoint (small, untrained: this checks the
plumbing and the hold/resume behaviour, not planning quality, which the in-process tests cover).
"""

from __future__ import annotations

import re
import signal
import subprocess
import threading
import time

import httpx
import numpy as np
import pytest

from services.common import keys
from services.common.bus import Bus
from services.common.messages import CommandAck, ParticleSnapshot, Plan, RobotCommand, RobotState, Stats
from tests.conftest import free_port, peer_settings, spawn, wait_until
from tests.planner.helpers import grid_snapshot, save_tiny_checkpoint

SCENE, ARM, MODEL = "itest", "arm0", "tiny"


class World:
    """Publishes particles and the arm's state at 10 Hz and serves the arm's command queryable."""

    def __init__(self, bus: Bus) -> None:
        self.bus = bus
        self.snap = grid_snapshot(4, scene=SCENE)
        self.commands: list[np.ndarray] = []
        self.robot_up = threading.Event()
        self.robot_up.set()
        self._stop = threading.Event()
        self._lock = threading.Lock()
        bus.queryable(keys.robot_command(ARM), RobotCommand, self.on_command)
        self.plans: list[Plan] = []
        bus.subscribe(keys.planner_plan(SCENE), Plan, lambda p, k: self.plans.append(p))
        self._particles = bus.publisher(keys.particles(SCENE), ParticleSnapshot)
        self._state = bus.publisher(keys.robot_state(ARM), RobotState)
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def on_command(self, cmd: RobotCommand, key: str) -> CommandAck:
        if cmd.kind == "ee_delta":
            with self._lock:
                self.commands.append(np.asarray(cmd.value))
                s = self.snap
                self.snap = ParticleSnapshot(**{**s.__dict__, "ee_points": (s.ee_points + cmd.value).astype(np.float32)})
        return CommandAck(accepted=True, applied=cmd)

    def _run(self) -> None:
        seq = 0
        while not self._stop.wait(0.1):
            seq += 1
            with self._lock:
                snap = ParticleSnapshot(**{**self.snap.__dict__, "seq": seq, "stamp": time.time()})
            self._particles.put(snap)
            if self.robot_up.is_set():
                self._state.put(RobotState(arm=ARM, joints=np.zeros(6, np.float32),
                                           ee_pose=np.array([0, 0, 0, 1, 0, 0, 0], np.float32)))

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2.0)


def stop_process(proc: subprocess.Popen, sig=signal.SIGTERM, timeout: float = 10.0) -> str:
    if proc.poll() is None:
        proc.send_signal(sig)
        try:
            proc.wait(timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5.0)
    return proc.stdout.read() if proc.stdout else ""


@pytest.mark.timeout(180)
def test_planner_and_world_model_processes_hold_and_resume(tmp_path) -> None:
    ckpt = save_tiny_checkpoint(tmp_path / "tiny.pt", name="pf-tiny")
    t_ep, p_ep, port = f"tcp/127.0.0.1:{free_port()}", f"tcp/127.0.0.1:{free_port()}", free_port()
    url = f"http://127.0.0.1:{port}"
    env = {"OMP_NUM_THREADS": "1", "PF_LOG_LEVEL": "INFO"}

    def start_worldmodel() -> subprocess.Popen:
        return spawn("worldmodel", "--model", f"{MODEL}={ckpt}", "--connect", p_ep, t_ep, "--torch-threads", "1",
                     "--max-wait-ms", "5", env=env)

    procs: list[subprocess.Popen] = []
    logs: list[str] = []
    with Bus.open(peer_settings(listen=t_ep), "test", "world") as bus:
        world = World(bus)
        try:
            planner = spawn("planner", "--scene", SCENE, "--model", MODEL, "--arm", ARM, "--listen", p_ep,
                            "--connect", t_ep, "--http-port", str(port), "--samples", "16", "--horizon", "3",
                            "--iterations", "1", "--rollout-timeout", "2.0", "--rollout-return", "cost", "--timeout", "600", env=env)
            procs.append(planner)
            wm = start_worldmodel()
            procs.append(wm)

            def get(path: str):
                try:
                    return httpx.get(url + path, timeout=2.0)
                except httpx.HTTPError:
                    return None

            assert wait_until(lambda: (r := get("/readyz")) is not None and r.status_code == 200, 60.0), \
                get("/readyz").json() if get("/readyz") else "planner HTTP API not up"
            r = httpx.post(url + "/goal", json={"shift": [0.05, 0.0, 0.0], "tolerance": 1e-4, "start": True})
            assert r.status_code == 200 and r.json()["state"] == "planning"
            assert wait_until(lambda: len(world.commands) >= 3, 30.0), get("/status").json()
            assert wait_until(lambda: len(world.plans) >= 3, 5.0)
            assert world.plans[-1].model == MODEL and world.plans[-1].actions.shape == (3, 3)
            assert np.all(np.abs(np.stack(world.commands)[:, :2]) <= 0.02 + 1e-9)  # within the step bound

            # The world model dies: the planner holds, sends nothing, is not ready; then it resumes.
            logs.append(stop_process(wm, signal.SIGKILL))
            assert wait_until(lambda: get("/status").json()["state"] == "holding", 15.0), get("/status").json()
            status = get("/status").json()
            assert "world model" in status["reason"] and status["counters"]["hold_model"] >= 1
            assert wait_until(lambda: get("/readyz").status_code == 503, 5.0)  # its model check is cached 1 s
            n = len(world.commands)
            time.sleep(1.0)
            assert len(world.commands) == n
            wm = start_worldmodel()
            procs.append(wm)
            assert wait_until(lambda: len(world.commands) > n + 2, 60.0), get("/status").json()
            assert wait_until(lambda: get("/status").json()["state"] == "planning", 5.0)
            stats = {s.service: s for s in bus.query_all(keys.STATS_ALL, None, Stats, timeout=3.0)
                     if isinstance(s, Stats)}
            assert stats["worldmodel"].counters[f"{MODEL}.requests"] >= 3
            assert stats["planner"].counters["commands_sent"] >= 3

            # The bridge goes quiet: hold again, then resume when its state is back.
            world.robot_up.clear()
            assert wait_until(lambda: "robot bridge" in get("/status").json()["reason"], 10.0)
            n = len(world.commands)
            time.sleep(0.5)
            assert len(world.commands) == n
            world.robot_up.set()
            assert wait_until(lambda: len(world.commands) > n, 10.0)
            holds = re.search(r'pf_planner_events_total\{event="hold_robot"\} (\d+)', get("/metrics").text)
            assert holds and int(holds.group(1)) >= 1

            logs.append(stop_process(planner))
            assert planner.returncode == 0
        except BaseException:
            for p in procs:
                logs.append(stop_process(p))
            print("\n---\n".join(logs))
            raise
        finally:
            world.close()
            for p in procs:
                stop_process(p)

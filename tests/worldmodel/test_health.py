"""A real `pf worldmodel` under attack (issue 40, point 1) and health that tells the truth.

Topology as `pf up` has it: a Zenoh router on loopback and every session a client of it (explicit
endpoints, scouting off), the world model a real subprocess serving a tiny real ParticleFormer.
"""

from __future__ import annotations

import contextlib
import subprocess
import time

import numpy as np
import pytest

from services.common import keys
from services.common.bus import Bus, BusError
from services.common.messages import RolloutReply, RolloutRequest, Stats
from services.common.service import EXIT_UNHEALTHY
from services.common.settings import ServiceSettings
from tests.conftest import REPO, pf_command, spawn, wait_until
from tests.planner.helpers import grid_snapshot, save_tiny_checkpoint

MODEL = "tiny"
ROLLOUT, INFO = keys.worldmodel_rollout(MODEL), keys.worldmodel_info(MODEL)


def client(endpoint: str) -> ServiceSettings:
    return ServiceSettings(mode="client", connect=[endpoint], multicast_scouting=False)


@contextlib.contextmanager
def world_model(tmp_path, endpoint: str, *flags: str):
    """(a client bus, the `pf worldmodel` process) behind a router on ``endpoint``."""
    ckpt = save_tiny_checkpoint(tmp_path / "tiny.pt")
    with Bus.open(ServiceSettings(mode="router", listen=[endpoint], multicast_scouting=False), "router"), \
            Bus.open(client(endpoint), "test", "attacker") as bus:
        proc = spawn("worldmodel", "--model", f"{MODEL}={ckpt}", "--mode", "client", "--connect", endpoint,
                     "--instance", "wm", "--torch-threads", "1", "--stats-period", "0", *flags,
                     env={"OMP_NUM_THREADS": "1"})
        try:
            assert wait_until(lambda: bus.repliers(INFO) != [], 90.0), proc.poll()
            yield bus, proc
        finally:
            if proc.poll() is None:
                proc.terminate()
                with contextlib.suppress(subprocess.TimeoutExpired):
                    proc.wait(10.0)
            if proc.poll() is None:
                proc.kill()
                proc.wait(5.0)


def request(b: int, h: int, side: int, timeout: float | None = None) -> RolloutRequest:
    u = (np.random.default_rng(b * h).standard_normal((b, h, 3)) * 0.01).astype(np.float32)
    return RolloutRequest(state=grid_snapshot(side), actions=u, return_="final", timeout=timeout)


@pytest.mark.timeout(180)
def test_three_rollout_queries_do_not_stop_a_real_world_model(tmp_path, endpoint) -> None:
    """One query that keeps the model busy (inside the default --max-work), one with no timeout, one with a
    0.1 s timeout behind it: dropping the third compared it with the second by ``==`` and the worker died,
    while the process kept its liveliness token. Now the model answers a small rollout within 10 s.
    Served whole (``--slice-work 0``, as before slicing), the busy query holds the worker for the whole
    of its pass, so the third query expires in the queue on a fast machine too (served in slices, it
    can go between two slices in time and nothing expires)."""
    with world_model(tmp_path, endpoint, "--slice-work", "0") as (bus, proc):
        busy = bus.ask(ROLLOUT, request(64, 31, 10), RolloutReply, timeout=60.0)  # B x H x N = 198,400
        time.sleep(0.2)
        waiting = bus.ask(ROLLOUT, request(2, 3, 4), RolloutReply, timeout=60.0)
        gone = bus.ask(ROLLOUT, request(2, 3, 4, timeout=0.1), RolloutReply, timeout=0.1)
        with contextlib.suppress(BusError):
            gone.result()
        busy.result()
        assert waiting.result().states.shape == (2, 16, 3)
        started = time.monotonic()
        small = bus.query(ROLLOUT, request(1, 2, 4), RolloutReply, timeout=10.0)
        assert small.states.shape == (1, 16, 3) and time.monotonic() - started < 10.0
        stats = bus.query(keys.service_stats("worldmodel", "wm"), None, Stats, timeout=5.0)
        assert stats.counters[f"{MODEL}.expired"] == 1
        assert proc.poll() is None


@pytest.mark.timeout(240)
def test_a_small_rollout_is_answered_within_10_s_while_a_large_one_computes(tmp_path, endpoint) -> None:
    """Issue 40's bar: the world model answers a small rollout within 10 s after the three-query attack.
    The large query alone takes 20 s or more of one core (B x H x N = 2,880,000; the operator's
    --max-work 0 lets one request be that large), and the small ones waited for all of it (at load the
    stall detector even took it for a hang and restarted the service: 34 s without an answer). Served
    in slices of --slice-work, the small rollout goes between two slices."""
    with world_model(tmp_path, endpoint, "--max-work", "0") as (bus, proc):
        token = keys.alive("worldmodel", "wm")
        busy = bus.ask(ROLLOUT, request(256, 50, 15), RolloutReply, timeout=300.0)
        time.sleep(0.2)
        waiting = bus.ask(ROLLOUT, request(2, 3, 4), RolloutReply, timeout=60.0)
        gone = bus.ask(ROLLOUT, request(2, 3, 4, timeout=0.1), RolloutReply, timeout=0.1)
        with contextlib.suppress(BusError):
            gone.result()
        started = time.monotonic()  # the attack is made: the large query computes, the other two queue
        small = bus.query(ROLLOUT, request(1, 2, 4), RolloutReply, timeout=10.0)
        answered = time.monotonic() - started
        assert small.states.shape == (1, 16, 3) and answered < 10.0, answered
        assert waiting.result().states.shape == (2, 16, 3)
        stats = bus.query(keys.service_stats("worldmodel", "wm"), None, Stats, timeout=5.0)
        assert stats.counters[f"{MODEL}.samples"] < 256 + 3, stats.counters  # the large one is not done
        assert proc.poll() is None and token in bus.alive()
        del busy  # torn down with the process


@pytest.mark.timeout(180)
def test_a_stuck_world_model_withdraws_its_token_and_exits_to_be_restarted(tmp_path, endpoint) -> None:
    """A batch computing longer than --worker-stall-s: the token goes within seconds, `pf bus alive
    worldmodel` fails, and the process exits with EXIT_UNHEALTHY (the supervisor restarts that)."""
    flags = ("--worker-stall-s", "1", "--max-work", "0", "--slice-work", "0")  # one pass of about 5 s
    with world_model(tmp_path, endpoint, *flags) as (bus, proc):
        token = keys.alive("worldmodel", "wm")
        assert token in bus.alive()
        stuck = bus.ask(ROLLOUT, request(128, 20, 15), RolloutReply, timeout=60.0)  # about 5 s here
        started = time.monotonic()
        assert wait_until(lambda: token not in bus.alive(), 15.0)
        withdrawn = time.monotonic() - started
        assert withdrawn < 1.0 + 5.0, withdrawn  # the bound, then a health period and the token's travel
        check = subprocess.run(pf_command("bus", "alive", "worldmodel", "--connect", endpoint, "--mode", "client",
                                          "--wait", "1"), cwd=REPO, capture_output=True, text=True, timeout=60)
        assert check.returncode == 1, check.stdout
        assert proc.wait(30.0) == EXIT_UNHEALTHY
        assert "can no longer do its job" in proc.stdout.read()
        with contextlib.suppress(BusError):
            stuck.result()

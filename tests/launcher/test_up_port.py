"""A port in use is a fatal start failure, not "ready" (issue 18, item 1), with real processes:
`pf up` with its API port taken gives up at once, naming the port and ``--api-port``; `pf planner`
with its HTTP port taken exits ``EXIT_CONFIG`` naming the port and ``--http-port``; the
supervisor does not restart a child that exits so, and `wait_ready` gives up on it."""

from __future__ import annotations

import io
import socket
import subprocess
import sys
import time
from collections.abc import Iterator

import pytest

from services.common.runner import EXIT_CONFIG
from services.launcher.supervisor import ProcessSpec, Supervisor
from services.launcher.up import port_problem, wait_ready
from tests.conftest import REPO, pf_command, wait_until


@pytest.fixture
def taken_port() -> Iterator[int]:
    """A port another program listens on (on 127.0.0.1) for the test's duration."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen(1)
        yield s.getsockname()[1]


def test_pf_up_with_its_api_port_taken_exits_non_zero_within_30_s_naming_the_port(taken_port, tmp_path):
    t0 = time.monotonic()
    got = subprocess.run(pf_command("up", "--task", "box_pushing", "--truth-particles", "--api-port", str(taken_port),
                                    "--credentials", str(tmp_path / "credentials")),
                         cwd=REPO, capture_output=True, text=True, timeout=60)
    took = time.monotonic() - t0
    out = got.stdout + got.stderr
    assert got.returncode == EXIT_CONFIG, out
    assert took < 30, f"took {took:.1f} s"
    assert str(taken_port) in got.stderr and "--api-port" in got.stderr, out
    assert "ready:" not in out and "system up" not in out and "Traceback" not in out, out


def test_pf_planner_with_its_http_port_taken_fails_clearly(taken_port):
    got = subprocess.run(pf_command("planner", "--http-port", str(taken_port), "--no-multicast-scouting",
                                    "--listen", "tcp/127.0.0.1:0"),
                         cwd=REPO, capture_output=True, text=True, timeout=120)
    out = got.stdout + got.stderr
    assert got.returncode == EXIT_CONFIG, out
    assert f"HTTP API port {taken_port} on 127.0.0.1 is in use" in out, out
    assert "--http-port" in out and "--api-port" in out, out
    assert "Traceback" not in out, out


def test_port_problem_tells_a_taken_port_from_a_free_one(taken_port):
    assert "in use" in port_problem(taken_port)
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        free = s.getsockname()[1]
    assert port_problem(free) is None


def test_supervisor_does_not_restart_a_child_that_cannot_start_as_configured():
    out = io.StringIO()
    specs = [ProcessSpec("bad", [sys.executable, "-c", f"import sys; sys.exit({EXIT_CONFIG})"]),
             ProcessSpec("crashy", [sys.executable, "-c", "import sys; sys.exit(3)"])]
    with Supervisor(specs, out=out, colour=False, max_backoff=1.0) as sup:
        assert wait_until(lambda: sup.fatal() == ["bad"] and sup.restarts()["crashy"] >= 2, 30)
        assert sup.restarts()["bad"] == 0
    assert "cannot start as configured (exit code 78" in out.getvalue()


def test_wait_ready_gives_up_at_once_on_a_fatal_service(bus_pair):
    _, client = bus_pair
    spec = ProcessSpec("planner", ["true"], ready="pf/alive/planner/*")
    said: list[str] = []
    t0 = time.monotonic()
    assert not wait_ready(client, [spec], timeout=60, progress=said.append, fatal=lambda: ["planner"])
    assert time.monotonic() - t0 < 5
    assert said == ["not ready: planner cannot start as configured (see the log above); giving up"]

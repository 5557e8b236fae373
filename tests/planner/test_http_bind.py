"""The planner says it is alive only once its HTTP API answers (issue 18, item 1): a real
`pf planner` whose liveliness token, the moment it shows, comes with a bound API; and
`bind_http` turns a port in use into a `StartError` that names the port and the flags."""

from __future__ import annotations

import socket

import httpx
import pytest

from services.common.bus import Bus
from services.common.runner import StartError
from services.planner.service import bind_http
from tests.conftest import free_port, peer_settings, spawn, wait_until


def test_bind_http_on_a_taken_port_is_a_start_error_naming_port_and_flags():
    with socket.socket() as other:
        other.bind(("127.0.0.1", 0))
        other.listen(1)
        port = other.getsockname()[1]
        with pytest.raises(StartError) as err:
            bind_http("127.0.0.1", port)
    assert f"port {port} on 127.0.0.1 is in use" in str(err.value)
    assert "--http-port" in str(err.value) and "--api-port" in str(err.value)


def test_bind_http_listens_at_once():
    sock = bind_http("127.0.0.1", 0)
    try:
        with socket.create_connection(sock.getsockname(), timeout=2):
            pass  # accepted into the backlog before any server runs
    finally:
        sock.close()


def test_the_planner_token_means_its_http_api_answers():
    endpoint, port = f"tcp/127.0.0.1:{free_port()}", free_port()
    proc = spawn("planner", "--listen", endpoint, "--no-multicast-scouting", "--http-port", str(port))
    try:
        with Bus.open(peer_settings(connect=endpoint), "test", "watcher") as bus:
            assert wait_until(lambda: any("/alive/planner/" in k for k in bus.alive(timeout=0.5)), 90, poll=0.05), \
                proc.stdout.read() if proc.poll() is not None else "no planner token"
            # no retry: the token is declared after the API is serving
            assert httpx.get(f"http://127.0.0.1:{port}/healthz", timeout=5).status_code == 200
    finally:
        proc.terminate()
        proc.wait(20)

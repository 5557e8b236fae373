"""Shared test fixtures: free ports, loopback Zenoh peers, subprocess helpers."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from services.common.bus import Bus
from services.common.settings import ServiceSettings

REPO = Path(__file__).resolve().parents[1]
os.environ.setdefault("MUJOCO_GL", "egl")


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on right now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def endpoint() -> str:
    """A fresh `tcp/127.0.0.1:<free port>` Zenoh endpoint."""
    return f"tcp/127.0.0.1:{free_port()}"


def peer_settings(listen: str | None = None, connect: str | None = None, **extra) -> ServiceSettings:
    """Peer-mode settings with multicast scouting off and explicit endpoints."""
    return ServiceSettings(listen=[listen] if listen else [], connect=[connect] if connect else [],
                           multicast_scouting=False, **extra)


@pytest.fixture
def bus_pair(endpoint) -> Iterator[tuple[Bus, Bus]]:
    """Two real Zenoh sessions on loopback: (server listening, client connected to it)."""
    with Bus.open(peer_settings(listen=endpoint), "test", "server") as server, \
            Bus.open(peer_settings(connect=endpoint), "test", "client") as client:
        wait_until(lambda: any("test/server" in k for k in client.alive()), 5.0)
        yield server, client


def wait_until(predicate, timeout: float, poll: float = 0.02) -> bool:
    """Poll `predicate()` until true or `timeout` seconds pass; returns its last value."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(poll)
    return bool(predicate())


def wait_routed(bus: Bus, key: str, query: bool = False, timeout: float = 10.0) -> bool:
    """Until `bus` knows a subscriber (or, `query=True`, a queryable) for `key`: a declaration
    takes a moment to travel, and what is put or asked before then reaches no one."""
    session = bus.session
    entity = session.declare_querier(key) if query else session.declare_publisher(key)
    try:
        return wait_until(lambda: entity.matching_status.matching, timeout)
    finally:
        entity.undeclare()


def pf_command(*args: str) -> list[str]:
    """The argv that runs `pf ARGS...` with this interpreter."""
    return [sys.executable, "-m", "services.cli", *args]


def spawn(*args: str, env: dict | None = None, **kwargs) -> subprocess.Popen:
    """Start `pf ARGS...` as a real subprocess in the repo root (stdout/stderr piped)."""
    full_env = {**os.environ, **(env or {})}
    return subprocess.Popen(pf_command(*args), cwd=REPO, env=full_env, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, **kwargs)

"""Sessions listen only where configured: loopback by default, never every interface."""

from __future__ import annotations

import os

import psutil

from services.common.bus import Bus
from services.common.settings import ServiceSettings
from tests.conftest import free_port


def _listeners() -> list[str]:
    return [c.laddr.ip for c in psutil.Process(os.getpid()).net_connections(kind="tcp")
            if c.status == psutil.CONN_LISTEN]


def test_a_peer_without_listen_endpoints_listens_on_loopback_only():
    before = set(_listeners())
    with Bus.open(ServiceSettings(mode="peer", multicast_scouting=False), "test", "quiet"):
        new = [ip for ip in _listeners() if ip not in before] or _listeners()
        assert new and all(ip in ("127.0.0.1", "::1") for ip in new), new


def test_a_client_listens_nowhere_and_an_explicit_endpoint_is_honoured():
    port = free_port()
    with Bus.open(ServiceSettings(mode="peer", multicast_scouting=False, listen=[f"tcp/127.0.0.1:{port}"]),
                  "test", "router"):
        base = len(_listeners())
        with Bus.open(ServiceSettings(mode="client", multicast_scouting=False, connect=[f"tcp/127.0.0.1:{port}"]),
                      "test", "client"):
            assert len(_listeners()) == base
        assert any(c.laddr.port == port for c in psutil.Process(os.getpid()).net_connections(kind="tcp")
                   if c.status == psutil.CONN_LISTEN)

"""Logins that a flood of idle connections cannot starve (issue 40, point 3), against a real
`pf bus router` with logins: 110 and 300 TCP connections that never say a word, held open (and reopened when
the router drops one) for the whole test, and a `viewer` login beside them."""

from __future__ import annotations

import contextlib
import socket
import subprocess
import threading
import time

import pytest

from services.common import security
from services.common.bus import Bus
from services.common.settings import ServiceSettings
from tests.conftest import REPO, free_port, pf_command

#: the floods of issue 40: with Zenoh's defaults 110 idle connections refused 2 of 3 logins, 300 all
FLOODS = (110, 300)
LOGIN_BOUND_S = 10.0


class Flood:
    """``n`` idle connections to ``port``, each reopened when the router closes it."""

    def __init__(self, port: int, n: int) -> None:
        self.port, self.n = port, n
        self.socks: list[socket.socket] = []
        self.stop = threading.Event()
        self.reopened = 0
        self.thread = threading.Thread(target=self._hold, daemon=True)

    def _open(self) -> socket.socket | None:
        try:
            return socket.create_connection(("127.0.0.1", self.port), timeout=2.0)
        except OSError:
            return None

    def _hold(self) -> None:
        while not self.stop.is_set():
            for i, sock in enumerate(self.socks):
                try:
                    sock.setblocking(False)
                    closed = sock.recv(1) == b""
                except BlockingIOError:
                    closed = False
                except OSError:
                    closed = True
                if closed:
                    sock.close()
                    fresh = self._open()
                    if fresh is not None:
                        self.socks[i] = fresh
                        self.reopened += 1
            self.stop.wait(0.1)

    def __enter__(self) -> Flood:
        for _ in range(self.n):
            sock = self._open()
            if sock is not None:
                self.socks.append(sock)
        self.thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop.set()
        self.thread.join(5.0)
        for sock in self.socks:
            sock.close()


@pytest.mark.timeout(240)
@pytest.mark.parametrize("flood_size", FLOODS)
def test_a_viewer_logs_in_within_10_s_during_a_flood_of_idle_connections(tmp_path, flood_size) -> None:
    creds = tmp_path / "credentials"
    security.write_credentials(creds)
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    router = subprocess.Popen(pf_command("bus", "router", "--listen", endpoint, "--credentials", str(creds),
                                         "--log-level", "WARNING"), cwd=REPO, stdout=subprocess.PIPE,
                              stderr=subprocess.STDOUT, text=True)
    viewer = ServiceSettings(mode="client", connect=[endpoint], credentials=str(creds), identity="viewer",
                             router_timeout=LOGIN_BOUND_S)
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:  # the router listens
            with contextlib.suppress(OSError):
                socket.create_connection(("127.0.0.1", port), timeout=1.0).close()
                break
            time.sleep(0.2)
        with Flood(port, flood_size) as flood:
            assert len(flood.socks) == flood_size
            time.sleep(1.0)  # all of them pending at the router
            times = []
            for i in range(3):
                if i:
                    time.sleep(3.0)  # across the router's handshake timeout: dropped ones are reopened
                started = time.monotonic()
                with Bus.open(viewer, "tool") as bus:
                    times.append(time.monotonic() - started)
                    assert bus.session.info.routers_zid()  # logged in: the router is this session's peer
            print(f"viewer logins during a flood of {flood_size} idle connections: "
                  f"{', '.join(f'{t:.2f}' for t in times)} s; reopened {flood.reopened}")
            assert max(times) < LOGIN_BOUND_S, times
            assert flood.reopened >= flood_size // 2  # the router dropped the idle ones, and the flood came back
    finally:
        router.terminate()
        with contextlib.suppress(subprocess.TimeoutExpired):
            router.wait(10)
        if router.poll() is None:
            router.kill()

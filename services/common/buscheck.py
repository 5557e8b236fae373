"""`pf bus check` and `pf bus echo`: round-trip every message type over real Zenoh sessions.

The echo side (`serve_echo`) subscribes to `pf/buscheck/<Message>` and republishes what it gets
on `.../back`, and answers `.../echo` queries with the request itself. `run_check` drives it: in
process over two loopback sessions by default, or against a running `pf bus echo` elsewhere
(`--connect`), which is how a deployment checks its router and links.
"""

from __future__ import annotations

import socket
import threading
import time
from collections.abc import Callable

import numpy as np

from services.common import keys, samples
from services.common.bus import Bus
from services.common.runner import wait_forever
from services.common.schema import Message
from services.common.settings import ServiceSettings

CHECK_ROOT = f"{keys.ROOT}/buscheck"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def loopback_pair(port: int | None = None) -> tuple[ServiceSettings, ServiceSettings]:
    """Settings for a listening peer and a peer connected to it on tcp/127.0.0.1."""
    endpoint = f"tcp/127.0.0.1:{port or free_port()}"
    return (ServiceSettings(listen=[endpoint]), ServiceSettings(connect=[endpoint]))


def check_messages() -> list[Message]:
    return [m for m in samples.all_messages() if m.ENVELOPE]


def serve_echo(bus: Bus) -> None:
    """Declare the echo subscribers and queryables for every message type on `bus`."""
    for msg in check_messages():
        cls = type(msg)
        key = f"{CHECK_ROOT}/{cls.NAME}"
        back = bus.publisher(f"{key}/back", cls)
        bus.subscribe(key, cls, lambda got, k, back=back: back.put(got))
        bus.queryable(f"{key}/echo", cls, lambda req, k: req)


def echo_main(settings: ServiceSettings, bus: Bus) -> None:
    """`pf bus echo`: serve the echo side until stopped."""
    serve_echo(bus)
    wait_forever()


def same(a: Message, b: Message) -> bool:
    """Field-by-field equality of two messages (arrays compared by value)."""
    if type(a) is not type(b):
        return False
    for f in a._fields:
        x, y = getattr(a, f.name), getattr(b, f.name)
        if isinstance(x, np.ndarray) or isinstance(y, np.ndarray):
            if x is None or y is None or np.shape(x) != np.shape(y):
                return False
            if not np.array_equal(np.asarray(x), np.asarray(y), equal_nan=True):
                return False
        elif isinstance(x, list) and x and isinstance(x[0], Message):
            if len(x) != len(y) or not all(same(p, q) for p, q in zip(x, y, strict=True)):
                return False
        elif isinstance(x, Message):
            if not isinstance(y, Message) or not same(x, y):
                return False
        elif x != y:
            return False
    return True


def drive_check(client: Bus, rounds: int, out: Callable[[str], None]) -> bool:
    """Round-trip every message type through the echo side reachable from `client`."""
    ok = True
    out(f"{'message':<18} {'bytes':>8} {'pub/sub p50 ms':>15} {'query p50 ms':>13}  result")
    for msg in check_messages():
        cls = type(msg)
        key = f"{CHECK_ROOT}/{cls.NAME}"
        got: list = []
        arrived = threading.Event()

        def on_back(m, k, got=got, arrived=arrived):
            got.append((time.perf_counter(), m))
            arrived.set()

        client.subscribe(f"{key}/back", cls, on_back)
        pub = client.publisher(key, cls)
        time.sleep(0.05)  # let the new subscription propagate
        pub_lat: list[float] = []
        query_lat: list[float] = []
        good = True
        for _ in range(rounds):
            arrived.clear()
            t0 = time.perf_counter()
            pub.put(msg)
            if not arrived.wait(2.0):
                good = False
                break
            pub_lat.append(got[-1][0] - t0)
            good &= same(msg, got[-1][1])
            t0 = time.perf_counter()
            echo = client.query(f"{key}/echo", msg, cls, timeout=2.0)
            query_lat.append(time.perf_counter() - t0)
            good &= same(msg, echo)
        ok &= good

        def p50(v):
            return f"{np.median(v) * 1e3:.2f}" if v else "-"

        out(f"{cls.NAME:<18} {len(msg.encode()):>8} {p50(pub_lat):>15} {p50(query_lat):>13}  "
            f"{'ok' if good else 'FAILED'}")
    out("bus check: " + ("all message types round-tripped" if ok else "FAILED"))
    return ok


def wait_for_echo(client: Bus, timeout: float = 5.0) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if client.alive(f"{keys.ROOT}/alive/buscheck/**", timeout=0.5):
            return True
        time.sleep(0.05)
    return False


def run_check(rounds: int = 20, connect: list[str] | None = None,
              out: Callable[[str], None] = print) -> bool:
    """Round-trip every message type by pub/sub and by query; print latencies; True if all ok.

    With `connect`, the echo side is a `pf bus echo` reachable there; otherwise it runs in
    this process on a second loopback session.
    """
    if connect:
        with Bus.open(ServiceSettings(connect=connect), "buscheck-client") as client:
            if not wait_for_echo(client):
                out(f"bus check: no `pf bus echo` reachable at {connect}")
                return False
            return drive_check(client, rounds, out)
    server_settings, client_settings = loopback_pair()
    with Bus.open(server_settings, "buscheck", "server") as server, \
            Bus.open(client_settings, "buscheck-client", "client") as client:
        serve_echo(server)
        if not wait_for_echo(client):
            out("bus check: the two loopback sessions did not connect")
            return False
        return drive_check(client, rounds, out)

"""`pf bus check`: two real sessions on loopback round-trip every message type."""

from __future__ import annotations

import socket
import threading
import time

import numpy as np

from services.common import keys, samples
from services.common.bus import Bus
from services.common.schema import Message
from services.common.settings import ServiceSettings


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def loopback_pair(port: int | None = None) -> tuple[ServiceSettings, ServiceSettings]:
    """Settings for a listening peer and a peer connected to it on tcp/127.0.0.1."""
    endpoint = f"tcp/127.0.0.1:{port or free_port()}"
    return (ServiceSettings(listen=[endpoint]), ServiceSettings(connect=[endpoint]))


def _same(a: Message, b: Message) -> bool:
    for f in a._fields:
        x, y = getattr(a, f.name), getattr(b, f.name)
        if isinstance(x, np.ndarray) or isinstance(y, np.ndarray):
            if not np.array_equal(np.asarray(x), np.asarray(y), equal_nan=True):
                return False
        elif isinstance(x, list) and x and isinstance(x[0], Message):
            if len(x) != len(y) or not all(_same(p, q) for p, q in zip(x, y, strict=True)):
                return False
        elif isinstance(x, Message):
            if not _same(x, y):
                return False
        elif x != y:
            return False
    return True


def run_check(rounds: int = 20, out=print) -> bool:
    """Round-trip every message type by pub/sub and by query; print latencies; True if all ok."""
    server_settings, client_settings = loopback_pair()
    messages = [m for m in samples.all_messages() if m.ENVELOPE]
    ok = True
    with Bus.open(server_settings, "buscheck", "server") as server, \
            Bus.open(client_settings, "buscheck", "client") as client:
        received: dict[str, list] = {}
        events: dict[str, threading.Event] = {}
        for msg in messages:
            name = type(msg).NAME
            key = f"{keys.ROOT}/buscheck/{name}"
            events[name] = threading.Event()

            def on_msg(got, k, name=name):
                received.setdefault(name, []).append((time.perf_counter(), got))
                events[name].set()

            server.subscribe(key, type(msg), on_msg)
            server.queryable(key + "/echo", type(msg), lambda req, k: req)
        deadline = time.monotonic() + 5.0
        while "buscheck/server" not in " ".join(client.alive()) and time.monotonic() < deadline:
            time.sleep(0.05)
        time.sleep(0.2)
        out(f"{'message':<18} {'bytes':>8} {'pub/sub p50 ms':>15} {'query p50 ms':>13}  result")
        for msg in messages:
            name = type(msg).NAME
            key = f"{keys.ROOT}/buscheck/{name}"
            pub = client.publisher(key, type(msg))
            pub_lat, query_lat, good = [], [], True
            for _ in range(rounds):
                events[name].clear()
                t0 = time.perf_counter()
                pub.put(msg)
                if not events[name].wait(2.0):
                    good = False
                    break
                t1, got = received[name][-1]
                pub_lat.append(t1 - t0)
                good &= _same(msg, got)
                t0 = time.perf_counter()
                echo = client.query(key + "/echo", msg, type(msg), timeout=2.0)
                query_lat.append(time.perf_counter() - t0)
                good &= _same(msg, echo)
            ok &= good
            p50 = (lambda v: f"{np.median(v) * 1e3:.2f}" if v else "-")
            out(f"{name:<18} {len(msg.encode()):>8} {p50(pub_lat):>15} {p50(query_lat):>13}  "
                f"{'ok' if good else 'FAILED'}")
    out("bus check: " + ("all message types round-tripped" if ok else "FAILED"))
    return ok

"""`pf up`: the whole system as supervised local processes on loopback Zenoh.

A Zenoh router (`pf bus router`) listens on a free `tcp/127.0.0.1` port; every service is a peer
that connects to it (multicast scouting off). The launcher waits until each service's liveliness
token shows up, then runs until Ctrl-C / SIGTERM and stops every process it started.
"""

from __future__ import annotations

import contextlib
import logging
import signal
import socket
import threading
import time
from collections.abc import Callable, Iterator

from services.common.bus import Bus
from services.common.settings import ServiceSettings
from services.launcher.supervisor import ProcessSpec, Supervisor
from services.launcher.system import REPO, SystemOptions, alive_pattern, pf_argv, service_commands

log = logging.getLogger(__name__)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def system_specs(opts: SystemOptions, endpoint: str, log_level: str = "INFO") -> list[ProcessSpec]:
    """The router plus every service of `opts`, wired to `endpoint`."""
    specs = [ProcessSpec("router", pf_argv(["bus", "router", "--listen", endpoint, "--log-level", "WARNING"]))]
    for name, args in service_commands(opts).items():
        argv = pf_argv([*args, "--connect", endpoint, "--log-level", log_level])
        specs.append(ProcessSpec(name, argv, ready=alive_pattern(args)))
    return specs


def wait_ready(bus: Bus, specs: list[ProcessSpec], timeout: float,
               progress: Callable[[str], None] = print, alive: Callable[[], bool] = lambda: True) -> bool:
    """Wait until every spec's liveliness pattern has a token; False on timeout."""
    pending = {s.name: s.ready for s in specs if s.ready}
    deadline = time.monotonic() + timeout
    while pending and time.monotonic() < deadline and alive():
        tokens = bus.alive()
        for name, pattern in list(pending.items()):
            prefix = pattern.rstrip("*")
            if any(t.startswith(prefix) for t in tokens):
                progress(f"ready: {name}")
                del pending[name]
        if pending:
            time.sleep(0.2)
    if pending:
        progress(f"not ready after {timeout:.0f} s: {', '.join(sorted(pending))}")
    return not pending


@contextlib.contextmanager
def running_system(opts: SystemOptions, ready_timeout: float = 120.0, log_level: str = "INFO",
                   out=None, progress: Callable[[str], None] = print) -> Iterator[tuple[Supervisor, Bus, bool]]:
    """Start the system, yield (supervisor, a bus connected to it, ready?), stop it on exit."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    specs = system_specs(opts, endpoint, log_level)
    sup = Supervisor(specs, out=out, cwd=str(REPO))
    sup.start()
    try:
        with Bus.open(ServiceSettings(connect=[endpoint]), "launcher") as bus:
            ready = wait_ready(bus, specs, ready_timeout, progress)
            yield sup, bus, ready
    finally:
        progress("stopping all services")
        sup.stop()


class _Stop(Exception):
    pass


def install_stop_signals() -> threading.Event:
    """SIGINT/SIGTERM set the returned event (the launcher then stops its children)."""
    stop = threading.Event()

    def handler(signum, frame):
        if stop.is_set():
            raise _Stop()  # a second signal: leave at once (children still get stopped)
        stop.set()

    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)
    return stop


def run_up(opts: SystemOptions, ready_timeout: float, log_level: str) -> int:
    stop = install_stop_signals()
    try:
        with running_system(opts, ready_timeout, log_level) as (sup, bus, ready):
            if not ready:
                return 1
            if opts.planner:
                print(f"planner API: http://127.0.0.1:{opts.api_port}/  (status: pf status, goal: pf goal)")
            print("system up; Ctrl-C stops it")
            while not stop.wait(0.5):
                pass
    except _Stop:
        pass
    return 0

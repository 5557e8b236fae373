"""The skeleton of every service: how it starts, declares its keys, reports, counts faults, stops.

A service process is `pf <name>`. `add_service_command` registers it on the `pf` parser (flags
from its settings class, the entry point imported only when it runs); `run_service`
(`services/common/runner.py`) parses the settings, configures logging, opens the bus and calls
the entry ``main(settings, bus)``. Each ``main`` builds one `Service` and hands it to `serve`:

1. ``__init__(settings, bus, ...)`` declares the service's keys (publishers, subscribers,
   queryables) and, through this base class, the stats queryable ``pf/stats/<service>/<instance>``.
2. ``start()`` starts the service's threads (`spawn`), the stats reporter among them.
3. ``run(stop)`` is the main loop, on the main thread, until ``stop`` is set or a signal unwinds
   it (`ServiceExit`); the default only waits.
4. ``stop()`` sets the stop event and joins the threads; ``close()`` releases what ``__init__``
   acquired (the session itself is closed by the runner).

Stats, one scheme for all five: a subclass says what it counts (``counters()``), what it times
(``timings()``, seconds, medians of a recent window) and what it is (``info()``); `stats` adds
``faults.<kind>`` for every fault counted, by the bus (bad messages, handler errors) or by the
service (``self.faults.count(kind, detail)``: logged once per kind, then at powers of ten). The
same Stats answers the queryable and is published every ``stats_period`` seconds (0: on request
only); ``report(stats)`` is a hook for a periodic log line.

Health that tells the truth: the liveliness token says "this service can do its job", so it must
not outlive the ability. `serve` asks ``problems()`` every ``HEALTH_PERIOD_S``; the base reports
every *essential* thread (``spawn(..., essential=True)``: a worker the service cannot do without)
that has ended while the service runs, and a subclass adds its own (the world model: its rollout
worker died or one batch never ends). On the first problem the token is withdrawn at once, the
main loop is stopped, and `serve` raises `Unhealthy`, which the runner turns into the exit status
``EXIT_UNHEALTHY``, so `pf up`'s supervisor and compose's ``restart:`` start the process again.
A main loop that does not unwind within ``UNHEALTHY_EXIT_S`` is not waited for: the process exits.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import os
import threading
from collections.abc import Callable
from typing import Any, ClassVar

from services.common import keys
from services.common.bus import Bus
from services.common.commands import add_command
from services.common.logs import FaultCounter
from services.common.messages import Stats

log = logging.getLogger(__name__)
#: how often `serve` asks a service for its problems (s)
HEALTH_PERIOD_S = 0.5
#: how long an unhealthy service may take to unwind before the process exits anyway (s)
UNHEALTHY_EXIT_S = 10.0
#: exit status of a service that stopped because it could no longer do its job (sysexits.h
#: EX_SOFTWARE): the supervisor restarts it, as any crash
EXIT_UNHEALTHY = 70


class Unhealthy(RuntimeError):
    """The service found it can no longer do its job (``Service.problems``); its token is withdrawn."""


class Service:
    """Base of the five services (see the module docstring for the lifecycle).

    Args:
        bus: the open bus of this process.
        stats_period: seconds between Stats publications (0: only answer the queryable).
    """

    #: the service's name on the bus: pf/stats/<NAME>/<instance>, pf/alive/<NAME>/<instance>
    NAME: ClassVar[str] = ""

    def __init__(self, bus: Bus, stats_period: float = 1.0) -> None:
        if not self.NAME:
            raise TypeError(f"{type(self).__name__} sets no NAME")
        self.bus = bus
        self.faults: FaultCounter = bus.faults
        self.stats_period = float(stats_period)
        self.stats_key = keys.service_stats(self.NAME, bus.instance)
        self._stopping = threading.Event()
        self._threads: list[threading.Thread] = []
        self._essential: list[threading.Thread] = []
        self._stats_pub = bus.publisher(self.stats_key, Stats) if self.stats_period > 0 else None
        bus.queryable(self.stats_key, None, lambda _request, _key: self.stats())

    # --- what a service reports (override) ---------------------------------------------------
    def counters(self) -> dict[str, int]:
        """The service's own counters (faults are added by `stats`)."""
        return {}

    def timings(self) -> dict[str, float]:
        """Named durations in seconds (medians of a recent window)."""
        return {}

    def info(self) -> dict:
        """What the service is: its scene, task, models, state."""
        return {}

    def fault_counters(self) -> list[FaultCounter]:
        """Every FaultCounter whose kinds `stats` reports as ``faults.<kind>`` (default: the bus's)."""
        return [self.faults]

    def report(self, stats: Stats) -> None:
        """Called with each published Stats (a hook for a periodic log line; default nothing)."""

    def problems(self) -> list[str]:
        """Why this service can no longer do its job (empty: it can). The base names each essential
        thread that has ended while the service runs; a subclass adds its own checks (cheap: they run
        every ``HEALTH_PERIOD_S``)."""
        if self._stopping.is_set():
            return []
        return [f"thread {t.name} ended" for t in self._essential if not t.is_alive()]

    # --- the skeleton ----------------------------------------------------------------------------
    def stats(self) -> Stats:
        """This service's Stats: its counters, ``faults.<kind>`` for each fault, timings, info."""
        counters = dict(self.counters())
        for counter in self.fault_counters():
            for kind, n in counter.snapshot().items():
                counters[f"faults.{kind}"] = counters.get(f"faults.{kind}", 0) + n
        return Stats(service=self.NAME, instance=self.bus.instance, counters=counters,
                     timings=dict(self.timings()), info=dict(self.info()))

    def spawn(self, target: Callable[..., None], name: str, *args: Any, essential: bool = False) -> threading.Thread:
        """Start a daemon thread that `stop` joins. ``essential``: the service cannot work without it,
        so its end while the service runs is a problem (``problems``) that stops the process."""
        thread = threading.Thread(target=target, args=args, name=name, daemon=True)
        thread.start()
        self._threads.append(thread)
        if essential:
            self._essential.append(thread)
        return thread

    @property
    def stopping(self) -> threading.Event:
        """Set by `stop`: the service's threads end when it is."""
        return self._stopping

    def start(self) -> None:
        """Start the service's threads; this base starts the stats reporter."""
        if self._stats_pub is not None:
            self.spawn(self._report_loop, f"{self.NAME}-stats")

    def run(self, stop: threading.Event) -> None:
        """The main loop (main thread) until ``stop`` is set; the default only waits."""
        while not stop.wait(0.5):
            pass

    def stop(self) -> None:
        """Set the stop event and join the threads (2 s each at most)."""
        self._stopping.set()
        for thread in self._threads:
            thread.join(timeout=2.0)

    def close(self) -> None:
        """Release what ``__init__`` acquired (default nothing)."""

    def _report_loop(self) -> None:
        while not self._stopping.wait(self.stats_period):
            try:
                stats = self.stats()
                self._stats_pub.put(stats)
                self.report(stats)
            except Exception as exc:  # a reporting bug must not end the service
                self.faults.count(f"stats_failed:{type(exc).__name__}", repr(exc))


def serve(service: Service, stop: threading.Event | None = None) -> None:
    """Start ``service``, run its loop until ``stop`` (or a signal), then stop and close it.

    Raises:
        Unhealthy: ``service.problems()`` named a problem (its token was withdrawn then).
    """
    stop = stop or threading.Event()
    found: list[str] = []
    finished = threading.Event()
    watcher = threading.Thread(target=_watch_health, args=(service, stop, finished, found),
                               name=f"{service.NAME}-health", daemon=True)
    try:
        service.start()
        watcher.start()
        service.run(stop)
    finally:
        stop.set()
        try:
            service.stop()
            service.close()
            log.info("%s stopped; counters: %s", service.NAME, service.stats().counters)
        finally:
            finished.set()
    if found:
        raise Unhealthy("; ".join(found))


def _watch_health(service: Service, stop: threading.Event, finished: threading.Event, found: list[str]) -> None:
    """`serve`'s health watcher: on the first problem, withdraw the token and stop the main loop; if
    `serve` has not unwound ``UNHEALTHY_EXIT_S`` later, end the process."""
    while not stop.wait(HEALTH_PERIOD_S):
        try:
            problems = service.problems()
        except Exception as exc:  # a check that raises is a failed check
            problems = [f"health check failed: {type(exc).__name__}: {exc}"]
        if problems:
            found.extend(problems)
            log.error("%s can no longer do its job: %s; withdrawing its liveliness token and exiting",
                      service.NAME, "; ".join(problems))
            service.bus.withdraw()
            stop.set()
            if finished.wait(UNHEALTHY_EXIT_S):
                return
            log.error("%s did not stop within %.0f s; exiting now", service.NAME, UNHEALTHY_EXIT_S)
            logging.shutdown()
            os._exit(EXIT_UNHEALTHY)


def add_service_command(sub: argparse._SubParsersAction, name: str, settings: str, entry: str, help: str,
                        description: str, announce: bool = True, service: str | None = None,
                        prepare: Callable[[], None] | None = None) -> argparse.ArgumentParser:
    """Register ``pf <name>``: flags from the settings class, ``entry`` run by `run_service`.

    ``service``: the name on the bus when it differs from the command's (``robot_bridge``).

    ``settings`` and ``entry`` are ``"module:attribute"`` paths, imported when the command is
    parsed and run, so that registering every command stays light (no torch, no OpenCV).
    ``announce=False``: the entry declares the liveliness token itself once it can do its job.
    ``prepare`` runs before the entry is imported (e.g. environment for a renderer).
    """
    from services.common.runner import build_parser

    settings_cls = _resolve(settings)
    def run(args: argparse.Namespace) -> int:
        from services.common.runner import run_service

        if prepare is not None:
            prepare()
        return run_service(service or name, settings_cls, _resolve(entry), args=args, announce=announce)

    parser = add_command(sub, name, run, help=help, description=description)
    build_parser(name, settings_cls, parser=parser)
    return parser


def _resolve(path: str) -> Any:
    module, _, attribute = path.partition(":")
    return getattr(importlib.import_module(module), attribute)

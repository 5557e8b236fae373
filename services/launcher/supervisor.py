"""A small process supervisor: start services, prefix their logs, restart crashes, stop cleanly.

Each `ProcessSpec` becomes one child in its own process group (so its children go with it). Its
stdout and stderr are merged and relayed line by line with a coloured `name |` prefix. A child
that exits while the supervisor is running is restarted after a backoff that doubles on each
crash within a minute of its start (1 s, 2 s, 4 s ... capped), and every crash is reported. A child
that exits with ``EXIT_CONFIG`` (78: it cannot start as configured, e.g. its port is taken) is not
restarted, since it would fail the same way: it is reported as fatal and listed by `fatal()`, and
the launcher gives up.
`stop()` sends SIGTERM to every group, waits, then SIGKILLs what is left: no orphans.
A child inherits the supervisor's environment without the secrets of ``SECRET_ENV`` (the planner
API's token); a spec's own ``env`` gives one to the child that needs it.
"""

from __future__ import annotations

import dataclasses
import logging
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from typing import IO

from services.common.runner import EXIT_CONFIG

log = logging.getLogger(__name__)

#: environment variables no child inherits (a spec's ``env`` may still set one for its child)
SECRET_ENV = ("PF_API_TOKEN",)
COLOURS = ("\033[36m", "\033[35m", "\033[33m", "\033[32m", "\033[34m", "\033[91m", "\033[96m", "\033[93m")
RESET = "\033[0m"


@dataclasses.dataclass
class ProcessSpec:
    """One supervised service.

    Attributes:
        name: short name for log prefixes (`sim`, `planner`, ...).
        argv: the command line.
        ready: liveliness key expression that shows the service is up (None: up once started).
        restart: restart when it exits while the system runs.
        env: extra environment variables.
    """

    name: str
    argv: list[str]
    ready: str | None = None
    restart: bool = True
    env: dict[str, str] = dataclasses.field(default_factory=dict)


@dataclasses.dataclass
class _Child:
    spec: ProcessSpec
    colour: str
    proc: subprocess.Popen | None = None
    started_at: float = 0.0
    restarts: int = 0
    backoff: float = 1.0
    next_start: float = 0.0
    pump: threading.Thread | None = None
    fatal: bool = False


class Supervisor:
    """Runs a set of `ProcessSpec`s until `stop()`.

    Args:
        specs: the services, started in order.
        out: where prefixed log lines go (default stdout).
        colour: colour the prefixes (default: when `out` is a terminal).
        max_backoff: the longest wait before a restart, seconds.
        on_line: optional callback `(name, line)` for every relayed line (tests, the demo).
    """

    def __init__(self, specs: list[ProcessSpec], out: IO[str] | None = None, colour: bool | None = None,
                 max_backoff: float = 16.0, on_line: Callable[[str, str], None] | None = None,
                 cwd: str | None = None):
        names = [s.name for s in specs]
        if len(set(names)) != len(names):
            raise ValueError(f"service names must be unique, got {names}")
        self._out = out or sys.stdout
        use_colour = self._out.isatty() if colour is None else colour
        self._children = [
            _Child(s, COLOURS[i % len(COLOURS)] if use_colour else "") for i, s in enumerate(specs)
        ]
        self._width = max((len(n) for n in names), default=4)
        self._max_backoff = max_backoff
        self._on_line = on_line
        self._cwd = cwd
        self._lock = threading.RLock()
        self._running = False
        self._monitor: threading.Thread | None = None
        self.events: list[tuple[float, str, str]] = []  # (time, service, what)

    # --- lifecycle ------------------------------------------------------------------------
    def start(self) -> None:
        self._running = True
        for child in self._children:
            self._spawn(child)
        self._monitor = threading.Thread(target=self._watch, name="supervisor", daemon=True)
        self._monitor.start()

    def stop(self, timeout: float = 5.0) -> None:
        """SIGTERM every child's process group, wait up to `timeout`, then SIGKILL the rest."""
        with self._lock:
            self._running = False
        alive = [c for c in self._children if c.proc is not None and c.proc.poll() is None]
        for child in reversed(alive):
            self._signal(child, signal.SIGTERM)
        deadline = time.monotonic() + timeout
        for child in alive:
            remaining = max(0.0, deadline - time.monotonic())
            try:
                child.proc.wait(remaining)
            except subprocess.TimeoutExpired:
                self._emit(child, f"did not stop within {timeout:.0f} s; killing")
                self._signal(child, signal.SIGKILL)
                child.proc.wait(5)
        for child in self._children:
            if child.proc is not None:
                self._signal(child, signal.SIGKILL)  # stray grandchildren in the group
            if child.pump is not None:
                child.pump.join(2)

    def __enter__(self) -> Supervisor:
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    # --- state ----------------------------------------------------------------------------
    def pids(self) -> dict[str, int | None]:
        return {c.spec.name: (c.proc.pid if c.proc and c.proc.poll() is None else None) for c in self._children}

    def restarts(self) -> dict[str, int]:
        return {c.spec.name: c.restarts for c in self._children}

    def specs(self) -> list[ProcessSpec]:
        return [c.spec for c in self._children]

    def fatal(self) -> list[str]:
        """Names of the children that exited with ``EXIT_CONFIG`` (not restarted)."""
        return [c.spec.name for c in self._children if c.fatal]

    # --- internals ------------------------------------------------------------------------
    def _spawn(self, child: _Child) -> None:
        # PF_SUPERVISOR_PID: the child stops when this process dies, SIGKILL included (runner.follow_parent)
        inherited = {k: v for k, v in os.environ.items() if k not in SECRET_ENV}
        env = {**inherited, "PYTHONUNBUFFERED": "1", "PF_SUPERVISOR_PID": str(os.getpid()), **child.spec.env}
        child.proc = subprocess.Popen(
            child.spec.argv, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
            text=True, bufsize=1, env=env, cwd=self._cwd, start_new_session=True,
        )
        child.started_at = time.monotonic()
        child.pump = threading.Thread(target=self._relay, args=(child, child.proc), daemon=True,
                                      name=f"relay-{child.spec.name}")
        child.pump.start()
        self._event(child, f"started (pid {child.proc.pid})")

    def _relay(self, child: _Child, proc: subprocess.Popen) -> None:
        for line in proc.stdout:
            self._emit(child, line.rstrip("\n"))

    def _emit(self, child: _Child, line: str) -> None:
        name = child.spec.name
        prefix = f"{child.colour}{name:<{self._width}} |{RESET if child.colour else ''}"
        with self._lock:
            self._out.write(f"{prefix} {line}\n")
            self._out.flush()
        if self._on_line is not None:
            self._on_line(name, line)

    def _event(self, child: _Child, what: str) -> None:
        self.events.append((time.time(), child.spec.name, what))
        self._emit(child, f"[supervisor] {what}")

    def _signal(self, child: _Child, sig: int) -> None:
        try:
            os.killpg(child.proc.pid, sig)
        except (ProcessLookupError, PermissionError):
            pass

    def _watch(self) -> None:
        while True:
            with self._lock:
                if not self._running:
                    return
            now = time.monotonic()
            for child in self._children:
                proc = child.proc
                if proc is None or proc.poll() is None:
                    if proc is None and child.next_start and now >= child.next_start:
                        child.next_start = 0.0
                        with self._lock:  # stop() cannot run between the check and the spawn
                            if not self._running:
                                return
                            self._spawn(child)
                        child.restarts += 1
                    continue
                code = proc.returncode
                child.proc = None
                if not child.spec.restart:
                    self._event(child, f"exited with code {code} (not restarted)")
                    continue
                if code == EXIT_CONFIG:
                    child.fatal = True
                    self._event(child, f"cannot start as configured (exit code {code}; see its log above); "
                                       "not restarted")
                    continue
                if now - child.started_at > 60:
                    child.backoff = 1.0  # it had been healthy for a while
                self._event(child, f"crashed with code {code}; restarting in {child.backoff:.0f} s")
                child.next_start = now + child.backoff
                child.backoff = min(child.backoff * 2, self._max_backoff)
            time.sleep(0.1)

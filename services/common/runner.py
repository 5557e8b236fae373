"""The small runner every service uses: settings, logging, the Zenoh session, clean shutdown.

`run_service(name, SettingsCls, main, argv)` parses settings (defaults < file < env < flags),
configures logging once, opens the bus in a `with` block and calls `main(settings, bus)`.
SIGINT and SIGTERM raise `ServiceExit` in the main thread, which unwinds `main` and closes the
session (a callback subscriber would otherwise keep the process alive). If non-daemon threads
are still alive shortly after, the process exits anyway so a stop never takes more than ~1 s;
a second signal exits at once. A process stopped by a signal then leaves without the interpreter's
teardown (everything it owns is closed by then): unloading torch, MuJoCo, OpenCV and Zenoh took
0.5-1.6 s more on two loaded cores, time that `docker compose down` counts against its 10 s grace.

A service that cannot start for a reason only a change of its settings fixes (its HTTP port is
taken) raises `StartError`: the runner logs its message as one line, without a traceback, and
exits with `EXIT_CONFIG` (78, sysexits' EX_CONFIG), which the supervisor of `pf up` does not
restart. A service whose liveliness token must wait until it can do its job (`pf up` reads the
token as "ready") passes ``announce=False`` and calls ``bus.announce()`` itself.
"""

from __future__ import annotations

import argparse
import logging
import os
import signal
import sys
import threading
import time
from collections.abc import Callable
from typing import TypeVar

from services.common.bus import Bus, effective_listen
from services.common.logs import setup_logging
from services.common.service import EXIT_UNHEALTHY, Unhealthy
from services.common.settings import ServiceSettings, add_settings_arguments, settings_from_args

log = logging.getLogger(__name__)
S = TypeVar("S", bound=ServiceSettings)
EXIT_GRACE_S = 0.6
#: exit status of a service that cannot start as configured (sysexits.h EX_CONFIG): restarting
#: it would fail the same way, so the supervisor gives up on it (services/launcher/supervisor.py)
EXIT_CONFIG = 78


class StartError(Exception):
    """The service cannot start as configured; the message says what to change (a flag)."""


class ServiceExit(SystemExit):
    """Raised in the main thread by SIGINT/SIGTERM to unwind a service cleanly."""

    def __init__(self, signum: int):
        super().__init__(0)
        self.signum = signum


def install_signal_handlers() -> None:
    """SIGINT/SIGTERM -> ServiceExit in the main thread; a second signal exits at once."""
    state = {"count": 0}

    def handler(signum, frame):
        state["count"] += 1
        if state["count"] > 1:
            os._exit(128 + signum)
        raise ServiceExit(signum)

    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)


def wait_forever(poll_s: float = 0.5) -> None:
    """Block the main thread until a signal unwinds it."""
    forever = threading.Event()
    while True:
        forever.wait(poll_s)


def build_parser(name: str, settings_cls: type[ServiceSettings], description: str | None = None,
                 parser: argparse.ArgumentParser | None = None) -> argparse.ArgumentParser:
    parser = parser or argparse.ArgumentParser(prog=f"pf {name}", description=description)
    add_settings_arguments(parser, settings_cls)
    return parser


#: set by a supervisor to its own pid: the service stops (SIGTERM) when that process dies, even by
#: SIGKILL, instead of running on as an orphan
PARENT_ENV = "PF_SUPERVISOR_PID"


def follow_parent() -> None:
    """Ask Linux to send SIGTERM to this process when its supervisor (``PF_SUPERVISOR_PID``) dies;
    exit at once if it already has. Elsewhere, or without the variable, nothing."""
    want = os.environ.get(PARENT_ENV)
    if not want or not sys.platform.startswith("linux"):
        return
    import ctypes

    pr_set_pdeathsig = 1
    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(pr_set_pdeathsig, signal.SIGTERM, 0, 0, 0)
    except OSError:
        log.warning("cannot ask to be stopped with the supervisor (prctl failed); an orphan may outlive it")
        return
    if str(os.getppid()) != want:  # the supervisor died before the request: it will not be delivered
        log.error("supervisor %s is gone; stopping", want)
        sys.exit(1)


def run_service(name: str, settings_cls: type[S], main: Callable[[S, Bus], None],
                argv: list[str] | None = None, description: str | None = None,
                args: argparse.Namespace | None = None, announce: bool = True) -> int:
    """Run one service process to completion; returns its exit code.

    0 on a clean stop, 2 for invalid settings, ``EXIT_CONFIG`` when ``main`` raises `StartError`,
    ``EXIT_UNHEALTHY`` when the service found it could no longer do its job (`Unhealthy`), 1 for any
    other failure; a stop by SIGINT/SIGTERM does not return: the process exits 0 at once
    (`_exit_now`). ``announce=False``: ``main`` declares the liveliness token
    (``bus.announce()``) once the service can do its job.
    """
    if args is None:
        args = build_parser(name, settings_cls, description).parse_args(argv)
    try:
        settings = settings_from_args(settings_cls, args)
    except Exception as exc:  # pydantic ValidationError, a bad config file
        print(f"pf {name}: invalid settings: {exc}", file=sys.stderr)
        return 2
    setup_logging(settings.log_level, settings.log_json, name)
    install_signal_handlers()
    follow_parent()
    code = 0
    leave_now = False
    try:
        with Bus.open(settings, service=name, announce=announce) as bus:
            log.info("%s on the bus as %s (mode %s, listen %s, connect %s)", name, bus.instance,
                     settings.mode, effective_listen(settings) or "-", settings.connect or "-")
            main(settings, bus)
    except ServiceExit as exc:
        log.info("%s stopping on %s", name, signal.Signals(exc.signum).name)
        leave_now = True
    except KeyboardInterrupt:
        log.info("%s stopping on interrupt", name)
        leave_now = True
    except StartError as exc:
        log.error("%s cannot start: %s", name, exc)
        code = EXIT_CONFIG
    except Unhealthy as exc:
        log.error("%s stopped: it can no longer do its job (%s)", name, exc)
        code = EXIT_UNHEALTHY
        leave_now = True  # a worker may still be inside torch: leave without the interpreter's teardown
    except Exception:
        log.exception("%s failed", name)
        code = 1
    _exit_soon(code)
    if leave_now:
        _exit_now(code)
    return code


def _exit_now(code: int) -> None:
    """Leave at once, without the interpreter's teardown: flush the logs and the standard streams."""
    logging.shutdown()
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):  # a closed or broken pipe: nothing more can be said there
            pass
    os._exit(code)


def _exit_soon(code: int) -> None:
    """Leave at once if worker threads would keep the interpreter alive past the grace period."""
    deadline = time.monotonic() + EXIT_GRACE_S
    while time.monotonic() < deadline:
        others = [t for t in threading.enumerate() if t is not threading.main_thread() and not t.daemon]
        if not others:
            return
        time.sleep(0.02)
    log.warning("threads still running at exit (%s); exiting anyway",
                ", ".join(t.name for t in others))
    logging.shutdown()
    os._exit(code)

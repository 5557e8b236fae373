"""`pf up`: the whole system as supervised local processes on loopback Zenoh.

A Zenoh router (`pf bus router`) listens on a free `tcp/127.0.0.1` port and is the only
listener; every service is a client of it (multicast scouting off) that logs in as its own
identity from the credentials folder (``services.common.security``: made on first use, the
access control written for this run). The launcher, itself logged in as the operator, waits
until each service's liveliness token shows up, then runs until Ctrl-C / SIGTERM and stops every
process it started. While it is up, the router's endpoint is in the file ``endpoint`` beside the
credentials folder (``services.common.endpoint``; `pf bus endpoint` prints it for scripts).

The planner's API always needs a token for what changes anything (goal, start, stop): ``PF_API_TOKEN``
when given, else the one in ``api-token`` beside the credentials folder (made with mode 0600 on first
use; its path is printed, never the token). Only the planner's process gets it in its environment:
the supervisor takes ``PF_API_TOKEN`` out of what every other child inherits. `pf goal`, `pf status`,
`pf demo` and the benchmarks read the same file (``api_headers``).

World-model replicas (``--worldmodel-replicas N``): N `pf worldmodel` processes serve the model,
supervised as ``worldmodel-1`` ... ``worldmodel-N``, each with its own instance ``<host>-worldmodel<i>``
(its Stats key and liveliness token, which `pf up` waits on one by one); a query reaches one of
them, and one that is killed is restarted by the supervisor while the planner plans on the others
(``PF_ROLLOUT_CHUNKS=N`` in the environment makes the planner split each batch over them too).

A configuration that cannot work stops `pf up` instead of being restarted forever: before starting
anything it checks that the planner's API port can be bound (a clear message naming the port and
``--api-port``), and a service that exits with ``EXIT_CONFIG`` (it cannot start as configured: the
port taken after that check, say) is not restarted by the supervisor, so `pf up` gives up on it
while waiting or while up and exits non-zero.
"""

from __future__ import annotations

import contextlib
import dataclasses
import errno
import logging
import os
import signal
import socket
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

from services.common import keys, security
from services.common.bus import Bus, default_instance
from services.common.endpoint import credentials_path, endpoint_file, ensure_api_token, published, read_api_token
from services.common.runner import EXIT_CONFIG
from services.common.settings import ServiceSettings
from services.launcher.supervisor import ProcessSpec, Supervisor
from services.launcher.system import (REPO, SERVICE_OF_COMMAND, SystemOptions, alive_pattern, pf_argv,
                                      service_commands)

log = logging.getLogger(__name__)
#: the variable that carries the planner API's token (the planner's ``api_token`` setting)
API_TOKEN_ENV = "PF_API_TOKEN"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def port_problem(port: int, host: str = "127.0.0.1") -> str | None:
    """Why a TCP server could not bind ``host:port`` now (None: it can), binding as the planner
    does (SO_REUSEADDR, so a port in TIME_WAIT after a stop is free)."""
    with socket.socket() as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((host, port))
            s.listen(1)
        except OSError as exc:
            return "is in use by another program" if exc.errno == errno.EADDRINUSE else f"cannot be bound ({exc.strerror})"
    return None


def preflight(opts: SystemOptions) -> str | None:
    """What stops ``opts`` from coming up, found before starting anything (None: nothing found)."""
    if opts.planner and opts.api_port:
        why = port_problem(opts.api_port)
        if why:
            return (f"the planner's API port {opts.api_port} on 127.0.0.1 {why}; choose another port with "
                    "--api-port (or run the world alone with --no-planner)")
    return None


def credentials_folder(opts: SystemOptions) -> Path:
    """The absolute credentials folder of ``opts``, made (or completed) if anything is missing."""
    folder = credentials_path(opts.credentials)
    secrets_made = all((folder / f"{i}.secret").is_file() for i in security.IDENTITIES)
    if not (secrets_made and all(p.is_file() for p in security.router_files(folder))):
        made = security.write_credentials(folder)
        log.info("credentials in %s (new passwords for %s)", folder, ", ".join(made) or "nobody")
    return folder


def api_token(opts: SystemOptions) -> tuple[str, str]:
    """(the planner API's token, where it comes from: ``PF_API_TOKEN`` or the token file's path), the
    file made on first use (see the module doc)."""
    given = os.environ.get(API_TOKEN_ENV, "")
    if given:
        return given, API_TOKEN_ENV
    token, path = ensure_api_token(opts.credentials)
    return token, str(path)


def api_headers(opts: SystemOptions) -> dict[str, str]:
    """The HTTP headers that carry the token of the `pf up` of ``opts`` (empty when there is none yet)."""
    token = os.environ.get(API_TOKEN_ENV, "") or read_api_token(opts.credentials)
    return {"Authorization": f"Bearer {token}"} if token else {}


def system_specs(opts: SystemOptions, endpoint: str, log_level: str = "INFO", credentials: Path | None = None,
                 acl: Path | None = None, token: str = "") -> list[ProcessSpec]:
    """The router plus every service of `opts`, wired to `endpoint` as clients; with ``credentials``
    each logs in (the router checks logins and applies ``acl``); ``token``: the planner's API token,
    in the planner's environment only."""
    login = ["--credentials", str(credentials)] if credentials else []
    router = ["bus", "router", "--listen", endpoint, "--log-level", "WARNING", *login]
    if credentials and acl:
        router += ["--acl", str(acl)]
    specs = [ProcessSpec("router", pf_argv(router))]
    for name, args in service_commands(opts).items():
        copies = opts.worldmodel_replicas if name == "worldmodel" else 1
        for spec_name, own, ready in replicas(name, args, copies):
            argv = pf_argv([*args, *own, "--mode", "client", "--connect", endpoint, *login, "--log-level", log_level])
            env = {API_TOKEN_ENV: token} if name == "planner" and token else {}
            specs.append(ProcessSpec(spec_name, argv, ready=ready, env=env))
    return specs


def replicas(name: str, args: list[str], copies: int) -> list[tuple[str, list[str], str]]:
    """(process name, extra flags, liveliness key it is ready at) for each of ``copies`` processes of one
    command: one as it is, or ``<name>-<i>`` with its own instance ``<host>-<name><i>``, waited on by its
    own token."""
    if copies == 1:
        return [(name, [], alive_pattern(args))]
    host = default_instance().rsplit("-", 1)[0]  # `<host>-<pid>` of this launcher, sanitised
    out = []
    for i in range(1, copies + 1):
        instance = f"{host}-{name}{i}"
        out.append((f"{name}-{i}", ["--instance", instance], keys.alive(SERVICE_OF_COMMAND[args[0]], instance)))
    return out


def wait_ready(bus: Bus, specs: list[ProcessSpec], timeout: float,
               progress: Callable[[str], None] = print, alive: Callable[[], bool] = lambda: True,
               fatal: Callable[[], list[str]] = list) -> bool:
    """Wait until every spec's liveliness pattern has a token (a pattern ending in ``*``: any token
    under it; else that very token); False on timeout, when ``alive()`` turns false, or as soon as
    ``fatal()`` names a service that cannot start as configured."""
    pending = {s.name: s.ready for s in specs if s.ready}
    deadline = time.monotonic() + timeout
    while pending and time.monotonic() < deadline and alive():
        failed = fatal()
        if failed:
            progress(f"not ready: {', '.join(failed)} cannot start as configured (see the log above); giving up")
            return False
        tokens = bus.alive()
        for name, pattern in list(pending.items()):
            prefix = pattern.rstrip("*")
            if any(t.startswith(prefix) if prefix != pattern else t == pattern for t in tokens):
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
    credentials = credentials_folder(opts)
    with tempfile.TemporaryDirectory(prefix="pf-up-") as run_dir:
        # this run's access control: the simulator may publish pf/particles/* only without perception
        acl = security.write_acl(Path(run_dir) / "acl.json5", sim_publishes_particles=opts.truth_particles,
                                 ros_key=opts.ros_key)
        token, source = api_token(opts) if opts.planner else ("", "")
        specs = system_specs(opts, endpoint, log_level, credentials, acl, token)
        sup = Supervisor(specs, out=out, cwd=str(REPO))
        progress(f"bus: {endpoint} (a tool logs in with --mode client --connect {endpoint} "
                 f"--credentials {credentials} --identity viewer; `pf bus endpoint` prints it)")
        if opts.ros_topic:
            progress(f"ROS 2: the particles as sensor_msgs/msg/PointCloud2 on {opts.ros_key} (zenoh-bridge-ros2dds "
                     f"-n /{opts.ros_namespace}: the topic {opts.ros_topic}; docs/interop.md)")
        if source:
            progress(f"planner API token: {source} (`pf goal` and `pf status` read it; send it as "
                     "'Authorization: Bearer <token>')")
        sup.start()
        try:
            settings = ServiceSettings(mode="client", connect=[endpoint], credentials=str(credentials),
                                       identity="operator")
            with Bus.open(settings, "launcher") as bus:
                ready = wait_ready(bus, specs, ready_timeout, progress, fatal=sup.fatal)
                with published(endpoint_file(credentials), endpoint) if ready else contextlib.nullcontext():
                    yield sup, bus, ready
        finally:
            progress("stopping all services")
            sup.stop()


class SystemNotReady(ConnectionError):
    """The system a tool started for itself did not come up (its services' log says why)."""


@contextlib.contextmanager
def operator_bus(tool: str, connect: str | None, credentials: str, system: SystemOptions, ready_timeout: float,
                 services_log: Path, log_mode: str = "a") -> Iterator[Bus]:
    """A bus logged in as operator, for a tool that works on a live system (`pf collect`, `pf calibrate`):
    the running system whose router is at ``connect`` (``credentials``: its logins; "" for an open bus),
    or else ``system`` started here, with ``credentials`` (default its own), its services' output in
    ``services_log`` (opened with ``log_mode``), stopped when the block ends.

    Raises:
        SystemNotReady: the system started here was not ready within ``ready_timeout`` seconds.
    """
    if connect:
        settings = ServiceSettings(mode="client", connect=[connect], identity="operator",
                                   credentials=str(credentials_path(credentials)) if credentials else "")
        with Bus.open(settings, tool) as bus:
            yield bus
        return
    system = dataclasses.replace(system, credentials=credentials or system.credentials)
    services_log.parent.mkdir(parents=True, exist_ok=True)
    with open(services_log, log_mode) as out, running_system(system, ready_timeout, out=out) as (_sup, bus, ready):
        if not ready:
            raise SystemNotReady(f"the system did not come up; see {services_log}")
        yield bus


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
    """`pf up`: 0 after Ctrl-C / SIGTERM; ``EXIT_CONFIG`` when the configuration cannot work (the
    API port taken, a service that cannot start as configured); 1 when the system did not come up."""
    problem = preflight(opts)
    if problem:
        print(f"pf up: {problem}", file=sys.stderr)
        return EXIT_CONFIG
    stop = install_stop_signals()
    try:
        with running_system(opts, ready_timeout, log_level) as (sup, bus, ready):
            if not ready:
                return EXIT_CONFIG if sup.fatal() else 1
            if opts.planner:
                print(f"planner API: http://127.0.0.1:{opts.api_port}/  (status: pf status, goal: pf goal)")
            print("system up; Ctrl-C stops it")
            while not stop.wait(0.5):
                if sup.fatal():
                    print(f"pf up: {', '.join(sup.fatal())} cannot start as configured (see the log above); "
                          "stopping", file=sys.stderr)
                    return EXIT_CONFIG
    except _Stop:
        pass
    return 0

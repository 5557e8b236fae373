"""`pf planner --scene S --model M --arm A`: the closed-loop planner service and its HTTP API.

Wires the ``Controller`` to Zenoh: particles from ``pf/particles/<scene>`` (newest only), the
world model over ``pf/worldmodel/<model>/rollout`` (or in process with ``--dynamics local``),
commands to ``pf/robot/<arm>/command``, Plans on ``pf/planner/<scene>/plan``, goals from
``pf/planner/<scene>/goal`` and from the HTTP API (which also publishes them). The control loop
runs in the main thread; uvicorn serves the API on a daemon thread.
"""

from __future__ import annotations

import errno
import logging
import socket
import threading
import time

import numpy as np

from services.common import keys
from services.common.bus import Bus
from services.common.runner import StartError
from services.common.logs import FaultCounter
from services.common.messages import Goal, ParticleSnapshot, Plan, Stats
from services.common.service import Service, serve
from services.planner.app import Readiness, create_app
from services.planner.controller import Controller
from services.planner.step import arms_without_tool
from services.planner.dynamics import Dynamics, LocalDynamics, ZenohDynamics
from services.planner.robot import BridgeLink
from services.planner.settings import PlannerSettings
from services.planner.subset import planning_dynamics

log = logging.getLogger(__name__)


def snapshot_and_age(latest, clock_skew: float) -> tuple[ParticleSnapshot | None, float]:
    """The newest snapshot and its age in seconds: since it arrived here, or since its sender stamped
    it less ``clock_skew`` (the clocks' allowed disagreement), whichever is older. A snapshot that
    waited in a starved process's queue arrives late and looks fresh; its stamp says how old it is."""
    snap, age = latest.get(), latest.age()
    if snap is not None and getattr(snap, "stamp", 0.0):
        age = max(age, time.time() - float(snap.stamp) - clock_skew)
    return snap, age


def goal_problem(goal: Goal, object_ids: list[int] | None) -> str:
    """Why a pose goal cannot be planned for on the current snapshot ('' when it can): an object
    id the snapshot lacks, named with the ids there are. ``object_ids`` None: no snapshot yet, so
    nothing to check against (the controller checks again when it plans)."""
    if goal.points is not None or goal.object_ids is None or object_ids is None:
        return ""
    unknown = sorted({int(i) for i in np.asarray(goal.object_ids)} - set(object_ids))
    if not unknown:
        return ""
    return (f"object {', '.join(map(str, unknown))} is not in the current snapshot; "
            f"objects there: {sorted(object_ids)}")


class CachedCheck:
    """Run an expensive check at most every ``period`` seconds."""

    def __init__(self, check, period: float = 1.0) -> None:
        self.check, self.period = check, period
        self._t, self._value = -1e9, [("not_checked", "not checked yet")]

    def __call__(self):
        if time.monotonic() - self._t > self.period:
            self._value, self._t = self.check(), time.monotonic()
        return self._value


def build(settings: PlannerSettings, bus: Bus):
    """The controller and its app, wired to ``bus``. Returns (controller, app)."""
    if settings.dynamics == "local":
        from services.worldmodel.checkpoint import load_world_model

        dynamics = LocalDynamics(load_world_model(settings.checkpoint, device=settings.device), settings.device)
    else:
        dynamics = ZenohDynamics(bus, settings.model, settings.rollout_return, settings.rollout_timeout,
                                 chunks=settings.rollout_chunks)
    dynamics = planning_dynamics(dynamics, settings.contact_gate, settings.plan_particles)
    latest = bus.subscribe_latest(keys.particles(settings.scene), ParticleSnapshot)
    robot = BridgeLink(bus, settings.arm, settings.command_timeout,
                       state_max_age=max(0.5, settings.loop.snapshot_max_age))
    plans = bus.publisher(keys.planner_plan(settings.scene), Plan)
    controller = Controller(settings.loop, settings.mppi.config(len(settings.arm)), settings.cost, dynamics,
                            lambda: snapshot_and_age(latest, settings.clock_skew), robot, plans.put)

    goal_key = keys.planner_goal(settings.scene)
    own_goals: set[float] = set()

    def on_http_goal(goal: Goal) -> None:
        own_goals.add(goal.stamp)
        controller.set_goal(goal)
        bus.put(goal_key, goal)  # for other observers; our own subscriber skips it by stamp

    def on_bus_goal(goal: Goal, _key: str) -> None:
        if goal.stamp in own_goals:
            own_goals.discard(goal.stamp)
            return
        problem = goal_problem(goal, current_object_ids())
        if problem:  # refused as the HTTP API refuses it: counted (status faults) and logged
            controller.faults.count("goal_refused:unknown_object", f"goal from {goal_key} refused: {problem}")
            return
        controller.set_goal(goal)

    def current_points():
        snap = latest.get()
        return None if snap is None else np.asarray(snap.points)

    def current_object_ids():
        snap = latest.get()
        return None if snap is None else sorted({int(i) for i in np.unique(np.asarray(snap.object_id))})

    bus.subscribe(goal_key, Goal, on_bus_goal)

    readiness = readiness_checks(settings, bus, controller, dynamics, robot, latest)
    app = create_app(settings, controller, readiness, on_goal=on_http_goal, current_points=current_points,
                     current_object_ids=current_object_ids,
                     latest_snapshot=lambda: snapshot_and_age(latest, settings.clock_skew))
    return controller, app


#: a world-model failure stays a readiness reason this long (s) without a newer rollout, or three
#: rollout timeouts when that is longer (a planner that holds retries each period, each retry
#: waiting up to one timeout, so the reason does not flicker off between retries)
MODEL_FAULT_WINDOW_S = 10.0
#: readiness code for each code a failed rollout (``Controller.model_fault``) carries; others: model_error
MODEL_FAULT_CODES = {"no_reply": "model_timeout", "overloaded": "model_overloaded", "too_slow": "planning_too_slow"}


def readiness_checks(settings: PlannerSettings, bus: Bus, controller: Controller, dynamics: Dynamics, robot: BridgeLink,
                     latest) -> Readiness:
    """The checks behind /readyz, with these reason codes:

    - ``session_closed``: the Zenoh session is closed.
    - ``model_unreachable``: the world model does not answer its info query (checked at most once
      a second).
    - ``model_timeout``, ``model_overloaded``, ``model_error``: the newest rollout got no reply in
      ``rollout_timeout``, was refused as overloaded, or failed otherwise; ``planning_too_slow``:
      the newest plan came back after its snapshot passed ``snapshot_max_age``, so it was not
      sent. Each holds until a plan comes back in time, or for ``MODEL_FAULT_WINDOW_S`` (at least
      three rollout timeouts) without a newer rollout.
    - ``robot_state_missing``, ``robot_state_stale``, ``robot_disconnected``: an arm's RobotState
      (``BridgeLink.problems``).
    - ``no_snapshot``, ``snapshot_stale`` (older than ``snapshot_max_age``), ``snapshot_no_tool``
      (no tool points for an arm: perception has no pose for it).
    """
    bound = settings.loop.snapshot_max_age
    window = max(MODEL_FAULT_WINDOW_S, 3 * settings.rollout_timeout)

    def session():
        return [("session_closed", "the Zenoh session is closed")] if bus.session.is_closed() else []

    def answers():
        return [] if dynamics.ping() else [("model_unreachable", f"world model {settings.model} does not answer "
                                                                  "its info query")]
    answers_cached = CachedCheck(answers)

    def model():
        reasons = list(answers_cached())
        fault = controller.model_fault(window)
        if fault is not None:
            code, detail, age = fault
            reasons.append((MODEL_FAULT_CODES.get(code, "model_error"), f"{age:.1f} s ago: {detail}"))
        return reasons

    def snapshot():
        snap, age = snapshot_and_age(latest, settings.clock_skew)
        if snap is None:
            return [("no_snapshot", f"no particle snapshot on scene {settings.scene} yet")]
        if age > bound:
            return [("snapshot_stale", f"newest snapshot {age:.1f} s old (bound {bound:g} s)")]
        missing = arms_without_tool(snap, len(settings.arm))
        if missing:
            return [("snapshot_no_tool", f"snapshot {snap.seq} has no tool points for arm "
                                         f"{', '.join(settings.arm[i] for i in missing)}")]
        return []

    return Readiness(session=session, model=model, robot=robot.problems, snapshot=snapshot)


class PlannerService(Service):
    """The controller, its HTTP API and its Stats (the skeleton: `services.common.service`).

    Args:
        settings: planner settings.
        bus: an open bus (not yet announced: `main` announces once the API serves).
    """

    NAME = "planner"

    def __init__(self, settings: PlannerSettings, bus: Bus) -> None:
        super().__init__(bus, settings.stats_period)
        self.settings = settings
        self.controller, self.app = build(settings, bus)
        self.server = None

    def serve_api(self, sock: socket.socket) -> None:
        """Serve the HTTP API on the bound ``sock`` (from `bind_http`)."""
        self.server = serve_http(self.app, self.settings.http_host, self.settings.http_port, sock)

    def stats(self) -> Stats:
        self._status = self.controller.status()  # one snapshot of the controller for the whole message
        return super().stats()

    def counters(self) -> dict[str, int]:
        return {**self._status.counters, **self.controller.dynamics.counters()}

    def timings(self) -> dict[str, float]:
        status = self._status
        return {k: v for k, v in (("step_latency_s", status.step_latency_s), ("snapshot_age_s", status.snapshot_age_s))
                if v is not None}

    def info(self) -> dict:
        status = self._status
        return {"state": status.state, "reason": status.reason, "iteration": status.iteration, "model": status.model}

    def fault_counters(self) -> list[FaultCounter]:
        return [self.faults, self.controller.faults]

    def run(self, stop: threading.Event) -> None:
        self.controller.run(stop)

    def stop(self) -> None:
        if self.server is not None:
            self.server.should_exit = True
        super().stop()


def bind_http(host: str, port: int) -> socket.socket:
    """A listening TCP socket on ``host:port`` for the HTTP API, bound here (not in uvicorn's
    thread) so that a port in use is a clear `StartError` before the service says it is up.

    Raises:
        StartError: the address cannot be bound (in use, not this machine's, no permission).
    """
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as uvicorn: a restart binds past TIME_WAIT
    try:
        sock.bind((host, port))
        sock.listen(2048)
    except OSError as exc:
        sock.close()
        why = "is in use by another program" if exc.errno == errno.EADDRINUSE else f"cannot be bound ({exc.strerror})"
        raise StartError(f"HTTP API port {port} on {host} {why}; choose another port with --http-port "
                         f"(pf up: --api-port), or --http-port 0 for no HTTP API") from None
    return sock


def serve_http(app, host: str, port: int, sock: socket.socket | None = None):
    """Start uvicorn on a daemon thread; returns the server (set ``should_exit`` to stop it).

    ``sock``: the listening socket from `bind_http` (bound here when not given).

    Raises:
        StartError: the port cannot be bound.
        RuntimeError: uvicorn did not start serving within 10 s.
    """
    import uvicorn

    sock = sock if sock is not None else bind_http(host, port)
    server = uvicorn.Server(uvicorn.Config(app, host=host, port=port, log_level="warning", access_log=False,
                                           lifespan="off"))
    # uvicorn installs no signal handlers off the main thread: the runner keeps SIGINT/SIGTERM.
    thread = threading.Thread(target=server.run, kwargs={"sockets": [sock]}, name="planner-http", daemon=True)
    thread.start()
    deadline = time.monotonic() + 10.0
    while not server.started and thread.is_alive() and time.monotonic() < deadline:
        time.sleep(0.02)
    if not server.started:
        raise RuntimeError(f"HTTP API did not start on {host}:{port}")
    log.info("HTTP API on http://%s:%d", host, port)
    return server


def main(settings: PlannerSettings, bus: Bus) -> None:
    """Entry point of `pf planner` (called by the runner with an open bus, not yet announced).

    The HTTP port is bound first (a port in use fails at once, before a model loads), then the
    controller is built (loading the model with ``--dynamics local``), the API served, and only
    then the liveliness token declared: `pf up` reads it as "the planner can do its job".
    """
    sock = bind_http(settings.http_host, settings.http_port) if settings.http_port else None
    try:
        service = PlannerService(settings, bus)
        if sock is not None:
            service.serve_api(sock)
    except BaseException:
        if sock is not None:
            sock.close()
        raise
    bus.announce()
    serve(service)

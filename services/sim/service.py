"""`pf sim`: the simulated world as a service (SPEC sections 3-5).

Every control period (0.1 s of simulated time, paced by the real-time factor) the loop steps the
world with each arm's queued motion and publishes a ground-truth ParticleSnapshot (source
"sim-truth") on `pf/particles/<scene>` and, with rendering on, a StereoFrame on
`pf/camera/<cam>/stereo`. It serves:

- `pf/sim/<scene>/control`: SimControl -> SimStatus (reset with a seed or a named state, load a
  task, pause, resume, step N periods, set the real-time factor, status). Requests are validated
  on arrival and executed by the loop between periods, which then replies.
- `pf/sim/<scene>/robot/<arm>`: RobotCommand -> RobotState after queueing the command; an empty
  payload reads the state. `ee_delta` moves the tool by its displacement over the next period
  (deltas that arrive within one period add up), `ee_target` approaches a point at `speed`,
  `stop` clears the queue, `gripper` grasps (>= 0.5) or releases a flex vertex.
- `pf/particles/<scene>` as a queryable: the latest snapshot.

Bad requests get SPEC error replies and are counted; the world keeps stepping.
"""

from __future__ import annotations

import collections
import copy
import logging
import queue
import statistics
import threading
import time
import types

import numpy as np
from services.common import keys
from services.common.bus import Bus, PendingQuery
from services.common.codec import WireError
from services.common.service import Service, serve
from services.common.messages import (
    ParticleSnapshot,
    RobotCommand,
    RobotState,
    SimControl,
    SimStatus,
    StereoFrame,
)
from services.common.tasks import TASKS
from services.sim.settings import SimSettings
from services.sim.simulator import NAMED_STATES, Simulator
from services.sim.world import CONTROL_PERIOD

log = logging.getLogger(__name__)

#: the loop's first seconds, while the other services of `pf up` start on the same cores: running
#: late then is routine (INFO); late after them, it is a warning
STARTUP_GRACE_S = 15.0


class Lateness:
    """Control periods the loop ran late, logged by how routine they are.

    Late within ``grace_s`` of ``start()``: INFO, once. Late after that (it persists): WARNING on
    the first such period and every 100th. ``count`` holds every late period.
    """

    def __init__(self, grace_s: float = STARTUP_GRACE_S, clock=time.monotonic) -> None:
        self.grace_s, self._clock = grace_s, clock
        self._t0 = clock()
        self.count = 0
        self.at_start = 0
        self.persisting = 0

    def start(self) -> None:
        self._t0 = self._clock()

    def late(self, rate: float) -> None:
        """One more period late at real-time factor ``rate``."""
        self.count += 1
        if self._clock() - self._t0 < self.grace_s:
            self.at_start += 1
            if self.at_start == 1:
                log.info("simulation is slower than real-time factor %.2f while the system starts (routine; "
                         "a warning if it lasts past the first %g s)", rate, self.grace_s)
            return
        self.persisting += 1
        if self.persisting == 1 or self.persisting % 100 == 0:
            log.warning("simulation is slower than real-time factor %.2f (%d periods late)", rate, self.count)


class SimService(Service):
    """The loop and the handlers around one Simulator (the skeleton: `services.common.service`).

    Args:
        settings: service settings.
        bus: an open Bus.
    """

    NAME = "sim"

    def __init__(self, settings: SimSettings, bus: Bus):
        super().__init__(bus, settings.stats_period)
        self.settings = settings
        self.lock = threading.RLock()
        self.sim = Simulator(settings.task, settings.seed, settings.max_step, board=settings.calibration_board,
                             layout=settings.layout)
        self.paused = settings.paused
        self.rate = settings.real_time_factor
        self.controls: queue.Queue[PendingQuery] = queue.Queue(maxsize=64)
        self.seq = 0
        self.lateness = Lateness()
        self.latest: ParticleSnapshot | None = None
        self.render = settings.render
        self._frame_ready = threading.Condition(self.lock)
        self._to_render: tuple | None = None   # (seq, model, data copy, spec) of the newest period
        self.rendered = 0
        self.step_s: collections.deque[float] = collections.deque(maxlen=100)
        self.render_s: collections.deque[float] = collections.deque(maxlen=20)
        scene = settings.scene
        # Ground truth always goes to <scene>_truth (evaluation, the demo's judge); it also goes
        # to <scene> itself, and answers its latest-snapshot queries, only with publish_truth (else
        # perception owns that key).
        self.pub_particles = bus.publisher(keys.particles(scene), ParticleSnapshot) if settings.publish_truth else None
        self.pub_truth = bus.publisher(keys.particles_truth(scene), ParticleSnapshot)
        self.pub_ros = None
        if settings.ros_topic and settings.publish_truth:  # what goes to <scene>, also for ROS 2
            from services.common.ros2 import RosCloudPublisher

            self.pub_ros = RosCloudPublisher(bus, settings.ros_topic, settings.ros_namespace)
        self.pub_stereo = bus.publisher(keys.camera_stereo(settings.cam), StereoFrame) if self.render else None
        bus.queryable_deferred(keys.sim_control(scene), SimControl, self._on_control)
        if settings.publish_truth:
            bus.queryable(keys.particles(scene), None, self._on_latest)
        bus.queryable(keys.particles_truth(scene), None, self._on_latest)
        self._arm_queryables: set[str] = set()
        self._declare_arms()

    def _declare_arms(self) -> None:
        for arm in ("left", "right"):
            if arm not in self._arm_queryables:
                self.bus.queryable(keys.sim_robot(self.settings.scene, arm), RobotCommand,
                                   lambda req, key, arm=arm: self._on_robot(arm, req), allow_empty=True)
                self._arm_queryables.add(arm)

    # -- handlers (Zenoh threads) ------------------------------------------------------------------------------
    def _on_control(self, pending: PendingQuery) -> None:
        req: SimControl = pending.request
        if req.command in ("reset", "load"):
            if req.task is not None and req.task not in TASKS:
                raise WireError("bad_request", f"unknown task {req.task!r}; known: {', '.join(TASKS)}")
            if req.state is not None and req.state not in NAMED_STATES:
                raise WireError("bad_request", f"unknown state {req.state!r}; known: {', '.join(NAMED_STATES)}")
        if req.command == "step" and req.steps > 1000:
            raise WireError("bad_request", f"steps must be <= 1000, got {req.steps}")
        try:
            self.controls.put_nowait(pending)
        except queue.Full:
            raise WireError("overloaded", "too many control requests waiting") from None

    def _on_robot(self, arm: str, req: RobotCommand | None) -> RobotState:
        with self.lock:
            try:
                if req is not None:
                    self.sim.command(arm, req.kind, req.value, req.speed)
                return self._robot_state(arm)
            except ValueError as exc:
                raise WireError("bad_request", str(exc)) from None

    def _on_latest(self, req, key: str) -> ParticleSnapshot:
        snap = self.latest
        if snap is None:
            raise WireError("not_ready", "no snapshot yet")
        return snap

    # -- messages ----------------------------------------------------------------------------------------------
    def _robot_state(self, arm: str) -> RobotState:
        i = self.sim.arm_index(arm)
        mode = "paused" if self.paused else ("moving" if self.sim.moving(i) else "idle")
        return RobotState(arm=arm, joints=np.zeros(6, np.float32), ee_pose=self.sim.world.ee_pose()[i].astype(np.float32),
                          gripper=self.sim.gripper(i), mode=mode, error=0, connected=True, stamp=time.time())

    def counters(self) -> dict[str, int]:
        return {"frames": self.sim.frame, "snapshots": self.seq, "stereo_frames": self.rendered, "behind": self.behind}

    def timings(self) -> dict[str, float]:
        """Medians: step = one control period of physics, render = one stereo pair."""
        timings = {"step": statistics.median(self.step_s) if self.step_s else 0.0}
        if self.render_s:
            timings["render"] = statistics.median(self.render_s)
        return timings

    def info(self) -> dict:
        return {"task": self.sim.task, "scene": self.settings.scene, "paused": self.paused}

    def _status(self) -> SimStatus:
        w = self.sim.world
        return SimStatus(scene=self.settings.scene, task=self.sim.task, frame=self.sim.frame, sim_time=self.sim.sim_time,
                         paused=self.paused, real_time_factor=self.rate, seed=self.sim.seed, arms=self.sim.arms,
                         info={"state": self.sim.state_name, "particles": int(len(w.material)),
                               "objects": w.spec.objects, "behind": self.behind, "named_states": list(NAMED_STATES),
                               "stereo_frames": self.rendered},
                         stamp=time.time())

    def _snapshot(self) -> ParticleSnapshot:
        return self.sim.snapshot(self.settings.scene, seq=self.seq, stamp=time.time())

    def publish(self) -> None:
        """Publish the current state; with rendering on, hand a copy of it to the render thread."""
        with self.lock:
            snap = self._snapshot()
            if self.render:
                w = self.sim.world
                self._to_render = (self.seq, w.model, copy.copy(w.data), w.spec)
                self._frame_ready.notify()
        self.latest = snap
        if self.pub_particles is not None:
            self.pub_particles.put(snap)
        if self.pub_ros is not None:
            self.pub_ros.put(snap)
        self.pub_truth.put(snap)
        self.seq += 1

    def start(self) -> None:
        super().start()
        if self.render:
            self.spawn(self.render_loop, "render", self.stopping)

    def render_loop(self, stop: threading.Event) -> None:
        """Render and publish the newest period's stereo pair, as fast as rendering allows.

        Software rendering (EGL on a CPU) takes a few hundred ms per pair, so it runs beside the
        physics, which keeps its 10 Hz; a frame's `seq` is the snapshot `seq` it shows.
        """
        from services.sim.render import BASELINE, StereoRenderer, camera_pose
        renderer = StereoRenderer(self.settings.width, self.settings.height)  # GL context of this thread
        try:
            while not stop.is_set():
                with self.lock:
                    if self._to_render is None:
                        self._frame_ready.wait(0.1)
                    job, self._to_render = self._to_render, None
                if job is None:
                    continue
                seq, model, data, spec = job
                t0 = time.perf_counter()
                f = renderer.render(types.SimpleNamespace(model=model, data=data, spec=spec))
                self.render_s.append(time.perf_counter() - t0)
                self.pub_stereo.put(StereoFrame(
                    seq=seq, cam=self.settings.cam, left=f["left"], right=f["right"], K=renderer.K.astype(np.float64),
                    baseline=BASELINE, T_base_cam=camera_pose(0), depth=f["depth"], segmentation=f["segmentation"]))
                self.rendered += 1
        except Exception:
            self.bus.faults.count("render_failed", "the render thread stopped")
            log.exception("rendering failed; stereo frames stop, the simulation goes on")
        finally:
            renderer.close()

    # -- loop (main thread) ------------------------------------------------------------------------------------
    def _execute(self, pending: PendingQuery) -> None:
        req: SimControl = pending.request
        try:
            with self.lock:
                if req.command == "reset":
                    self.sim.reset(req.seed, req.state)
                elif req.command == "load":
                    self.sim.load(req.task, self.sim.seed if req.seed is None else req.seed, req.state)
                elif req.command == "pause":
                    self.paused = True
                elif req.command == "resume":
                    self.paused = False
                elif req.command == "rate":
                    self.rate = float(req.real_time_factor)
            if req.command in ("reset", "load"):
                self.publish()
            if req.command == "step":
                for _ in range(req.steps):
                    with self.lock:
                        self.sim.step()
                    self.publish()
            with self.lock:
                status = self._status()
        except ValueError as exc:
            self.bus.faults.count("request_bad_request:control", str(exc))
            pending.reply_error("bad_request", str(exc))
            return
        except Exception as exc:  # a simulation fault: say so, keep serving
            self.bus.faults.count(f"control_error:{type(exc).__name__}", repr(exc))
            log.exception("control %s failed", req.command)
            pending.reply_error("internal", f"{type(exc).__name__}: {exc}")
            return
        pending.reply(status)

    @property
    def behind(self) -> int:
        """Control periods the loop ran late so far."""
        return self.lateness.count

    def run(self, stop: threading.Event) -> None:
        """Step and publish every period until ``stop`` is set."""
        self.lateness.start()
        self.publish()
        next_t = time.monotonic()
        while not stop.is_set():
            while True:
                try:
                    self._execute(self.controls.get_nowait())
                except queue.Empty:
                    break
                next_t = time.monotonic()
            if self.paused:
                try:
                    self._execute(self.controls.get(timeout=0.02))
                except queue.Empty:
                    pass
                next_t = time.monotonic()
                continue
            now = time.monotonic()
            if now < next_t:
                try:  # sleep until the next period, but serve a control request at once
                    self._execute(self.controls.get(timeout=next_t - now))
                    continue
                except queue.Empty:
                    pass
            t0 = time.perf_counter()
            with self.lock:
                self.sim.step()
            self.step_s.append(time.perf_counter() - t0)
            self.publish()
            next_t += CONTROL_PERIOD / self.rate
            if time.monotonic() > next_t + CONTROL_PERIOD:
                self.lateness.late(self.rate)  # slower than the requested rate: run as fast as we can
                next_t = time.monotonic()


def main(settings: SimSettings, bus: Bus) -> None:
    service = SimService(settings, bus)
    log.info("sim %s on scene %s: arms %s%s", settings.task, settings.scene, service.sim.arms,
             ", rendering" if service.render else "")
    serve(service)

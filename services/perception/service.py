"""`pf perception`: stereo frames in, ParticleSnapshot out on `pf/particles/<scene>`.

Threads: the source (a Zenoh subscriber for `sim`, a reader thread for `replay` / `zed`) only
drops each frame into a one-slot mailbox; one worker takes the newest frame, runs the pipeline
and publishes. A frame replaced in the mailbox before the worker took it is counted as
`dropped_stale`: the service always works on the newest frame and never queues. The newest
snapshot is also served as a queryable on the same key; counters and median stage timings go
to `pf/stats/perception/<instance>` and the log.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import Counter, deque
import numpy as np
from services.common import keys
from services.common.bus import Bus
from services.common.codec import WireError
from services.common.messages import ObjectInfo, ParticleSnapshot, StereoFrame, Stats
from services.common.service import Service, serve
from services.perception.config import PerceptionConfig, load_config
from services.perception.outliers import preload
from services.perception.pipeline import STAGES, PerceptionResult, Pipeline
from services.perception.rectify import FrameSizeError
from services.perception.settings import PerceptionSettings
from services.perception.tools import ToolTracker
from services.perception.sources import (BadFrame, Frame, ReplaySource, ZedUvcSource, frame_from_stereo,
                                         load_extrinsics)

log = logging.getLogger(__name__)

#: an arm's tool points may wait this long (s) from the service's start for its first RobotState
#: (the robot bridge of `pf up` starts beside perception): left out then is routine (INFO once);
#: after that, or once its state had come and then went stale, it is a fault (WARNING, counted)
TOOL_STARTUP_GRACE_S = 30.0


class FrameMailbox:
    """One slot holding the newest frame; replacing an untaken frame counts it as stale."""

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self._frame: Frame | None = None
        self.dropped = 0
        self.received = 0

    def put(self, frame: Frame) -> None:
        with self._cond:
            if self._frame is not None:
                self.dropped += 1
            self._frame = frame
            self.received += 1
            self._cond.notify()

    def take(self, timeout: float) -> Frame | None:
        """The newest frame (emptying the slot), or None after `timeout` seconds."""
        with self._cond:
            if self._frame is None:
                self._cond.wait(timeout)
            frame, self._frame = self._frame, None
            return frame


class PerceptionService(Service):
    """The service's state and threads (the skeleton: `services.common.service`).

    Args:
        settings: service settings.
        config: the pipeline configuration.
        bus: an open bus.
    """

    NAME = "perception"

    def __init__(self, settings: PerceptionSettings, config: PerceptionConfig, bus: Bus):
        super().__init__(bus, settings.stats_period)
        self.settings = settings
        self.config = config
        self.pipeline = Pipeline(config)
        self.mailbox = FrameMailbox()
        self.counts: Counter[str] = Counter()
        self.durations: dict[str, deque] = {s: deque(maxlen=50) for s in (*STAGES, "total", "latency")}
        self.latest: ParticleSnapshot | None = None
        self._lock = threading.Lock()
        self.key = keys.particles(settings.scene)
        self.publisher = bus.publisher(self.key, ParticleSnapshot)
        self.pub_ros = None
        if settings.ros_topic:
            from services.common.ros2 import RosCloudPublisher

            self.pub_ros = RosCloudPublisher(bus, settings.ros_topic, settings.ros_namespace)
        bus.queryable(self.key, None, self._on_query)
        self._last_report = (0, time.monotonic())  # (published, when) at the last stats log line
        self.source: ReplaySource | ZedUvcSource | None = None
        self.tools = ToolTracker(bus, config.tools) if config.tools else None
        self.tool_grace_s = TOOL_STARTUP_GRACE_S
        self._started = time.monotonic()
        self._tool_seen: set[str] = set()     # arms whose tool points have been placed at least once
        self._tool_waiting: set[str] = set()  # arms whose routine wait at start-up was logged

    # --- inputs ---------------------------------------------------------------------------
    def on_stereo(self, msg: StereoFrame, key: str) -> None:
        """Subscriber callback: convert and drop into the mailbox (never blocks on compute)."""
        try:
            self.mailbox.put(frame_from_stereo(msg))
        except BadFrame as exc:
            self.bad_frame(exc)

    def bad_frame(self, exc: BadFrame) -> None:
        """Count a frame that could not be used, logged once per kind."""
        with self._lock:
            self.counts["bad_frames"] += 1
            self.counts[f"bad_frame:{exc.kind}"] += 1
        self.faults.count(f"bad_frame:{exc.kind}", exc.message)

    def run_source(self, frames) -> None:
        """Reader thread body for replay / zed sources."""
        try:
            for item in frames:
                if self.stopping.is_set():
                    return
                if isinstance(item, BadFrame):
                    self.bad_frame(item)
                else:
                    self.mailbox.put(item)
            log.info("source ended after %d frames", self.mailbox.received)
        except Exception:
            log.exception("frame source failed")
            with self._lock:
                self.counts["source_errors"] += 1

    # --- work -----------------------------------------------------------------------------
    def process(self, frame: Frame) -> ParticleSnapshot | None:
        """Perceive one frame and publish its snapshot; None when the frame is bad."""
        try:
            result = self.pipeline(frame.left, frame.right, frame.calib, frame.segmentation)
        except FrameSizeError as exc:
            self.bad_frame(BadFrame("wrong_size", f"frame {frame.seq}: {exc}"))
            return None
        except ValueError as exc:  # e.g. sim masks asked of a source without segmentation
            self.bad_frame(BadFrame("unusable", f"frame {frame.seq}: {exc}"))
            return None
        if result.all_absent:
            self.bad_frame(BadFrame("empty_masks", f"frame {frame.seq}: no configured object was seen"))
        snapshot = self.snapshot(frame, result)
        self.publisher.put(snapshot)
        if self.pub_ros is not None:
            self.pub_ros.put(snapshot)
        with self._lock:
            self.latest = snapshot
            self.counts["published"] += 1
            for stage, seconds in result.timings.items():
                self.durations[stage].append(seconds)
            self.durations["latency"].append(max(0.0, time.time() - frame.stamp))
            for obj in result.objects:
                if not obj.present:
                    self.counts[f"absent:{obj.name}"] += 1
        return snapshot

    def snapshot(self, frame: Frame, result: PerceptionResult) -> ParticleSnapshot:
        points, material, object_id = result.concatenated()
        objects = [ObjectInfo(id=o.id, name=o.name, material=o.material, present=o.present)
                   for o in result.objects]
        ee_points, ee_arm = np.zeros((0, 3), np.float32), None
        if self.tools is not None:
            ee_points, ee_arm, left_out = self.tools.points()
            self._tool_seen.update(t.arm for t in self.tools.tools if t.arm not in left_out)
            for arm in left_out:
                self.tool_left_out(arm)
        return ParticleSnapshot(seq=frame.seq, scene=self.settings.scene, points=points, material=material,
                                object_id=object_id, objects=objects, ee_points=ee_points, ee_arm=ee_arm,
                                source="replay" if self.settings.source == "replay" else "perception",
                                stamp=frame.stamp)

    def tool_left_out(self, arm: str) -> None:
        """Count a snapshot without ``arm``'s tool points; a warning unless it is the start-up wait.

        Before the arm's first RobotState and within ``tool_grace_s`` of the start, the bridge is
        still starting: counted as ``tool_waiting:<arm>`` and logged at INFO once. Otherwise
        (no state past the grace, or a state that went stale) it is ``tool_pose_missing:<arm>``,
        a fault logged at WARNING (once, then at powers of ten).
        """
        if arm not in self._tool_seen and time.monotonic() - self._started < self.tool_grace_s:
            with self._lock:
                self.counts[f"tool_waiting:{arm}"] += 1
            if arm not in self._tool_waiting:
                self._tool_waiting.add(arm)
                log.info("tool points of arm %s wait for its first RobotState (routine while the robot bridge "
                         "starts; a warning if none comes within %g s)", arm, self.tool_grace_s)
            return
        with self._lock:
            self.counts[f"tool_pose_missing:{arm}"] += 1
        self.faults.count(f"tool_pose_missing:{arm}", f"no fresh RobotState for arm {arm}")

    def worker(self) -> None:
        while not self.stopping.is_set():
            frame = self.mailbox.take(timeout=0.2)
            if frame is None:
                continue
            try:
                self.process(frame)
            except Exception as exc:  # a bug on one frame must not stop the service
                with self._lock:
                    self.counts["pipeline_errors"] += 1
                self.faults.count(f"pipeline_error:{type(exc).__name__}", repr(exc))
                log.debug("pipeline failed", exc_info=True)

    def _on_query(self, request, key: str) -> ParticleSnapshot:
        with self._lock:
            latest = self.latest
        if latest is None:
            raise WireError("not_ready", f"no snapshot on {self.key} yet")
        return latest

    # --- reporting ------------------------------------------------------------------------
    def counters(self) -> dict[str, int]:
        with self._lock:
            counts = dict(self.counts)
        return {**counts, "received": self.mailbox.received, "dropped_stale": self.mailbox.dropped}

    def timings(self) -> dict[str, float]:
        with self._lock:
            return {k: float(np.median(v)) for k, v in self.durations.items() if v}

    def info(self) -> dict:
        return {"scene": self.settings.scene, "source": self.settings.source,
                "objects": [o.name for o in self.config.objects]}

    def report(self, stats: Stats) -> None:
        """One log line per stats period: rate, counts and median stage timings."""
        published, now = stats.counters.get("published", 0), time.monotonic()
        last_published, last_t = self._last_report
        self._last_report = (published, now)
        hz = (published - last_published) / max(now - last_t, 1e-9)
        stages = " ".join(f"{s}={stats.timings[s] * 1e3:.1f}" for s in (*STAGES, "total") if s in stats.timings)
        log.info("%.1f Hz, %d published, %d stale dropped, %d bad; median ms: %s", hz, published,
                 stats.counters["dropped_stale"], stats.counters.get("bad_frames", 0), stages or "-")

    # --- lifecycle --------------------------------------------------------------------------
    def attach_source(self, source: ReplaySource | ZedUvcSource) -> None:
        """Read frames from ``source`` (replay, zed) once started; closed with the service."""
        self.source = source

    def start(self) -> None:
        super().start()
        if self.config.filters.stat_neighbors:
            self.spawn(preload, "perception-preload")  # open3d, for the statistical filter
        self.spawn(self.worker, "perception-worker", essential=True)
        if self.source is not None:
            self.start_source(self.source.frames())

    def start_source(self, frames) -> None:
        self.spawn(self.run_source, "perception-source", frames)

    def close(self) -> None:
        if isinstance(self.source, ZedUvcSource):
            self.source.close()


def build_config(settings: PerceptionSettings) -> PerceptionConfig:
    """The pipeline config from `--objects`, with `--masks` applied."""
    if not settings.objects:
        raise ValueError("--objects FILE (perception config YAML) is required")
    config = load_config(settings.objects)
    if settings.masks:
        data = config.to_dict()
        data["masks"] = settings.masks
        config = PerceptionConfig.from_dict(data)
    return config


def main(settings: PerceptionSettings, bus: Bus) -> None:
    """Run the perception service until a signal stops it."""
    service = PerceptionService(settings, build_config(settings), bus)
    if settings.source == "sim":
        bus.subscribe(keys.camera_stereo(settings.cam), StereoFrame, service.on_stereo)
        log.info("perceiving %s -> %s", keys.camera_stereo(settings.cam), service.key)
        serve(service)
        return
    if settings.source == "replay":
        source = ReplaySource(settings.replay, rate=settings.rate, loop=settings.loop)
        log.info("replaying %d frames from %s -> %s", len(source), settings.replay, service.key)
    else:
        device: int | str = int(settings.device) if settings.device.isdigit() else settings.device
        T = load_extrinsics(settings.extrinsics) if settings.extrinsics else None
        source = ZedUvcSource(device, settings.calibration or None, T)
        log.info("reading ZED UVC %s -> %s", settings.device, service.key)
    service.attach_source(source)
    serve(service)

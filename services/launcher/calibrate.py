"""`pf calibrate`: the camera pose ``T_base_cam`` by hand-eye calibration, the arm moving itself.

A ChArUco board (`services.common.charuco`) rides on the tool; the camera is fixed (eye-to-hand).
`pf calibrate` moves the arm through ``views`` poses around ``centre``: positions within ``spread``
of it and the tool turned up to ``turn`` about each axis, drawn from ``seed``. Every move goes
through the robot bridge as ``ee_delta`` steps (a displacement and a turn) under its step and turn limits, so the fence and the
watchdog stay in force. At each pose it reads the arm's RobotState and a stereo frame taken after
the arm stopped, and finds the board in the left image. `services.perception.handeye` then solves
for the camera pose and reports the residual. The result goes to ``extrinsics.yaml`` for
`pf perception --extrinsics`. When the frames carry the camera's true pose (the simulator's do),
the error against it is reported too.

Images: the system's ``pf/camera/<cam>/stereo`` (the simulator's), or on a rig a ZED-2i read directly
over UVC (``--zed DEVICE --zed-calibration SN<serial>.conf``; stop perception first, it holds the camera).
"""

from __future__ import annotations

import dataclasses
import logging
import math
import threading
import time
from pathlib import Path

import cv2
import numpy as np

from services.common import keys
from services.common.bus import Bus, NoReply, RemoteError
from services.common.codec import WireError
from services.common.messages import CommandAck, RobotCommand, RobotState, StereoFrame
from services.perception import handeye

log = logging.getLogger(__name__)

#: per command, under the bridge's default --max-step (3 cm) and --max-turn (0.2 rad)
STEP_M = 0.02
TURN_RAD = 0.15
CONTROL_PERIOD = 0.1


class CalibrateError(RuntimeError):
    """The calibration could not be made (no frames, the bridge refusing, the board not seen)."""


@dataclasses.dataclass
class CalibrateOptions:
    """What `pf calibrate` does (see the module docstring).

    Attributes:
        out: the extrinsics.yaml to write.
        views: poses to visit.
        centre: (3,) where the poses are drawn around, base frame, m.
        spread: positions within this of ``centre`` on x and y (half of it on z), m.
        turn: the tool turned up to this about each axis, degrees.
        seed: the poses' seed.
        arm: the arm that carries the board.
        cam: the camera name (``pf/camera/<cam>/stereo``).
        settle: seconds after the arm stops before a frame may be used.
        timeout: seconds to wait for a frame or an ack.
        min_views: views with the board found needed to solve.
    """

    out: str = "config/extrinsics.yaml"
    views: int = 12
    centre: tuple[float, float, float] = (0.42, 0.0, 0.12)
    spread: float = 0.05
    turn: float = 20.0
    seed: int = 0
    arm: str = "left"
    cam: str = "zed"
    settle: float = 0.3
    timeout: float = 20.0
    min_views: int = 6

    def __post_init__(self) -> None:
        if self.views < 3 or self.min_views < 3 or self.min_views > self.views:
            raise ValueError(f"need views >= min_views >= 3, got views {self.views}, min_views {self.min_views}")
        if not 5.0 <= self.turn <= 45.0:
            raise ValueError(f"turn must be 5-45 degrees (rotations make the calibration), got {self.turn}")

    def poses(self) -> list[np.ndarray]:
        """The (4, 4) tool poses to visit: the tool's rest orientation turned about x, y and z."""
        rng = np.random.default_rng(self.seed)
        out = []
        for _ in range(self.views):
            offset = rng.uniform(-self.spread, self.spread, 3) * np.array([1.0, 1.0, 0.5])
            rotvec = np.radians(rng.uniform(-self.turn, self.turn, 3))
            out.append(handeye.rigid(cv2.Rodrigues(rotvec)[0], np.asarray(self.centre) + offset))
        return out


class Arm:
    """The board-carrying arm through its robot bridge: ``ee_delta`` steps with turns, its RobotState."""

    def __init__(self, bus: Bus, arm: str, timeout: float) -> None:
        self.bus, self.arm, self.timeout = bus, arm, timeout
        self.latest = bus.subscribe_latest(keys.robot_state(arm), RobotState)
        self._seq = 0

    def pose(self) -> np.ndarray:
        """(4, 4) the tool in the base frame now."""
        state = self.latest.wait(self.timeout)
        if state is None:
            raise CalibrateError(f"no RobotState from arm {self.arm}: is its robot bridge running?")
        return handeye.pose_matrix(state.ee_pose)

    def move_to(self, target: np.ndarray) -> None:
        """Go to ``target`` (4, 4) in steps the bridge takes: <= STEP_M and <= TURN_RAD each.

        Each step is an ``ee_delta`` of a displacement and a base-frame rotation vector about the
        tool's origin: relative, so it means the same whatever frame a backend reports its tool in.
        """
        start = self.pose()
        rotvec = cv2.Rodrigues(target[:3, :3] @ start[:3, :3].T)[0].ravel()  # the turn, in the base frame
        move = target[:3, 3] - start[:3, 3]
        n = max(1, math.ceil(np.linalg.norm(move) / STEP_M), math.ceil(np.linalg.norm(rotvec) / TURN_RAD))
        for _ in range(n):
            self._send(np.concatenate([move / n, rotvec / n]))
            time.sleep(CONTROL_PERIOD)

    def _send(self, value: np.ndarray) -> None:
        self._seq += 1
        try:
            ack = self.bus.query(keys.robot_command(self.arm), RobotCommand(kind="ee_delta", value=value, seq=self._seq),
                                 CommandAck, timeout=self.timeout)
        except (NoReply, RemoteError, WireError) as exc:
            raise CalibrateError(f"robot bridge of arm {self.arm}: {exc}") from None
        if not ack.accepted:
            raise CalibrateError(f"the bridge refused a calibration move ({ack.reason}); choose a --centre, --spread "
                                 "or --turn inside its limits")


@dataclasses.dataclass
class Image:
    """A left image to find the board in: its intrinsics and distortion, and the camera's true pose
    when the source knows it (the simulator)."""

    left: np.ndarray
    K: np.ndarray
    dist: np.ndarray | None = None
    T_true: np.ndarray | None = None


class Frames:
    """Images of one camera as they arrive; `after` waits for one taken after a moment.

    ``put`` is called by the source: the bus (`BusFrames`) or a ZED read directly (`ZedFrames`).
    """

    def __init__(self, name: str) -> None:
        self._cond = threading.Condition()
        self._images: list[tuple[float, Image]] = []
        self.name = name

    def put(self, image: Image) -> None:
        with self._cond:
            self._images = [*self._images[-3:], (time.monotonic(), image)]
            self._cond.notify_all()

    def after(self, t: float, timeout: float) -> Image:
        """The second image to arrive after monotonic time ``t``: the first may show the world before
        it (a renderer takes the newest state when it starts a frame, a camera exposes before it sends)."""
        with self._cond:
            ok = self._cond.wait_for(lambda: sum(at > t for at, _ in self._images) >= 2, timeout)
            if not ok:
                raise CalibrateError(f"no images from {self.name} within {timeout:g} s")
            return [image for at, image in self._images if at > t][1]

    def close(self) -> None:
        """Stop the source (default nothing)."""


class BusFrames(Frames):
    """StereoFrames on ``pf/camera/<cam>/stereo`` (the simulator's, or a rig that publishes its camera)."""

    def __init__(self, bus: Bus, cam: str) -> None:
        super().__init__(keys.camera_stereo(cam))
        bus.subscribe(self.name, StereoFrame, self._on_frame)

    def _on_frame(self, frame: StereoFrame, _key: str) -> None:
        simulated = frame.segmentation is not None  # a simulator's frame: its T_base_cam is the true pose
        self.put(Image(np.asarray(frame.left), np.asarray(frame.K), None if frame.D is None else np.asarray(frame.D),
                       np.asarray(frame.T_base_cam, float) if simulated else None))


class ZedFrames(Frames):
    """A ZED-2i read directly over UVC (perception's source), raw left images with the factory
    calibration's intrinsics and distortion. Perception must not hold the camera meanwhile."""

    def __init__(self, device: str, calibration: str) -> None:
        from services.perception.sources import BadFrame, ZedUvcSource

        super().__init__(f"ZED {device}")
        self._source = ZedUvcSource(int(device) if device.isdigit() else device, calibration)
        self._stop = threading.Event()

        def read() -> None:
            for frame in self._source.frames():
                if self._stop.is_set():
                    return
                if not isinstance(frame, BadFrame):
                    self.put(Image(frame.left, frame.calib.K_left, frame.calib.D_left))

        self._thread = threading.Thread(target=read, name="zed-frames", daemon=True)
        self._thread.start()

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        self._source.close()


def calibrate(opts: CalibrateOptions, bus: Bus, stop: threading.Event | None = None,
              frames: Frames | None = None) -> dict:
    """Visit the poses, solve, write ``opts.out``. Returns a report (also for the simulator's check).

    Raises:
        CalibrateError: too few views with the board, or the system failing.
    """
    stop = stop or threading.Event()
    arm = Arm(bus, opts.arm, opts.timeout)
    frames = frames or BusFrames(bus, opts.cam)
    tools, cams, truth, rows = [], [], None, []
    start = arm.pose()
    lifted = start.copy()
    lifted[2, 3] = max(start[2, 3], opts.centre[2])
    arm.move_to(lifted)  # up first, clear of what is on the table
    for i, turned in enumerate(opts.poses()):
        pose = turned.copy()
        pose[:3, :3] = turned[:3, :3] @ start[:3, :3]  # the tool's rest orientation, turned in the base frame
        if stop.is_set():
            raise CalibrateError("stopped")
        arm.move_to(pose)
        time.sleep(opts.settle)
        image = frames.after(time.monotonic(), opts.timeout)
        T_base_tool = arm.pose()
        found = handeye.detect_board(image.left, image.K, image.dist)
        truth = image.T_true if image.T_true is not None else truth
        if found is None:
            log.info("view %d: the board is not seen", i + 1)
            rows.append({"view": i + 1, "corners": 0})
            continue
        T_cam_board, corners, reprojection = found
        tools.append(T_base_tool)
        cams.append(T_cam_board)
        rows.append({"view": i + 1, "corners": corners, "reprojection_px": round(reprojection, 3)})
        log.info("view %d: %d corners, reprojection %.2f px", i + 1, corners, reprojection)
    if len(tools) < opts.min_views:
        raise CalibrateError(f"the board was seen in {len(tools)} of {opts.views} views, {opts.min_views} needed: "
                             "is it in the camera's view at --centre?")
    result = handeye.solve_eye_to_hand(tools, cams)
    report = {"views": rows, "summary": result.summary(), "T_base_cam": result.T_base_cam.tolist()}
    note = ""
    if truth is not None:
        mm, deg = handeye.pose_error(result.T_base_cam, truth)
        report["error_against_truth"] = {"mm": round(mm, 3), "deg": round(deg, 4)}
        note = f"against the frames' own T_base_cam (the simulator's camera): {mm:.2f} mm, {deg:.3f} deg"
    handeye.write_extrinsics(opts.out, result, note)
    arm.move_to(lifted)
    return report


def run_calibrate(opts: CalibrateOptions, connect: str | None = None, credentials: str = "",
                  ready_timeout: float = 180.0, task: str = "box_pushing", zed: str | None = None,
                  zed_calibration: str | None = None) -> int:
    """`pf calibrate` on the system at ``connect``, or on a simulated one it starts (the board on the tool);
    images from the bus, or with ``zed`` (a device) from a ZED read directly."""
    from services.launcher.system import SystemOptions
    from services.launcher.up import install_stop_signals, operator_bus

    stop = install_stop_signals()
    # a simulated system of its own: the board on the tool; its services' log beside the output
    system = SystemOptions(task=task, planner=False, truth_particles=True, calibration=True)
    log_path = Path(opts.out).with_suffix(".services.log")
    frames = None
    try:
        if zed and connect:
            frames = ZedFrames(zed, zed_calibration)
        with operator_bus("calibrate", connect, credentials, system, ready_timeout, log_path, "w") as bus:
            report = calibrate(opts, bus, stop, frames)
    except (CalibrateError, handeye.HandEyeError, ConnectionError) as exc:
        print(f"pf calibrate: {exc}")
        return 1
    finally:
        if frames is not None:
            frames.close()
    for row in report["views"]:
        print(f"view {row['view']:2d}: " + (f"{row['corners']} corners, reprojection {row['reprojection_px']:.2f} px"
                                          if row["corners"] else "board not seen"))
    print(f"T_base_cam: {report['summary']}")
    if "error_against_truth" in report:
        e = report["error_against_truth"]
        print(f"against the true camera pose: {e['mm']:.2f} mm, {e['deg']:.3f} deg")
    print(f"wrote {opts.out}")
    return 0

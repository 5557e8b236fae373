"""Where stereo pairs come from: the simulator's StereoFrame, a replay folder, a ZED-2i over UVC.

Every source yields `Frame`s: raw images plus the calibration that goes with them. A source
that cannot produce a usable frame raises `BadFrame` with a kind (`undecodable`, `wrong_size`,
`no_calibration`), which the service counts and reports and then moves on.

Replay folder layout (`write_replay` writes it)::

    calibration.yaml      any format `load_calibration` reads (project YAML, SN*.conf, ...)
    extrinsics.yaml       optional: {T_base_cam: 4x4}, overrides the calibration's pose
    left/000000.png ...   RGB images as PNG (OpenCV writes BGR; converted on read)
    right/000000.png ...  same names as left/
"""

from __future__ import annotations

import logging
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import yaml

from services.common.messages import StereoFrame
from services.perception.calibration import (CalibrationError, StereoCalibration, load_calibration,
                                             read_zed_conf, save_calibration)

log = logging.getLogger(__name__)


class BadFrame(Exception):
    """A frame that cannot be perceived; `kind` is the counter name."""

    def __init__(self, kind: str, message: str):
        super().__init__(f"{kind}: {message}")
        self.kind = kind
        self.message = message


@dataclass
class Frame:
    """One raw stereo pair and its calibration.

    Attributes:
        seq: frame number from the source.
        stamp: capture time, seconds (sender clock for sim frames).
        left, right: (H, W, 3) uint8 RGB.
        calib: the calibration of these images.
        segmentation: (H, W) int32 simulator labels, when the source has them.
        depth: (H, W) float32 simulator depth, when the source has it.
    """

    seq: int
    stamp: float
    left: np.ndarray
    right: np.ndarray
    calib: StereoCalibration
    segmentation: np.ndarray | None = None
    depth: np.ndarray | None = None


def frame_from_stereo(msg: StereoFrame) -> Frame:
    """A decoded StereoFrame as a Frame (its calibration built from the message's fields)."""
    h, w = msg.left.shape[:2]
    try:
        if msg.rectified:
            calib = StereoCalibration.rectified(msg.K, msg.baseline, (w, h), msg.T_base_cam)
        else:
            calib = StereoCalibration(size=(w, h), K_left=msg.K, D_left=msg.D,
                                      K_right=msg.K if msg.K_right is None else msg.K_right,
                                      D_right=msg.D if msg.D_right is None else msg.D_right,
                                      R=msg.R, T=msg.T, T_base_cam=msg.T_base_cam)
    except CalibrationError as exc:
        raise BadFrame("no_calibration", f"frame {msg.seq}: {exc}") from exc
    return Frame(seq=msg.seq, stamp=msg.stamp, left=np.asarray(msg.left), right=np.asarray(msg.right),
                 calib=calib, segmentation=None if msg.segmentation is None else np.asarray(msg.segmentation),
                 depth=None if msg.depth is None else np.asarray(msg.depth))


def stereo_from_frame(frame: Frame, cam: str = "") -> StereoFrame:
    """The StereoFrame a rectified Frame would be sent as (tests, recording tools)."""
    c = frame.calib
    return StereoFrame(seq=frame.seq, cam=cam, left=frame.left, right=frame.right, K=c.K_left,
                       baseline=c.baseline, T_base_cam=c.T_base_cam, segmentation=frame.segmentation,
                       depth=frame.depth)


def load_extrinsics(path: str | Path) -> np.ndarray:
    """(4, 4) `T_base_cam` from a YAML file holding `T_base_cam: 4x4` (or just the matrix)."""
    data = yaml.safe_load(Path(path).read_text())
    if isinstance(data, dict):
        data = data.get("T_base_cam")
    T = np.asarray(data, dtype=np.float64)
    if T.shape != (4, 4) or not np.allclose(T[3], [0, 0, 0, 1]):
        raise CalibrationError(f"{path}: T_base_cam must be a 4x4 rigid transform, got {T.shape}")
    return T


class ReplaySource:
    """Recorded PNG pairs and their calibration, at a fixed rate, optionally looping.

    Args:
        folder: a replay folder (see the module docstring).
        rate: frames per second (0: as fast as they are read).
        loop: start over at the end.
    """

    def __init__(self, folder: str | Path, rate: float = 10.0, loop: bool = False):
        self.folder = Path(folder)
        calib_files = sorted(self.folder.glob("calibration.*")) + sorted(self.folder.glob("SN*.conf"))
        if not calib_files:
            raise CalibrationError(f"{self.folder}: replay folder has no calibration.* or SN*.conf")
        extr = self.folder / "extrinsics.yaml"
        self.calib = load_calibration(calib_files[0], load_extrinsics(extr) if extr.is_file() else None)
        self.names = sorted(p.name for p in (self.folder / "left").glob("*.png"))
        if not self.names:
            raise FileNotFoundError(f"{self.folder}/left has no PNG images")
        self.rate = rate
        self.loop = loop

    def __len__(self) -> int:
        return len(self.names)

    def read(self, index: int) -> Frame:
        """Frame `index`; BadFrame when an image is missing or does not decode."""
        name = self.names[index]
        images = []
        for side in ("left", "right"):
            img = cv2.imread(str(self.folder / side / name), cv2.IMREAD_COLOR)
            if img is None:
                raise BadFrame("undecodable", f"{self.folder / side / name} is missing or not an image")
            images.append(cv2.cvtColor(img, cv2.COLOR_BGR2RGB))
        return Frame(seq=index, stamp=time.time(), left=images[0], right=images[1], calib=self.calib)

    def frames(self) -> Iterator[Frame | BadFrame]:
        """Frames at `rate`; a bad one is yielded as its BadFrame so the caller can count it."""
        period = 1.0 / self.rate if self.rate > 0 else 0.0
        next_t = time.monotonic()
        while True:
            for i in range(len(self.names)):
                if period:
                    time.sleep(max(0.0, next_t - time.monotonic()))
                    next_t = max(next_t + period, time.monotonic() - period)
                try:
                    yield self.read(i)
                except BadFrame as exc:
                    yield exc
            if not self.loop:
                return


def write_replay(folder: str | Path, frames: list[tuple[np.ndarray, np.ndarray]],
                 calib: StereoCalibration) -> Path:
    """Write RGB pairs and a calibration as a replay folder."""
    folder = Path(folder)
    for side in ("left", "right"):
        (folder / side).mkdir(parents=True, exist_ok=True)
    for i, (left, right) in enumerate(frames):
        for side, img in (("left", left), ("right", right)):
            cv2.imwrite(str(folder / side / f"{i:06d}.png"), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    save_calibration(calib, folder / "calibration.yaml")
    return folder


class ZedUvcSource:
    """A ZED-2i as a plain UVC camera: side-by-side frames split into left and right.

    No vendor SDK: the camera streams 2560x720 (HD) side-by-side images over UVC; the factory
    calibration `SN<serial>.conf` (downloadable once per camera) supplies the intrinsics.

    Args:
        device: V4L2 index (e.g. 0) or a path / URL OpenCV can open (a recorded SBS video).
        calibration: the SN*.conf (or any supported calibration file); None means frames are
            still captured but each is reported as `no_calibration`.
        T_base_cam: (4, 4) camera pose in `base`.
        size: (width, height) of one eye; HD is (1280, 720).
        fps: requested frame rate.
        capture: an already opened `cv2.VideoCapture`-like object (tests).
    """

    def __init__(self, device: int | str = 0, calibration: str | Path | None = None,
                 T_base_cam: np.ndarray | None = None, size: tuple[int, int] = (1280, 720),
                 fps: float = 30.0, capture=None):
        self.size = size
        self.calib: StereoCalibration | None = None
        if calibration is not None:
            path = Path(calibration)
            resolution = {(1280, 720): "HD", (1920, 1080): "FHD", (2208, 1242): "2K", (672, 376): "VGA"}.get(size)
            if path.suffix == ".conf" and resolution:
                self.calib = read_zed_conf(path, resolution)
            else:
                self.calib = load_calibration(path)
            if T_base_cam is not None:
                self.calib = self.calib.with_extrinsics(T_base_cam)
        if capture is None:
            capture = cv2.VideoCapture(device, cv2.CAP_V4L2) if isinstance(device, int) else cv2.VideoCapture(str(device))
            capture.set(cv2.CAP_PROP_FRAME_WIDTH, 2 * size[0])
            capture.set(cv2.CAP_PROP_FRAME_HEIGHT, size[1])
            capture.set(cv2.CAP_PROP_FPS, fps)
        if not capture.isOpened():
            raise ConnectionError(f"cannot open ZED UVC device {device!r}")
        self.capture = capture
        self.seq = 0

    def close(self) -> None:
        self.capture.release()

    def read(self) -> Frame:
        """Grab one side-by-side frame and split it.

        Raises:
            BadFrame: `undecodable` (no image), `wrong_size`, `no_calibration`.
            EOFError: the stream ended (a recorded video).
        """
        ok, sbs = self.capture.read()
        self.seq += 1
        if not ok:
            if self.capture.get(cv2.CAP_PROP_FRAME_COUNT) > 0:
                raise EOFError("end of the side-by-side stream")
            raise BadFrame("undecodable", f"frame {self.seq}: the camera returned no image")
        if sbs is None or sbs.ndim != 3 or sbs.shape[:2] != (self.size[1], 2 * self.size[0]):
            shape = None if sbs is None else sbs.shape
            raise BadFrame("wrong_size", f"frame {self.seq}: expected {2 * self.size[0]}x{self.size[1]} "
                                         f"side-by-side, got {shape}")
        if self.calib is None:
            raise BadFrame("no_calibration", "no calibration file was given for the ZED (SN<serial>.conf)")
        rgb = cv2.cvtColor(sbs, cv2.COLOR_BGR2RGB)
        w = self.size[0]
        return Frame(seq=self.seq, stamp=time.time(), left=np.ascontiguousarray(rgb[:, :w]),
                     right=np.ascontiguousarray(rgb[:, w:]), calib=self.calib)

    def frames(self) -> Iterator[Frame | BadFrame]:
        """Frames as the camera delivers them; bad ones yielded as BadFrame."""
        while True:
            try:
                yield self.read()
            except BadFrame as exc:
                yield exc
            except EOFError:
                return

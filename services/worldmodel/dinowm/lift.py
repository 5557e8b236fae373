"""Images to particles for the 3-D metrics of an image world model: the project's own perception.

The paper lifts DINO-WM's predicted images with a monocular depth model. Here a predicted (or
rendered) stereo pair goes through ``services.perception.pipeline.Pipeline`` with the task's
shipped configuration (``services/perception/configs/<task>.yaml``: HSV masks, StereoSGBM
depth with its left-right check, outlier filters, box / tube completion, farthest-point
sampling to each object's particle budget). The frames are small (256 x 128 by default), so
the pair is first enlarged (bicubic) to the rig's working width, 640 px, and the intrinsics
scaled with it: SGBM's block matching and the filters' pixel radii are tuned at that size, and
its sub-pixel disparity is finer there (measured on rendered frames: rope_sweeping 5-step-window
frames at 256 x 128, CD 12.5 mm lifted as they are, 9.2 mm enlarged; 7.6 mm at the full 640 x 320).

Legend: H/W frame height/width, P particle slots (the config's total budget).
"""

from __future__ import annotations

import dataclasses
import logging

import cv2
import numpy as np

from services.perception.calibration import StereoCalibration
from services.perception.config import PerceptionConfig, load_config
from services.perception.pipeline import Pipeline
from services.worldmodel.dinowm.frames import Camera

log = logging.getLogger(__name__)

WORK_WIDTH = 640  # px: the width perception is tuned at


@dataclasses.dataclass
class Lifted:
    """One lifted frame: (P, 3) points, (P,) valid, (P,) material, (P,) object id, and the ids of
    the objects perception did not find."""

    points: np.ndarray
    valid: np.ndarray
    material: np.ndarray
    object_id: np.ndarray
    absent: list[int]


def scaled_intrinsics(K: np.ndarray, factor: float) -> np.ndarray:
    """K of an image enlarged by ``factor`` (pixel centres at integer coordinates)."""
    K2 = np.asarray(K, np.float64).copy()
    K2[0, 0] *= factor
    K2[1, 1] *= factor
    K2[:2, 2] = (K2[:2, 2] + 0.5) * factor - 0.5
    return K2


class Lifter:
    """Stereo frames of one camera -> particles, with a task's perception configuration.

    Args:
        config: a ``PerceptionConfig`` or the name of a shipped one (a task name).
        camera: the frames' rig (``frames.read_camera``).
        size: (width, height) of the frames.
        work_width: width the pair is enlarged to before perception (the frame width = no enlarging).
    """

    def __init__(self, config: PerceptionConfig | str, camera: Camera, size: tuple[int, int],
                 work_width: int = WORK_WIDTH):
        base = load_config(config) if isinstance(config, str) else config
        w, h = size
        if work_width < w:
            raise ValueError(f"work_width {work_width} is below the frame width {w}")
        self.size = (w, h)
        self.factor = work_width / w
        self.work_size = (work_width, int(round(h * self.factor)))
        self.config = dataclasses.replace(base, output_size=self.work_size)
        if self.config.masks == "sim":
            raise ValueError("lifting predicted images needs image masks (hsv or onnx), not the simulator's")
        self.pipeline = Pipeline(self.config)
        self.calib = StereoCalibration.rectified(scaled_intrinsics(camera.K, self.factor), camera.baseline,
                                                 self.work_size, np.asarray(camera.T_base_cam, np.float64))
        self.object_ids = np.concatenate([np.full(o.budget, o.id, np.uint16) for o in self.config.objects])

    def _enlarge(self, image: np.ndarray) -> np.ndarray:
        if image.shape[:2] != self.size[::-1]:
            raise ValueError(f"frame is {image.shape[1]}x{image.shape[0]}, the lifter expects {self.size[0]}x{self.size[1]}")
        if self.factor == 1.0:
            return np.ascontiguousarray(image)
        return cv2.resize(image, self.work_size, interpolation=cv2.INTER_CUBIC)

    def __call__(self, left: np.ndarray, right: np.ndarray) -> Lifted:
        """(H, W, 3) uint8 RGB pair -> ``Lifted``."""
        result = self.pipeline(self._enlarge(left), self._enlarge(right), self.calib)
        points, valid, material = result.fixed(self.config)
        return Lifted(points, valid, material, self.object_ids, [o.id for o in result.objects if not o.present])


def carry_absent(current: Lifted, previous: Lifted | None) -> tuple[Lifted, int]:
    """``current`` with each object it lacks taken from ``previous`` (a predicted frame in which
    perception misses an object keeps the object where it was last found). Returns the cloud and
    the number of objects carried over."""
    if previous is None or not current.absent:
        return current, 0
    points, valid = current.points.copy(), current.valid.copy()
    carried = 0
    for oid in current.absent:
        slots = current.object_id == oid
        if previous.valid[slots].any():
            points[slots], valid[slots] = previous.points[slots], previous.valid[slots]
            carried += 1
    still = [oid for oid in current.absent if not valid[current.object_id == oid].any()]
    return Lifted(points, valid, current.material, current.object_id, still), carried

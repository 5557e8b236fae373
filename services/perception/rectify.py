"""Rectification and downscaling in one `cv2.remap` per image, with maps built once.

The maps take raw (distorted, unrectified) pixels straight to the rectified image at the
output size, so the pipeline never holds a full-resolution rectified copy.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import cv2
import numpy as np

from services.perception.calibration import StereoCalibration

log = logging.getLogger(__name__)


class FrameSizeError(ValueError):
    """Images whose size is not the calibration's."""


@dataclass(frozen=True)
class RectifiedCamera:
    """The rectified left camera that later stages see.

    Attributes:
        K: (3, 3) rectified camera matrix at the output size (both cameras share it).
        baseline: metres between the rectified optical centres.
        size: (width, height) of the rectified images.
        T_base_rect: (4, 4) rectified left camera frame -> base.
    """

    K: np.ndarray
    baseline: float
    size: tuple[int, int]
    T_base_rect: np.ndarray

    @property
    def focal_baseline(self) -> float:
        """f * B in pixel-metres: depth = f * B / disparity."""
        return float(self.K[0, 0]) * self.baseline


class Rectifier:
    """Builds remap tables from a calibration once; `__call__` rectifies a raw pair.

    Args:
        calib: the raw cameras' calibration.
        out_size: (width, height) of the rectified output, e.g. (640, 360) from 1280x720.
    """

    def __init__(self, calib: StereoCalibration, out_size: tuple[int, int]):
        w, h = (int(v) for v in out_size)
        if w <= 0 or h <= 0:
            raise ValueError(f"out_size must be positive (width, height), got {out_size}")
        self.calib = calib
        self.out_size = (w, h)
        self.identity = _is_rectified(calib)
        if self.identity:
            # An already rectified pair only needs scaling; stereoRectify would still shift cx.
            sx, sy = w / calib.size[0], h / calib.size[1]
            K = calib.K_left.copy()
            K[0] *= sx
            K[1] *= sy
            K[0, 2] += 0.5 * sx - 0.5  # pixel centres, not corners, map onto each other
            K[1, 2] += 0.5 * sy - 0.5
            R1 = R2 = np.eye(3)
            P1 = P2 = np.hstack([K, np.zeros((3, 1))])
            baseline = calib.baseline
        else:
            R1, R2, P1, P2, _Q, _roi1, _roi2 = cv2.stereoRectify(
                calib.K_left, calib.D_left, calib.K_right, calib.D_right, calib.size, calib.R,
                calib.T.reshape(3, 1), flags=cv2.CALIB_ZERO_DISPARITY, alpha=0, newImageSize=(w, h))
            K = P1[:3, :3].copy()
            baseline = float(abs(P2[0, 3] / P2[0, 0]))
        self.maps = [
            cv2.initUndistortRectifyMap(Kc, Dc, Rc, Pc[:3, :3], (w, h), cv2.CV_16SC2)
            for Kc, Dc, Rc, Pc in ((calib.K_left, calib.D_left, R1, P1),
                                   (calib.K_right, calib.D_right, R2, P2))
        ]
        T_rect_cam = np.eye(4)
        T_rect_cam[:3, :3] = R1
        self.camera = RectifiedCamera(K=K, baseline=baseline, size=(w, h),
                                      T_base_rect=calib.T_base_cam @ np.linalg.inv(T_rect_cam))
        log.debug("rectifier %s -> %s, f=%.1f px, baseline=%.4f m", calib.size, (w, h), K[0, 0], baseline)

    def __call__(self, left: np.ndarray, right: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Rectify and downscale a raw pair.

        Args:
            left, right: (H, W, 3) uint8 raw images of the calibration's size.

        Returns:
            (h, w, 3) uint8 rectified left and right at `out_size`.
        """
        expected = (self.calib.size[1], self.calib.size[0])
        for name, img in (("left", left), ("right", right)):
            if img.shape[:2] != expected:
                raise FrameSizeError(f"{name} image is {img.shape[1]}x{img.shape[0]}, "
                                 f"calibration expects {expected[1]}x{expected[0]}")
        if self.identity and expected[::-1] == self.out_size:
            return left, right
        return tuple(cv2.remap(img, m1, m2, cv2.INTER_LINEAR)
                     for img, (m1, m2) in zip((left, right), self.maps))


def _is_rectified(calib: StereoCalibration) -> bool:
    return (not np.any(calib.D_left) and not np.any(calib.D_right)
            and np.allclose(calib.K_left, calib.K_right) and np.allclose(calib.R, np.eye(3))
            and abs(calib.T[1]) < 1e-9 and abs(calib.T[2]) < 1e-9 and calib.T[0] < 0)

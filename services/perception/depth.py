"""Disparity from a rectified stereo pair: OpenCV StereoSGBM (default) or an ONNX model.

Every provider returns disparity in pixels of the left image, float32, 0 where invalid;
depth = f * B / disparity (`disparity_to_depth`).
"""

from __future__ import annotations

import logging
from typing import Protocol

from dataclasses import replace

import cv2
import numpy as np

from services.perception.config import PerceptionConfig, SgbmConfig

log = logging.getLogger(__name__)


class DepthError(ValueError):
    """A provider cannot compute disparity for this pair."""


class DepthProvider(Protocol):
    """Rectified pair -> left-image disparity."""

    def __call__(self, left: np.ndarray, right: np.ndarray, roi: np.ndarray | None = None) -> np.ndarray:
        """Args:
            left, right: (H, W, 3) uint8 rectified images.
            roi: (H, W) bool pixels that matter (the object masks); others may be left invalid.

        Returns:
            (H, W) float32 disparity in pixels, 0 where invalid.
        """
        ...


def roi_box(roi: np.ndarray) -> tuple[int, int, int, int] | None:
    """(y0, y1, x0, x1) half-open bounding box of the True pixels, None when empty."""
    rows = np.flatnonzero(roi.any(axis=1))
    if rows.size == 0:
        return None
    cols = np.flatnonzero(roi.any(axis=0))
    return int(rows[0]), int(rows[-1]) + 1, int(cols[0]), int(cols[-1]) + 1


class SgbmDepthProvider:
    """StereoSGBM in 3-way mode on a crop around the region of interest.

    The crop is the mask's bounding box widened by a margin, and to the left by the disparity
    search range: a left pixel at column x matches right columns x - d, and SGBM leaves the
    first min_disparity + num_disparities columns of its input unmatched.
    """

    def __init__(self, config: SgbmConfig | None = None, grayscale: bool = True):
        self.requested = config or SgbmConfig()
        self.grayscale = grayscale
        self._focal_baseline: float | None = None
        self._build(replace(self.requested, depth_range=None))  # until `configure` knows the camera

    def configure(self, focal_baseline: float) -> None:
        """Fit the disparity search to the camera (only matters with `depth_range`)."""
        if self.requested.depth_range is None or focal_baseline == self._focal_baseline:
            return
        self._focal_baseline = focal_baseline
        self._build(self.requested.for_camera(focal_baseline))
        log.info("SGBM disparities %d..%d for f*B = %.1f px m (depth %.2f..%.2f m)",
                 self.config.min_disparity, self.config.min_disparity + self.config.num_disparities,
                 focal_baseline, *self.requested.depth_range)

    def _build(self, c: SgbmConfig) -> None:
        self.config = c
        channels = 1 if self.grayscale else 3
        self.matcher = cv2.StereoSGBM_create(
            minDisparity=c.min_disparity, numDisparities=c.num_disparities, blockSize=c.block_size,
            P1=8 * channels * c.block_size ** 2, P2=32 * channels * c.block_size ** 2,
            disp12MaxDiff=c.disp12_max_diff, uniquenessRatio=c.uniqueness_ratio,
            speckleWindowSize=c.speckle_window, speckleRange=c.speckle_range,
            mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY)
        self.reach = c.min_disparity + c.num_disparities + c.block_size // 2

    def crop(self, shape: tuple[int, int], roi: np.ndarray | None) -> tuple[int, int, int, int] | None:
        """(y0, y1, x0, x1) of the image part SGBM runs on; None when the roi is empty."""
        h, w = shape
        if roi is None:
            return 0, h, 0, w
        box = roi_box(roi)
        if box is None:
            return None
        m = self.config.crop_margin + self.config.block_size
        y0, y1, x0, x1 = box
        # the right-reference pass leaves its last num_disparities columns unmatched
        right = self.config.num_disparities if self.config.lr_check else 0
        return max(0, y0 - m), min(h, y1 + m), max(0, x0 - self.reach - m), min(w, x1 + right + m)

    def __call__(self, left: np.ndarray, right: np.ndarray, roi: np.ndarray | None = None) -> np.ndarray:
        if left.shape != right.shape:
            raise DepthError(f"left {left.shape} and right {right.shape} differ")
        h, w = left.shape[:2]
        disparity = np.zeros((h, w), np.float32)
        box = self.crop((h, w), roi)
        if box is None:
            return disparity
        y0, y1, x0, x1 = box
        lc, rc = left[y0:y1, x0:x1], right[y0:y1, x0:x1]
        if self.grayscale and lc.ndim == 3:
            lc = cv2.cvtColor(lc, cv2.COLOR_RGB2GRAY)
            rc = cv2.cvtColor(rc, cv2.COLOR_RGB2GRAY)
        d = self._match(np.ascontiguousarray(lc), np.ascontiguousarray(rc))
        if self.config.lr_check:
            # right-reference disparity: match the mirrored pair, mirror the result back
            d_right = self._match(np.ascontiguousarray(rc[:, ::-1]), np.ascontiguousarray(lc[:, ::-1]))[:, ::-1]
            d = lr_consistent(d, d_right, self.config.lr_max_diff,
                              unchecked_from=lc.shape[1] - self.config.min_disparity - self.config.num_disparities)
        disparity[y0:y1, x0:x1] = d
        return disparity

    def _match(self, left: np.ndarray, right: np.ndarray) -> np.ndarray:
        raw = self.matcher.compute(left, right)  # int16, 16x fixed point
        d = raw.astype(np.float32) * (1.0 / 16.0)
        d[(raw < self.config.min_disparity * 16) | (raw <= 0)] = 0.0
        return d


class OnnxDepthProvider:
    """A learned stereo model in ONNX, run by OpenCV's dnn module.

    The model has two inputs named `left` and `right`, each (1, 3, h, w) float32 RGB in [0, 1],
    and one output of disparity in pixels at its input width, (1, 1, h, w) or (1, h, w). The
    result is resized to the image and scaled by W / w.

    Args:
        path: the .onnx file.
        input_size: (w, h) the model takes.
    """

    def __init__(self, path: str, input_size: tuple[int, int]):
        try:
            self.net = cv2.dnn.readNetFromONNX(str(path))
        except cv2.error as exc:
            raise DepthError(f"cannot load ONNX stereo model {path}: {exc}") from exc
        self.input_size = input_size

    def __call__(self, left: np.ndarray, right: np.ndarray, roi: np.ndarray | None = None) -> np.ndarray:
        if left.shape != right.shape:
            raise DepthError(f"left {left.shape} and right {right.shape} differ")
        for name, img in (("left", left), ("right", right)):
            self.net.setInput(cv2.dnn.blobFromImage(img, 1.0 / 255.0, self.input_size), name)
        out = np.asarray(self.net.forward(), np.float32)
        if out.ndim == 4 and out.shape[:2] == (1, 1):
            out = out[0, 0]
        elif out.ndim == 3 and out.shape[0] == 1:
            out = out[0]
        else:
            raise DepthError(f"stereo model output must be (1, 1, h, w) or (1, h, w), got {out.shape}")
        h, w = left.shape[:2]
        if out.shape != (h, w):
            out = cv2.resize(out, (w, h), interpolation=cv2.INTER_LINEAR) * (w / out.shape[1])
        out[~np.isfinite(out) | (out < 0)] = 0.0
        return out


def lr_consistent(d_left: np.ndarray, d_right: np.ndarray, max_diff: float,
                  unchecked_from: int | None = None) -> np.ndarray:
    """Left disparities whose right-image partner agrees; the others set to 0.

    Args:
        d_left: (H, W) left-reference disparity (pixel x matches right column x - d).
        d_right: (H, W) right-reference disparity (right column x matches left x + d).
        max_diff: largest accepted |d_left(x) - d_right(x - d_left(x))| in pixels.
        unchecked_from: right columns from here on have no right-reference value (the matcher
            leaves them unmatched); left pixels that land there are kept unverified.
    """
    h, w = d_left.shape
    cols = np.arange(w, dtype=np.float32)[None, :]
    xr = np.rint(cols - d_left).astype(np.int64)
    inside = (xr >= 0) & (d_left > 0)
    partner = np.take_along_axis(d_right, np.clip(xr, 0, w - 1), axis=1)
    ok = inside & (partner > 0) & (np.abs(d_left - partner) <= max_diff)
    if unchecked_from is not None:
        ok |= inside & (xr >= unchecked_from)
    return np.where(ok, d_left, 0.0).astype(np.float32)


def make_depth_provider(config: PerceptionConfig) -> DepthProvider:
    """The provider named by `config.depth`."""
    if config.depth == "sgbm":
        return SgbmDepthProvider(config.sgbm)
    return OnnxDepthProvider(config.onnx_depth, config.onnx_input_size)


def disparity_to_depth(disparity: np.ndarray, focal_baseline: float) -> np.ndarray:
    """Depth in metres, 0 where the disparity is invalid.

    Args:
        disparity: (...) pixels.
        focal_baseline: f * B in pixel-metres.
    """
    depth = np.zeros_like(disparity, dtype=np.float32)
    valid = disparity > 0
    depth[valid] = focal_baseline / disparity[valid]
    return depth


"""Object masks: a label image per frame, one object id per pixel, -1 for background.

A label image (not one mask per object) keeps objects exclusive by construction. Providers:
`HsvMaskProvider` (colour ranges from configuration, the default), `SimMaskProvider` (the
simulator's segmentation, sim only) and `OnnxMaskProvider` (a segmentation model run by
`cv2.dnn`). `make_mask_provider(config)` picks one.
"""

from __future__ import annotations

import logging
from typing import Protocol

import cv2
import numpy as np

from services.perception.config import ObjectSpec, PerceptionConfig

log = logging.getLogger(__name__)

BACKGROUND = -1


class MaskError(ValueError):
    """A provider cannot produce masks for this frame (e.g. sim masks without segmentation)."""


class MaskProvider(Protocol):
    """Turns a rectified left image into a label image."""

    def __call__(self, left: np.ndarray, segmentation: np.ndarray | None = None) -> np.ndarray:
        """Args:
            left: (H, W, 3) uint8 rectified left image, RGB.
            segmentation: (H, W) int32 simulator labels when the source has them.

        Returns:
            (H, W) int32 labels: an object id or -1.
        """
        ...


class HsvMaskProvider:
    """Pixels whose HSV colour falls in an object's ranges belong to it (first object wins).

    Args:
        objects: objects with `hsv` ranges, in priority order.
        open_px: morphological opening radius that removes speckle (0 disables); default: each
            object's own `open_px`.
    """

    def __init__(self, objects: tuple[ObjectSpec, ...], open_px: int | None = None):
        self.objects = objects
        self.kernels = []
        for obj in objects:
            r = obj.open_px if open_px is None else open_px
            self.kernels.append(cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1)) if r else None)
        self.ranges = []
        for obj in objects:
            bounds = []
            for h0, s0, v0, h1, s1, v1 in obj.hsv:
                if h0 <= h1:
                    bounds.append(((h0, s0, v0), (h1, s1, v1)))
                else:  # hue wraps around 0
                    bounds.append(((h0, s0, v0), (180, s1, v1)))
                    bounds.append(((0, s0, v0), (h1, s1, v1)))
            self.ranges.append([(np.array(lo, np.uint8), np.array(hi, np.uint8)) for lo, hi in bounds])

    def __call__(self, left: np.ndarray, segmentation: np.ndarray | None = None) -> np.ndarray:
        hsv = cv2.cvtColor(left, cv2.COLOR_RGB2HSV)
        labels = np.full(left.shape[:2], BACKGROUND, np.int32)
        free = np.ones(left.shape[:2], bool)
        for obj, bounds, kernel in zip(self.objects, self.ranges, self.kernels):
            mask = np.zeros(left.shape[:2], np.uint8)
            for lo, hi in bounds:
                mask |= cv2.inRange(hsv, lo, hi)
            if kernel is not None:
                mask = cv2.morphologyEx(mask, cv2.MORPH_OPEN, kernel)
            hit = (mask > 0) & free
            labels[hit] = obj.id
            free &= ~hit
        return labels


class SimMaskProvider:
    """Uses the simulator's segmentation; labels of unconfigured ids become background."""

    def __init__(self, objects: tuple[ObjectSpec, ...]):
        self.ids = np.array([o.id for o in objects], np.int32)

    def __call__(self, left: np.ndarray, segmentation: np.ndarray | None = None) -> np.ndarray:
        if segmentation is None:
            raise MaskError("sim masks need the frame's segmentation; this source has none")
        if segmentation.shape != left.shape[:2]:
            raise MaskError(f"segmentation is {segmentation.shape}, image is {left.shape[:2]}")
        seg = segmentation.astype(np.int32, copy=False)
        return np.where(np.isin(seg, self.ids), seg, BACKGROUND).astype(np.int32)


class OnnxMaskProvider:
    """A semantic segmentation model in ONNX, run by OpenCV's dnn module.

    The model takes one (1, 3, h, w) float32 RGB input scaled to [0, 1] and returns (1, C, h, w)
    class scores; class c belongs to the object whose `onnx_class` is c, other classes are
    background. The label image is resized back with nearest-neighbour.

    Args:
        path: the .onnx file.
        objects: objects with `onnx_class`.
        input_size: (w, h) the model takes.
    """

    def __init__(self, path: str, objects: tuple[ObjectSpec, ...], input_size: tuple[int, int]):
        try:
            self.net = cv2.dnn.readNetFromONNX(str(path))
        except cv2.error as exc:
            raise MaskError(f"cannot load ONNX segmentation model {path}: {exc}") from exc
        self.input_size = input_size
        n_classes = max(o.onnx_class for o in objects) + 1
        self.lut = np.full(max(n_classes, 1), BACKGROUND, np.int32)
        for obj in objects:
            self.lut[obj.onnx_class] = obj.id

    def __call__(self, left: np.ndarray, segmentation: np.ndarray | None = None) -> np.ndarray:
        blob = cv2.dnn.blobFromImage(left, 1.0 / 255.0, self.input_size, swapRB=False)
        self.net.setInput(blob)
        scores = self.net.forward()  # (1, C, h, w)
        if scores.ndim != 4 or scores.shape[0] != 1:
            raise MaskError(f"segmentation model output must be (1, C, h, w), got {scores.shape}")
        classes = scores[0].argmax(axis=0)  # (h, w)
        lut = self.lut
        if classes.max(initial=0) >= lut.size:
            lut = np.concatenate([lut, np.full(classes.max() + 1 - lut.size, BACKGROUND, np.int32)])
        labels = lut[classes]
        if labels.shape != left.shape[:2]:
            labels = cv2.resize(labels, (left.shape[1], left.shape[0]), interpolation=cv2.INTER_NEAREST)
        return labels.astype(np.int32)


def make_mask_provider(config: PerceptionConfig) -> MaskProvider:
    """The provider named by `config.masks`."""
    if config.masks == "hsv":
        return HsvMaskProvider(config.objects)
    if config.masks == "sim":
        return SimMaskProvider(config.objects)
    return OnnxMaskProvider(config.onnx_masks, config.objects, config.onnx_input_size)


def mask_iou(labels: np.ndarray, truth: np.ndarray, object_id: int) -> float:
    """Intersection over union of one object's pixels; 1.0 when both are empty."""
    a, b = labels == object_id, truth == object_id
    union = np.count_nonzero(a | b)
    return 1.0 if union == 0 else np.count_nonzero(a & b) / union

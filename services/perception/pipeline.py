"""The perception pipeline: a stereo pair to a fixed budget of particles per object.

rectify + downscale -> masks -> disparity -> back-projection to `base` -> outlier removal
(depth MAD, statistical) -> farthest-point sampling -> material per object (paper section 3.2,
"Observation Embedding", with classical stages in place of FoundationStereo / SAM).

Legend: H, W rectified image rows and columns; N particles of the present objects; P the total
budget (every object present); K one object's budget.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field

import cv2
import numpy as np

from services.perception.backproject import backproject
from services.perception.calibration import StereoCalibration
from services.perception.completion import collapse_to_axis, complete_box, offset_from_camera
from services.perception.config import PerceptionConfig
from services.perception.depth import DepthProvider, disparity_to_depth, make_depth_provider, roi_box
from services.perception.masks import BACKGROUND, MaskProvider, make_mask_provider
from services.perception.outliers import depth_mad_filter, statistical_filter
from services.perception.rectify import Rectifier
from services.perception.sampling import farthest_point_sampling_many

log = logging.getLogger(__name__)

STAGES = ("rectify", "masks", "disparity", "backproject", "outliers", "complete", "sampling", "assemble")


@dataclass
class ObjectCloud:
    """One object's result. `points` is (K, 3) when present, None when not seen; `dense` is the
    filtered (and completed) cloud before sampling, for evaluation."""

    id: int
    name: str
    material: int
    present: bool
    points: np.ndarray | None
    pixels: int = 0
    valid_depth: int = 0
    reason: str = ""
    dense: np.ndarray | None = None


@dataclass
class PerceptionResult:
    """Everything one frame produced.

    Attributes:
        objects: per configured object, in configuration order.
        labels: (H, W) int32 label image the masks gave (after clean-up), for evaluation.
        disparity: (H, W) float32, 0 invalid.
        timings: seconds per stage (`STAGES`) and "total".
    """

    objects: list[ObjectCloud]
    labels: np.ndarray
    disparity: np.ndarray
    timings: dict[str, float] = field(default_factory=dict)

    @property
    def all_absent(self) -> bool:
        return not any(o.present for o in self.objects)

    def concatenated(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Present objects only: (N, 3) f4 points, (N,) u1 material, (N,) u2 object id."""
        present = [o for o in self.objects if o.present]
        if not present:
            return np.zeros((0, 3), np.float32), np.zeros(0, np.uint8), np.zeros(0, np.uint16)
        points = np.concatenate([o.points for o in present]).astype(np.float32)
        material = np.concatenate([np.full(len(o.points), o.material, np.uint8) for o in present])
        ids = np.concatenate([np.full(len(o.points), o.id, np.uint16) for o in present])
        return points, material, ids

    def fixed(self, config: PerceptionConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Every object's budget, absent ones zeroed: (P, 3) f4 points, (P,) bool valid, (P,) u1 material."""
        points, valid, material = [], [], []
        for spec, obj in zip(config.objects, self.objects):
            if obj.present:
                points.append(obj.points.astype(np.float32))
            else:
                points.append(np.zeros((spec.budget, 3), np.float32))
            valid.append(np.full(spec.budget, obj.present))
            material.append(np.full(spec.budget, spec.material, np.uint8))
        return np.concatenate(points), np.concatenate(valid), np.concatenate(material)


class Pipeline:
    """Runs the stages; providers are built once from the configuration.

    Args:
        config: objects, providers, filter parameters.
        masks, depth: override the providers named in the config (tests, custom models).
    """

    def __init__(self, config: PerceptionConfig, masks: MaskProvider | None = None,
                 depth: DepthProvider | None = None):
        self.config = config
        self.masks = masks or make_mask_provider(config)
        self.depth = depth or make_depth_provider(config)
        self._rectifier: Rectifier | None = None
        self._rectifier_key: bytes | None = None
        f = config.filters.erode
        self._kernel = cv2.getStructuringElement(cv2.MORPH_RECT, (2 * f + 1, 2 * f + 1)) if f else None

    def rectifier(self, calib: StereoCalibration) -> Rectifier:
        """The rectifier for this calibration, rebuilt only when the calibration changes."""
        key = b"".join(np.ascontiguousarray(a, np.float64).tobytes() for a in (
            calib.K_left, calib.D_left, calib.K_right, calib.D_right, calib.R, calib.T,
            calib.T_base_cam, np.array(calib.size, np.float64)))
        if key != self._rectifier_key:
            self._rectifier = Rectifier(calib, self.config.output_size)
            self._rectifier_key = key
            configure = getattr(self.depth, "configure", None)
            if configure is not None:
                configure(self._rectifier.camera.focal_baseline)
        return self._rectifier

    def __call__(self, left: np.ndarray, right: np.ndarray, calib: StereoCalibration,
                 segmentation: np.ndarray | None = None) -> PerceptionResult:
        """Perceive one raw stereo pair.

        Args:
            left, right: (H0, W0, 3) uint8 RGB raw images of the calibration's size.
            calib: their calibration (extrinsics included).
            segmentation: (H0, W0) int32 simulator labels (only for the "sim" mask provider);
                it must come from an already rectified camera.

        Returns:
            The per-object clouds, label image, disparity and stage timings.

        Raises:
            ValueError: images that do not match the calibration.
        """
        timings = dict.fromkeys(STAGES, 0.0)
        t0 = time.perf_counter()
        rect = self.rectifier(calib)
        left_r, right_r = rect(left, right)
        if segmentation is not None and segmentation.shape[::-1] != rect.out_size:
            if not rect.identity:
                raise ValueError("segmentation is only usable for an already rectified camera")
            segmentation = cv2.resize(segmentation.astype(np.int32), rect.out_size,
                                      interpolation=cv2.INTER_NEAREST)
        t1 = time.perf_counter()
        timings["rectify"] = t1 - t0

        labels = self.masks(left_r, segmentation)
        eroded = self._erode(labels)
        t2 = time.perf_counter()
        timings["masks"] = t2 - t1

        disparity = self.depth(left_r, right_r, eroded >= 0)
        t3 = time.perf_counter()
        timings["disparity"] = t3 - t2

        cam = rect.camera
        box = roi_box(eroded >= 0)  # the objects' pixels lie in here: search only this window
        objects = [self._object(spec, eroded, box, disparity, cam.K, cam.focal_baseline, cam.T_base_rect, timings)
                   for spec in self.config.objects]
        ts = time.perf_counter()
        present = [o for o in objects if o.present]
        picks = farthest_point_sampling_many([o.points for o in present],
                                             [spec.budget for spec in self.config.objects if
                                              any(o.id == spec.id for o in present)])
        for obj, idx in zip(present, picks):
            obj.dense, obj.points = obj.points, obj.points[idx]
        t4 = time.perf_counter()
        timings["sampling"] = t4 - ts
        timings["assemble"] = (t4 - t3) - sum(timings[k] for k in ("backproject", "outliers", "complete", "sampling"))
        timings["total"] = t4 - t0
        return PerceptionResult(objects=objects, labels=labels, disparity=disparity, timings=timings)

    def _erode(self, labels: np.ndarray) -> np.ndarray:
        """Drop pixels within `erode` px of a label change (depth bleeds across edges)."""
        if self._kernel is None:
            return labels
        lab = (labels + 1).astype(np.uint16)  # background 0, ids fit uint16 - 1
        edge = cv2.erode(lab, self._kernel) != cv2.dilate(lab, self._kernel)
        return np.where(edge, BACKGROUND, labels)

    def _object(self, spec, labels, box, disparity, K, focal_baseline, T_base_rect, timings) -> ObjectCloud:
        f = self.config.filters
        t0 = time.perf_counter()
        if box is None:
            return ObjectCloud(spec.id, spec.name, spec.material, False, None, 0, 0, "not seen")
        y0, y1, x0, x1 = box
        v, u = np.nonzero(labels[y0:y1, x0:x1] == spec.id)
        v += y0
        u += x0
        pixels = u.size
        d = disparity[v, u]
        ok = d > 0
        depth = disparity_to_depth(d[ok], focal_baseline)
        u, v = u[ok], v[ok]
        near = depth <= f.max_depth
        u, v, depth = u[near], v[near], depth[near]
        n_valid = int(depth.size)
        limit = int(f.thin * spec.budget)
        if depth.size > limit:  # fixed stride: deterministic, spread over the whole mask
            keep = np.linspace(0, depth.size - 1, limit).astype(np.int64)
            u, v, depth = u[keep], v[keep], depth[keep]
        t1 = time.perf_counter()
        timings["backproject"] += t1 - t0
        absent = ObjectCloud(spec.id, spec.name, spec.material, False, None, pixels, n_valid)
        if depth.size < f.min_points:
            absent.reason = "not seen" if pixels == 0 else "too few valid depths"
            return absent
        keep = depth_mad_filter(depth, f.mad_k)
        t2 = time.perf_counter()
        points = backproject(u[keep].astype(np.float64), v[keep].astype(np.float64), depth[keep], K, T_base_rect)
        t3 = time.perf_counter()
        points = points[statistical_filter(points, f.stat_neighbors, f.stat_std)]
        t4 = time.perf_counter()
        timings["outliers"] += (t2 - t1) + (t4 - t3)
        timings["backproject"] += t3 - t2
        if points.shape[0] < f.min_points:
            absent.reason = "too few points after outlier removal"
            return absent
        if spec.surface_offset:
            points = offset_from_camera(points, T_base_rect[:3, 3], spec.surface_offset)
        if spec.completion == "box":
            points = complete_box(points, self.config.support_z)
        elif spec.completion == "tube":
            points = collapse_to_axis(points, max(0.01, 3 * spec.surface_offset))
        timings["complete"] += time.perf_counter() - t4
        # all filtered points for now; `__call__` samples every object's budget in one batch
        return ObjectCloud(spec.id, spec.name, spec.material, True, points, pixels, n_valid)

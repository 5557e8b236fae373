"""`pf perceive`: the pipeline over a rendered dataset, and its accuracy against ground truth.

Each episode with `render/*` gets `perceived/points` (T, P, 3), `perceived/valid` (T, P) and
`perceived/material` (P,) (dataset contract in the team brief), written atomically through
`services.sim.dataset`, and its manifest entry's SHA-256 is updated. With `--eval` it also
reports, per object, the Chamfer distance to the ground-truth particles (median over frames)
and the mask IoU against the simulator's segmentation.

Legend: T frames, N ground-truth particles, P perceived slots (the total budget).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field, replace
from pathlib import Path

import cv2
import numpy as np
import torch
from scipy.spatial import cKDTree
from tqdm import tqdm

from services.common.geometry import chamfer
from services.perception.calibration import StereoCalibration
from services.perception.config import ObjectSpec, PerceptionConfig
from services.perception.masks import mask_iou
from services.perception.pipeline import Pipeline

log = logging.getLogger(__name__)


def config_for_episode(ep, masks: str = "sim", min_budget: int = 50) -> PerceptionConfig:
    """A config from an episode's objects: budgets equal the ground-truth particle counts.

    HSV needs colour ranges, so this default is for `masks="sim"` (the simulator's labels).
    """
    counts = {int(i): int(c) for i, c in zip(*np.unique(ep.object_id, return_counts=True))}
    objects = [ObjectSpec(id=int(o["id"]), name=str(o["name"]), material=int(o["material"]),
                          budget=max(min_budget, counts.get(int(o["id"]), min_budget)))
               for o in ep.objects if int(o["material"]) != 0]
    return PerceptionConfig(objects=objects, masks=masks)


class TruthDepth:
    """A depth provider that returns the renderer's depth as disparity (the evaluation oracle)."""

    def __init__(self) -> None:
        self.depth: np.ndarray | None = None
        self.focal_baseline = 1.0

    def configure(self, focal_baseline: float) -> None:
        self.focal_baseline = focal_baseline

    def __call__(self, left, right, roi=None) -> np.ndarray:
        return disparity_from_depth(self.depth, self.focal_baseline)


def disparity_from_depth(depth: np.ndarray, focal_baseline: float) -> np.ndarray:
    """(H, W) disparity from depth, 0 where the depth is not positive and finite."""
    out = np.zeros(depth.shape, np.float32)
    ok = np.isfinite(depth) & (depth > 0)
    out[ok] = focal_baseline / depth[ok]
    return out


METRICS = ("chamfer", "oracle", "surface", "dense", "dense_oracle", "visible", "iou", "depth_err", "depth_valid")
VISIBLE_DEPTH_TOLERANCE = 0.008  # m: a dense truth point is seen where its pixel shows its object this close


@dataclass
class EpisodeAccuracy:
    """Per object name, per frame: Chamfer to the ground-truth particles (`chamfer`), the same for
    the oracle (rendered depth + simulator masks through the same stages: the floor that the
    particle budget, visibility and ground-truth sampling leave), the mean distance from each
    perceived particle to the oracle's dense surface (`surface`: stereo + mask error alone), mask IoU, median |depth error| on the
    object's pixels and the fraction of its pixels with a valid disparity. Metres, except IoU and
    fractions. `absent` counts frames where the object was not perceived.

    Where the episode carries the simulator's dense ground truth (``render.surface``), `dense` is
    the Chamfer distance between the pipeline's full-resolution cloud (every filtered, completed
    masked pixel, before farthest-point sampling) and that dense truth, and `dense_oracle` the
    same for the oracle: accuracy at a density where neither side's sampling is the limit;
    `visible` is the fraction of the dense truth the left camera sees (`visible_fraction`). The
    sparse `chamfer` is bounded below by sampling: two perfect, independent draws of 150 points
    on the same box are 8-18 mm apart by this measure."""

    values: dict[str, dict[str, list[float]]] = field(default_factory=dict)
    absent: dict[str, int] = field(default_factory=dict)

    def add(self, metric: str, name: str, value: float) -> None:
        self.values.setdefault(metric, {}).setdefault(name, []).append(float(value))

    def merge(self, other: EpisodeAccuracy) -> None:
        for metric, per in other.values.items():
            for name, v in per.items():
                self.values.setdefault(metric, {}).setdefault(name, []).extend(v)
        for k, v in other.absent.items():
            self.absent[k] = self.absent.get(k, 0) + v

    def table(self) -> list[dict]:
        """One row per object: medians over frames (mm for distances), IoU min, frame counts."""
        names = sorted({n for per in self.values.values() for n in per} | set(self.absent))
        rows = []
        for name in names:
            def med(metric, scale=1.0):
                v = self.values.get(metric, {}).get(name, [])
                return float(np.median(v) * scale) if v else float("nan")
            cd = self.values.get("chamfer", {}).get(name, [])
            iou = self.values.get("iou", {}).get(name, [])
            rows.append({"object": name, "chamfer_mm": med("chamfer", 1e3),
                         "chamfer_p90_mm": float(np.percentile(cd, 90) * 1e3) if cd else float("nan"),
                         "oracle_mm": med("oracle", 1e3), "surface_mm": med("surface", 1e3),
                         "dense_mm": med("dense", 1e3), "dense_oracle_mm": med("dense_oracle", 1e3),
                         "visible": med("visible"),
                         "iou": med("iou"), "iou_min": float(np.min(iou)) if iou else float("nan"),
                         "depth_err_mm": med("depth_err", 1e3), "depth_valid": med("depth_valid"),
                         "frames": len(cd), "absent": self.absent.get(name, 0)})
        return rows


def _chamfer(a: np.ndarray, b: np.ndarray) -> float:
    return float(chamfer(torch.from_numpy(a[None].astype(np.float32)), torch.from_numpy(b[None].astype(np.float32)))[0])


def perceive_episode(ep, pipeline: Pipeline, evaluate: bool = False, progress: bool = False):
    """Run the pipeline on every rendered frame of an episode.

    Returns:
        (points (T, P, 3) f4, valid (T, P) bool, material (P,) u1, EpisodeAccuracy or None).
    """
    r = ep.render
    if r is None:
        raise ValueError("episode has no render/ data (generate it with `pf datagen --render`)")
    T = r.left.shape[0]
    h, w = r.left.shape[1:3]
    calib = StereoCalibration.rectified(r.K.astype(np.float64), r.baseline, (w, h), r.T_base_cam.astype(np.float64))
    config = pipeline.config
    points = np.zeros((T, config.total_budget, 3), np.float32)
    valid = np.zeros((T, config.total_budget), bool)
    material = None
    acc = EpisodeAccuracy() if evaluate else None
    oracle = None
    if evaluate:
        truth_depth = TruthDepth()
        # no thinning: the oracle's dense cloud is the whole true visible surface
        oracle = Pipeline(replace(config, masks="sim", filters=replace(config.filters, thin=1e6)), depth=truth_depth)
        # the same pipeline at full resolution (no thinning), judged against the dense truth
        full = Pipeline(replace(config, filters=replace(config.filters, thin=1e6))) if r.surface is not None else None
    for t in tqdm(range(T), desc="frames", leave=False, disable=not progress):
        seg = r.segmentation[t]
        result = pipeline(r.left[t], r.right[t], calib, seg if config.masks == "sim" else None)
        points[t], valid[t], material = result.fixed(config)
        if acc is None:
            continue
        truth_depth.depth = r.depth[t]
        best = oracle(r.left[t], r.right[t], calib, seg)
        dense = full(r.left[t], r.right[t], calib, seg if config.masks == "sim" else None) if full else None
        shape = result.labels.shape
        gt_seg = seg if seg.shape == shape else cv2.resize(seg, shape[::-1], interpolation=cv2.INTER_NEAREST)
        gt_depth = r.depth[t] if seg.shape == shape else cv2.resize(r.depth[t], shape[::-1],
                                                                      interpolation=cv2.INTER_NEAREST)
        fb = pipeline.rectifier(calib).camera.focal_baseline
        for obj, ref in zip(result.objects, best.objects):
            pix = (gt_seg == obj.id) & (result.labels == obj.id)
            if pix.any():
                d = result.disparity[pix]
                ok = d > 0
                acc.add("depth_valid", obj.name, ok.mean())
                if ok.any():
                    acc.add("depth_err", obj.name, np.median(np.abs(fb / d[ok] - gt_depth[pix][ok])))
            acc.add("iou", obj.name, mask_iou(result.labels, gt_seg, obj.id))
            truth = ep.points[t][ep.object_id == obj.id]
            if ref.present:
                acc.add("oracle", obj.name, _chamfer(ref.points, truth))
            if not obj.present:
                acc.absent[obj.name] = acc.absent.get(obj.name, 0) + 1
                continue
            acc.add("chamfer", obj.name, _chamfer(obj.points, truth))
            if ref.present:
                acc.add("surface", obj.name, float(cKDTree(ref.dense).query(obj.points)[0].mean()))
        if dense is not None:
            for obj, ref in zip(dense.objects, best.objects):
                surface = r.surface[t][r.surface_object_id == obj.id]
                if len(surface):
                    acc.add("visible", obj.name, visible_fraction(surface, obj.id, r.depth[t], r.segmentation[t],
                                                                  r.K, r.T_base_cam))
                if obj.present and len(surface):
                    acc.add("dense", obj.name, _chamfer_kd(obj.dense, surface))
                if ref.present and len(surface):
                    acc.add("dense_oracle", obj.name, _chamfer_kd(ref.dense, surface))
    return points, valid, material, acc


def visible_fraction(points: np.ndarray, object_id: int, depth: np.ndarray, segmentation: np.ndarray,
                     K: np.ndarray, T_base_cam: np.ndarray, tolerance: float = VISIBLE_DEPTH_TOLERANCE) -> float:
    """Fraction of an object's base-frame ``points`` the camera sees: each projects inside the image
    onto a pixel of the same object whose rendered depth is within ``tolerance`` of its own.
    Approximate for centreline points (a rope's): they lie a radius behind the surface seen."""
    T = T_base_cam.astype(np.float64)
    pc = (points.astype(np.float64) - T[:3, 3]) @ T[:3, :3]  # (P, 3) camera frame
    front = pc[:, 2] > 1e-6
    uv = pc[:, :2] / np.where(front, pc[:, 2], 1.0)[:, None] * [K[0, 0], K[1, 1]] + K[:2, 2]
    u, v = np.round(uv).astype(np.int64).T
    h, w = depth.shape
    inside = front & (u >= 0) & (u < w) & (v >= 0) & (v < h)
    seen = np.zeros(len(points), bool)
    ui, vi = u[inside], v[inside]
    seen[inside] = (segmentation[vi, ui] == object_id) & (np.abs(depth[vi, ui] - pc[inside, 2]) < tolerance)
    return float(seen.mean())


def _chamfer_kd(a: np.ndarray, b: np.ndarray) -> float:
    """`chamfer` (mean NN distance both ways, summed) by k-d trees, for clouds of many thousand points."""
    return float(cKDTree(b).query(a)[0].mean() + cKDTree(a).query(b)[0].mean())


def perceive_dataset(folder: str | Path, config: PerceptionConfig | None = None, evaluate: bool = False,
                     write: bool = True, limit: int | None = None, split: str | None = None) -> EpisodeAccuracy:
    """Perceive every rendered episode of a dataset folder; optionally store and evaluate.

    Args:
        folder: dataset folder with manifest.json.
        config: pipeline config; default `config_for_episode` (sim masks, ground-truth budgets).
        evaluate: compute Chamfer / IoU against the ground truth.
        write: store `perceived/*` in each episode file and update the manifest's checksums.
        limit: at most this many episodes.
        split: only this split.
    """
    from services.sim.dataset import (Perceived, episode_paths, load_manifest, manifest_entry, read_episode,
                                      upsert_entry, write_episode, write_manifest)

    folder = Path(folder)
    paths = episode_paths(folder, split)[:limit]
    total = EpisodeAccuracy()
    pipeline = None
    skipped = 0
    for path in tqdm(paths, desc="episodes", unit="ep"):
        ep = read_episode(path)
        if ep.render is None:
            skipped += 1
            log.warning("%s has no render/ data; skipped", path.name)
            continue
        if pipeline is None or config is None and pipeline.config != config_for_episode(ep):
            pipeline = Pipeline(config or config_for_episode(ep))
        points, valid, material, acc = perceive_episode(ep, pipeline, evaluate)
        if acc is not None:
            total.merge(acc)
        if write:
            ep.perceived = Perceived(points=points, valid=valid, material=material)
            write_episode(path, ep)
            manifest = load_manifest(folder)
            old = next(e for e in manifest["episodes"] if e["file"] == path.name)
            write_manifest(folder, upsert_entry(manifest, manifest_entry(folder, path.name, old["seed"],
                                                                          old["split"], old["frames"])))
        log.info("%s: %d frames, %.0f%% of slots valid", path.name, points.shape[0], 100 * valid.mean())
    if skipped:
        log.warning("%d of %d episodes had no render/ data", skipped, len(paths))
    return total

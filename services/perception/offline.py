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
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import torch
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


@dataclass
class EpisodeAccuracy:
    """Per object name: Chamfer (m) and IoU per frame; frames where it was absent."""

    chamfer: dict[str, list[float]] = field(default_factory=dict)
    iou: dict[str, list[float]] = field(default_factory=dict)
    absent: dict[str, int] = field(default_factory=dict)

    def merge(self, other: EpisodeAccuracy) -> None:
        for mine, theirs in ((self.chamfer, other.chamfer), (self.iou, other.iou)):
            for k, v in theirs.items():
                mine.setdefault(k, []).extend(v)
        for k, v in other.absent.items():
            self.absent[k] = self.absent.get(k, 0) + v

    def table(self) -> list[dict]:
        """One row per object: median Chamfer (mm), median IoU, frames, absent frames."""
        rows = []
        for name in sorted(set(self.chamfer) | set(self.absent)):
            cd = self.chamfer.get(name, [])
            iou = self.iou.get(name, [])
            rows.append({"object": name, "chamfer_mm": float(np.median(cd) * 1e3) if cd else float("nan"),
                         "chamfer_p90_mm": float(np.percentile(cd, 90) * 1e3) if cd else float("nan"),
                         "iou": float(np.median(iou)) if iou else float("nan"),
                         "iou_min": float(np.min(iou)) if iou else float("nan"),
                         "frames": len(cd), "absent": self.absent.get(name, 0)})
        return rows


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
    for t in tqdm(range(T), desc="frames", leave=False, disable=not progress):
        seg = r.segmentation[t]
        result = pipeline(r.left[t], r.right[t], calib, seg if config.masks == "sim" else None)
        points[t], valid[t], material = result.fixed(config)
        if acc is None:
            continue
        gt_seg = (seg if seg.shape == result.labels.shape else
                  cv2.resize(seg, result.labels.shape[::-1], interpolation=cv2.INTER_NEAREST))
        for obj in result.objects:
            truth = ep.points[t][ep.object_id == obj.id]
            if not obj.present:
                acc.absent[obj.name] = acc.absent.get(obj.name, 0) + 1
                continue
            cd = chamfer(torch.from_numpy(obj.points[None]), torch.from_numpy(truth[None].astype(np.float32)))
            acc.chamfer.setdefault(obj.name, []).append(float(cd[0]))
            acc.iou.setdefault(obj.name, []).append(mask_iou(result.labels, gt_seg, obj.id))
    return points, valid, material, acc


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

"""Episode files and dataset manifests: the on-disk contract between sim, perception and world model.

One HDF5 file per episode (``episode_000007.h5``) in a dataset folder with a ``manifest.json``.
The layout is documented in ``docs/dataset.md``. Every write is atomic: the data goes to a
temporary file in the same folder, is flushed and fsynced, then renamed over the target, so a
killed writer never leaves a partial episode under a final name.

Legend: T frames, N object particles, M end-effector (tool) points, A action width (3 per arm),
K arms, H/W image height/width.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import os
import tempfile
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np

from services.common.messages import CLOTH, END_EFFECTOR, GRANULAR, MATERIALS, RIGID, ROPE  # noqa: F401 (re-exported)

log = logging.getLogger(__name__)

GENERATOR_VERSION = "pf-sim-mujoco-1"
FRAME_PERIOD = 0.1
MANIFEST = "manifest.json"
SPLITS = ("train", "val", "test")

# Shared material codes (uint8) from the wire contract; never reuse a code.
MATERIAL_NAMES = dict(MATERIALS)


def episode_filename(index: int) -> str:
    """File name of episode ``index`` inside a dataset folder."""
    if index < 0:
        raise ValueError(f"index must be >= 0, got {index}")
    return f"episode_{index:06d}.h5"


def _check(name: str, arr: np.ndarray, dtype: Any, ndim: int) -> np.ndarray:
    arr = np.ascontiguousarray(arr, dtype=dtype)
    if arr.ndim != ndim:
        raise ValueError(f"{name} must have {ndim} dimensions, got shape {arr.shape}")
    if np.issubdtype(arr.dtype, np.floating) and not np.isfinite(arr).all():
        raise ValueError(f"{name} contains NaN or inf")
    return arr


def _check_fields(record: Any, prefix: str, **arrays: tuple[Any, int]) -> None:
    """Replace each named array field of ``record`` by its ``_check``ed array, in the order given:
    ``name=(dtype, ndim)``, errors naming the field as ``prefix + name``."""
    for name, (dtype, ndim) in arrays.items():
        setattr(record, name, _check(prefix + name, getattr(record, name), dtype, ndim))


@dataclasses.dataclass
class Render:
    """Rendered stereo pair with ground-truth depth and segmentation (left camera).

    Attributes:
        left, right: (T, H, W, 3) uint8 rectified images.
        depth: (T, H, W) float32 metres along the left camera's optical axis.
        segmentation: (T, H, W) int32 object id per pixel, -1 background.
        K: (3, 3) float32 intrinsics shared by both cameras.
        baseline: metres between the two optical centres (right camera at +x of the left).
        T_base_cam: (4, 4) float32 pose of the left camera in the base frame (OpenCV axes).
        surface: optional (T, D, 3) float32 dense ground-truth points of every object per frame
            (`World.surface_points`), for judging perception at a density where the sampling of
            the tracked particles is not the limit; None in files written before it existed.
        surface_object_id: (D,) uint16 object id of each surface point (with ``surface``).
    """

    left: np.ndarray
    right: np.ndarray
    depth: np.ndarray
    segmentation: np.ndarray
    K: np.ndarray
    baseline: float
    T_base_cam: np.ndarray
    surface: np.ndarray | None = None
    surface_object_id: np.ndarray | None = None

    def __post_init__(self) -> None:
        _check_fields(self, "render.", left=(np.uint8, 4), right=(np.uint8, 4), depth=(np.float32, 3),
                      segmentation=(np.int32, 3), K=(np.float32, 2), T_base_cam=(np.float32, 2))
        if self.left.shape != self.right.shape or self.left.shape[-1] != 3:
            raise ValueError(f"render.left/right shapes differ or are not RGB: {self.left.shape}, {self.right.shape}")
        if self.depth.shape != self.left.shape[:3] or self.segmentation.shape != self.left.shape[:3]:
            raise ValueError(f"render.depth/segmentation shape must be {self.left.shape[:3]}")
        if self.K.shape != (3, 3) or self.T_base_cam.shape != (4, 4):
            raise ValueError(f"render.K must be 3x3 and T_base_cam 4x4, got {self.K.shape}, {self.T_base_cam.shape}")
        if not self.baseline > 0:
            raise ValueError(f"render.baseline must be > 0, got {self.baseline}")
        self.baseline = float(self.baseline)
        if (self.surface is None) != (self.surface_object_id is None):
            raise ValueError("render.surface and render.surface_object_id come together")
        if self.surface is not None:
            _check_fields(self, "render.", surface=(np.float32, 3), surface_object_id=(np.uint16, 1))
            T, D, C = self.surface.shape
            if T != self.left.shape[0] or C != 3 or self.surface_object_id.shape != (D,):
                raise ValueError(f"render.surface must be ({self.left.shape[0]}, D, 3) with (D,) ids, got "
                                 f"{self.surface.shape} and {self.surface_object_id.shape}")


@dataclasses.dataclass
class Perceived:
    """Particles estimated by perception (no correspondence with ground truth).

    Attributes:
        points: (T, P, 3) float32 base frame.
        valid: (T, P) bool, False where a slot holds no particle.
        material: (P,) uint8 material code per slot.
    """

    points: np.ndarray
    valid: np.ndarray
    material: np.ndarray

    def __post_init__(self) -> None:
        self.points = _check("perceived.points", np.nan_to_num(np.asarray(self.points, np.float32)), np.float32, 3)
        _check_fields(self, "perceived.", valid=(bool, 2), material=(np.uint8, 1))
        T, P, _ = self.points.shape
        if self.valid.shape != (T, P) or self.material.shape != (P,):
            raise ValueError(f"perceived shapes disagree: points {self.points.shape}, valid {self.valid.shape}, "
                             f"material {self.material.shape}")


#: the layout of episode files written before layouts existed: their builders are today's ``test`` ones
LEGACY_LAYOUT = "test"


@dataclasses.dataclass
class Episode:
    """One recorded episode at one frame per control period.

    Attributes:
        task: task name (``box_pushing``, ``rope`` ...).
        seed: seed that generated the episode; the same seed gives the same episode.
        points: (T, N, 3) float32 ground-truth object particles, fixed correspondence.
        material: (N,) uint8 material code per particle.
        object_id: (N,) uint16 object id per particle (an id of ``objects``).
        objects: list of {"id": int, "name": str, "material": int}.
        tool_points: (T, M, 3) float32 end-effector points (the tool's shape).
        tool_arm: (M,) uint8 arm index of each tool point.
        actions: (T-1, A) float32 commanded end-effector displacement per step, A = 3 * K.
        ee_pose: (T, K, 7) float32 end-effector xyz + quaternion (w, x, y, z) per arm.
        frame_period: seconds between frames.
        generator_version: version string of the generator.
        render: optional rendered stereo data.
        perceived: optional perception output.
        layout: the scene layout the episode was built from (``services.sim.tasks.LAYOUTS``);
            files written before layouts existed lack the attribute and read as ``test``, the
            layout whose builder is the one that made them.
    """

    task: str
    seed: int
    points: np.ndarray
    material: np.ndarray
    object_id: np.ndarray
    objects: list[dict]
    tool_points: np.ndarray
    tool_arm: np.ndarray
    actions: np.ndarray
    ee_pose: np.ndarray
    frame_period: float = FRAME_PERIOD
    generator_version: str = GENERATOR_VERSION
    render: Render | None = None
    perceived: Perceived | None = None
    layout: str = "train"

    def __post_init__(self) -> None:
        if not self.task:
            raise ValueError("task must be a non-empty string")
        self.seed = int(self.seed)
        _check_fields(self, "", points=(np.float32, 3), material=(np.uint8, 1), object_id=(np.uint16, 1),
                      tool_points=(np.float32, 3), tool_arm=(np.uint8, 1), actions=(np.float32, 2),
                      ee_pose=(np.float32, 3))
        T, N, _ = self.points.shape
        K = self.ee_pose.shape[1]
        if T < 2 or self.points.shape[2] != 3:
            raise ValueError(f"points must be (T>=2, N, 3), got {self.points.shape}")
        if self.material.shape != (N,) or self.object_id.shape != (N,):
            raise ValueError(f"material/object_id must be ({N},), got {self.material.shape}, {self.object_id.shape}")
        if self.tool_points.shape[0] != T or self.tool_points.shape[2] != 3:
            raise ValueError(f"tool_points must be ({T}, M, 3), got {self.tool_points.shape}")
        if self.tool_arm.shape != (self.tool_points.shape[1],):
            raise ValueError(f"tool_arm must be ({self.tool_points.shape[1]},), got {self.tool_arm.shape}")
        if self.ee_pose.shape != (T, K, 7) or K < 1:
            raise ValueError(f"ee_pose must be ({T}, K>=1, 7), got {self.ee_pose.shape}")
        if self.actions.shape != (T - 1, 3 * K):
            raise ValueError(f"actions must be ({T - 1}, {3 * K}), got {self.actions.shape}")
        if self.tool_arm.size and int(self.tool_arm.max()) >= K:
            raise ValueError(f"tool_arm refers to arm {int(self.tool_arm.max())} but n_arms is {K}")
        ids = {int(o["id"]) for o in self.objects}
        if not set(np.unique(self.object_id).tolist()) <= ids:
            raise ValueError(f"object_id values {np.unique(self.object_id).tolist()} not all in objects {sorted(ids)}")
        if not self.frame_period > 0:
            raise ValueError(f"frame_period must be > 0, got {self.frame_period}")
        if self.render is not None and self.render.left.shape[0] != T:
            raise ValueError(f"render has {self.render.left.shape[0]} frames, episode has {T}")
        if self.perceived is not None and self.perceived.points.shape[0] != T:
            raise ValueError(f"perceived has {self.perceived.points.shape[0]} frames, episode has {T}")

    @property
    def n_frames(self) -> int:
        return int(self.points.shape[0])

    @property
    def n_arms(self) -> int:
        return int(self.ee_pose.shape[1])


def _fsync_dir(folder: Path) -> None:
    fd = os.open(folder, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _atomic_replace(tmp: Path, path: Path) -> None:
    fd = os.open(tmp, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)
    os.replace(tmp, path)
    _fsync_dir(path.parent)


def _temp_path(path: Path) -> Path:
    fd, name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    return Path(name)


def write_episode(path: str | os.PathLike, ep: Episode) -> Path:
    """Write an episode atomically (temporary file, fsync, rename).

    Args:
        path: target ``.h5`` path; its folder must exist.
        ep: the episode.

    Returns:
        The final path.
    """
    import h5py  # here, not at the top: the simulator service imports this module, never a file

    path = Path(path)
    tmp = _temp_path(path)
    try:
        with h5py.File(tmp, "w") as f:
            f.attrs["task"] = ep.task
            f.attrs["seed"] = ep.seed
            f.attrs["frame_period"] = float(ep.frame_period)
            f.attrs["generator_version"] = ep.generator_version
            f.attrs["n_arms"] = ep.n_arms
            f.attrs["objects_json"] = json.dumps(ep.objects)
            if ep.layout != LEGACY_LAYOUT:  # a task with one layout writes the files it always wrote
                f.attrs["layout"] = ep.layout
            f.create_dataset("particles/points", data=ep.points)
            f.create_dataset("particles/material", data=ep.material)
            f.create_dataset("particles/object_id", data=ep.object_id)
            f.create_dataset("tool/points", data=ep.tool_points)
            f.create_dataset("tool/arm", data=ep.tool_arm)
            f.create_dataset("actions", data=ep.actions)
            f.create_dataset("ee/pose", data=ep.ee_pose)
            if ep.render is not None:
                r = ep.render
                # Images compress well and dominate file size; chunk per frame for random access.
                img = dict(compression="gzip", compression_opts=1, chunks=(1, *r.left.shape[1:]))
                f.create_dataset("render/left", data=r.left, **img)
                f.create_dataset("render/right", data=r.right, **img)
                f.create_dataset("render/depth", data=r.depth, compression="gzip", compression_opts=1,
                                 chunks=(1, *r.depth.shape[1:]))
                f.create_dataset("render/segmentation", data=r.segmentation, compression="gzip",
                                 compression_opts=1, chunks=(1, *r.depth.shape[1:]))
                f.create_dataset("render/K", data=r.K)
                f.create_dataset("render/T_base_cam", data=r.T_base_cam)
                if r.surface is not None:
                    f.create_dataset("render/surface", data=r.surface, compression="gzip", compression_opts=1)
                    f.create_dataset("render/surface_object_id", data=r.surface_object_id)
                f["render"].attrs["baseline"] = r.baseline
            if ep.perceived is not None:
                f.create_dataset("perceived/points", data=ep.perceived.points)
                f.create_dataset("perceived/valid", data=ep.perceived.valid)
                f.create_dataset("perceived/material", data=ep.perceived.material)
        _atomic_replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return path


def read_episode(path: str | os.PathLike, render: bool = True) -> Episode:
    """Read an episode file.

    Args:
        path: ``.h5`` episode file.
        render: load the rendered images if present (they are large); False skips them.

    Raises:
        ValueError: the file lacks a required field or its arrays disagree.
    """
    import h5py

    path = Path(path)
    with h5py.File(path, "r") as f:
        try:
            rend = None
            if render and "render" in f:
                g = f["render"]
                rend = Render(left=g["left"][()], right=g["right"][()], depth=g["depth"][()],
                              segmentation=g["segmentation"][()], K=g["K"][()],
                              baseline=float(g.attrs["baseline"]), T_base_cam=g["T_base_cam"][()],
                              surface=g["surface"][()] if "surface" in g else None,
                              surface_object_id=g["surface_object_id"][()] if "surface_object_id" in g else None)
            perc = None
            if "perceived" in f:
                g = f["perceived"]
                perc = Perceived(points=g["points"][()], valid=g["valid"][()], material=g["material"][()])
            ep = Episode(
                task=str(f.attrs["task"]), seed=int(f.attrs["seed"]),
                points=f["particles/points"][()], material=f["particles/material"][()],
                object_id=f["particles/object_id"][()], objects=json.loads(f.attrs["objects_json"]),
                tool_points=f["tool/points"][()], tool_arm=f["tool/arm"][()],
                actions=f["actions"][()], ee_pose=f["ee/pose"][()],
                frame_period=float(f.attrs["frame_period"]),
                generator_version=str(f.attrs["generator_version"]), render=rend, perceived=perc,
                layout=str(f.attrs.get("layout", LEGACY_LAYOUT)))
        except KeyError as e:
            raise ValueError(f"{path}: missing field {e}") from e
        if int(f.attrs["n_arms"]) != ep.n_arms:
            raise ValueError(f"{path}: attr n_arms={int(f.attrs['n_arms'])} but ee/pose has {ep.n_arms} arms")
    return ep


def file_sha256(path: str | os.PathLike) -> str:
    """Hex SHA-256 of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def assign_split(index: int, total: int, val_fraction: float = 0.1, test_fraction: float = 0.1) -> str:
    """Split of episode ``index`` out of ``total``: a pure function, so resumed runs agree.

    The last ``round(total * test_fraction)`` episodes are test, the ones before them val, the rest
    train; with three or more episodes val and test each get at least one when their fraction > 0.
    """
    if not 0 <= index < total:
        raise ValueError(f"index must be in [0, {total}), got {index}")
    if val_fraction < 0 or test_fraction < 0 or val_fraction + test_fraction >= 1:
        raise ValueError(f"val_fraction + test_fraction must be in [0, 1), got {val_fraction}, {test_fraction}")
    n_test = round(total * test_fraction)
    n_val = round(total * val_fraction)
    if total >= 3:
        n_test = max(n_test, 1 if test_fraction > 0 else 0)
        n_val = max(n_val, 1 if val_fraction > 0 else 0)
    n_test = min(n_test, total - 1)
    n_val = min(n_val, total - 1 - n_test)
    if index >= total - n_test:
        return "test"
    if index >= total - n_test - n_val:
        return "val"
    return "train"


def new_manifest(task: str, materials: Iterable[int], settings: dict, frame_period: float = FRAME_PERIOD,
                 generator_version: str = GENERATOR_VERSION) -> dict:
    """An empty manifest for a dataset of ``task``.

    ``materials`` are the object material codes the task contains (0 end_effector is implied).
    """
    return {"task": task, "frame_period": float(frame_period), "materials": sorted({int(m) for m in materials}),
            "material_names": {str(k): v for k, v in MATERIAL_NAMES.items()},
            "generator_version": generator_version, "settings": dict(settings), "episodes": []}


def write_manifest(folder: str | os.PathLike, manifest: dict) -> Path:
    """Write ``manifest.json`` atomically; episodes are kept sorted by file name."""
    folder = Path(folder)
    manifest = dict(manifest)
    manifest["episodes"] = sorted(manifest["episodes"], key=lambda e: e["file"])
    path = folder / MANIFEST
    tmp = _temp_path(path)
    try:
        tmp.write_text(json.dumps(manifest, indent=1) + "\n")
        _atomic_replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return path


_MANIFEST_KEYS = ("task", "frame_period", "materials", "generator_version", "settings", "episodes")
_ENTRY_KEYS = ("file", "seed", "split", "sha256", "frames")


def load_manifest(folder: str | os.PathLike) -> dict:
    """Read and validate ``manifest.json`` of a dataset folder.

    Raises:
        FileNotFoundError: no manifest.
        ValueError: the manifest lacks keys or has a bad split.
    """
    path = Path(folder) / MANIFEST
    manifest = json.loads(path.read_text())
    missing = [k for k in _MANIFEST_KEYS if k not in manifest]
    if missing:
        raise ValueError(f"{path}: missing keys {missing}")
    for e in manifest["episodes"]:
        lost = [k for k in _ENTRY_KEYS if k not in e]
        if lost:
            raise ValueError(f"{path}: episode entry {e} lacks {lost}")
        if e["split"] not in SPLITS:
            raise ValueError(f"{path}: episode {e['file']} has split {e['split']!r}, expected one of {SPLITS}")
    return manifest


def manifest_entry(folder: str | os.PathLike, file: str, seed: int, split: str, frames: int) -> dict:
    """Manifest entry for an episode file already written in ``folder`` (computes its SHA-256)."""
    if split not in SPLITS:
        raise ValueError(f"split must be one of {SPLITS}, got {split!r}")
    return {"file": file, "seed": int(seed), "split": split, "sha256": file_sha256(Path(folder) / file),
            "frames": int(frames)}


def upsert_entry(manifest: dict, entry: dict) -> dict:
    """Add or replace the entry for ``entry['file']`` in ``manifest`` (in place; returns it)."""
    manifest["episodes"] = [e for e in manifest["episodes"] if e["file"] != entry["file"]] + [entry]
    return manifest


def episode_paths(folder: str | os.PathLike, split: str | None = None) -> list[Path]:
    """Episode files listed in the manifest, optionally of one split, sorted by name."""
    if split is not None and split not in SPLITS:
        raise ValueError(f"split must be one of {SPLITS} or None, got {split!r}")
    folder = Path(folder)
    manifest = load_manifest(folder)
    return sorted(folder / e["file"] for e in manifest["episodes"] if split is None or e["split"] == split)


def verify_dataset(folder: str | os.PathLike, shapes: bool = True) -> list[str]:
    """Check every manifest entry: file present, SHA-256 matches, arrays consistent.

    Returns:
        A list of problems, empty when the dataset is sound.
    """
    folder = Path(folder)
    try:
        manifest = load_manifest(folder)
    except (FileNotFoundError, ValueError, json.JSONDecodeError) as e:
        return [f"manifest: {e}"]
    problems = []
    for e in manifest["episodes"]:
        path = folder / e["file"]
        if not path.exists():
            problems.append(f"{e['file']}: missing")
            continue
        if file_sha256(path) != e["sha256"]:
            problems.append(f"{e['file']}: sha256 mismatch")
            continue
        if not shapes:
            continue
        try:
            ep = read_episode(path, render=False)
        except (ValueError, OSError) as err:
            problems.append(f"{e['file']}: {err}")
            continue
        if ep.n_frames != e["frames"]:
            problems.append(f"{e['file']}: {ep.n_frames} frames, manifest says {e['frames']}")
        if ep.seed != e["seed"] or ep.task != manifest["task"]:
            problems.append(f"{e['file']}: seed/task {ep.seed}/{ep.task} disagree with manifest")
    return problems

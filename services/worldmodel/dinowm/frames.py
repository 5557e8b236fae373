"""Small stereo frames of a dataset's episodes, rendered by replaying them, for the image world model.

Datasets from ``pf datagen`` hold particle tracks and actions but (unless generated with
``--render``) no images. DINO-WM learns from images, so each episode is replayed: the task's world
is rebuilt from the episode's seed (``services.sim.episode.make_world``, the same start state the
generator had) and stepped with the recorded actions; after every step the world's particles must
equal the recorded ones (``REPLAY_TOLERANCE``), otherwise the episode is refused. At every frame
the rig's two cameras render at their working size (640 x 360), rows ``crop_top``..``crop_top +
crop_height`` are kept (the workspace: objects and tools project inside rows 23-359 on every task)
and each image is reduced to ``width`` x ``height`` by area averaging, the anti-aliased reduction
a camera's downscale gives.

Storage, beside the dataset and never inside its files (their checksums stay what the manifest
says): ``<data>/frames-<W>x<H>/`` with ``frames.json`` (size, crop, the reduced camera's K,
baseline and pose, the dataset manifest's hash, per-episode SHA-256) and one
``episode_NNNNNN.h5`` per episode holding ``left`` and ``right`` (T, H, W, 3) uint8, gzip,
chunked per frame. Writes are atomic; a killed run resumes (finished episodes are kept).

Legend: T frames, H/W frame height/width, E episodes.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import multiprocessing as mp
import os
import tempfile
import time
from pathlib import Path

import cv2
import h5py
import numpy as np

from services.sim import dataset as ds

log = logging.getLogger(__name__)

FORMAT = "pf-frames-1"
RENDER_SIZE = (640, 360)      # (width, height) the rig renders at; every crop is of this image
REPLAY_TOLERANCE = 1e-4       # m: a replayed particle may differ this much from the recorded one
INDEX = "frames.json"


@dataclasses.dataclass(frozen=True)
class FrameSpec:
    """What the frames of a dataset look like.

    Attributes:
        width, height: per-eye frame size in pixels.
        crop_top, crop_height: rows of the 640 x 360 render kept before the reduction (all
            columns are kept: the right camera needs the columns left of an object to match it).
    """

    width: int = 256
    height: int = 128
    crop_top: int = 20
    crop_height: int = 320

    def __post_init__(self) -> None:
        if not (16 <= self.width <= RENDER_SIZE[0] and 8 <= self.height <= RENDER_SIZE[1]):
            raise ValueError(f"frame size must be within 16x8..{RENDER_SIZE[0]}x{RENDER_SIZE[1]}, "
                             f"got {self.width}x{self.height}")
        if self.crop_top < 0 or self.crop_height < 8 or self.crop_top + self.crop_height > RENDER_SIZE[1]:
            raise ValueError(f"crop rows {self.crop_top}..{self.crop_top + self.crop_height} must lie in "
                             f"0..{RENDER_SIZE[1]}")
        aspect = RENDER_SIZE[0] / self.crop_height
        if abs(self.width / self.height - aspect) > 0.02 * aspect:
            raise ValueError(f"width/height {self.width}x{self.height} must keep the crop's aspect "
                             f"{RENDER_SIZE[0]}:{self.crop_height} (square pixels)")

    @property
    def folder_name(self) -> str:
        return f"frames-{self.width}x{self.height}"

    @property
    def scale(self) -> float:
        """Frame pixels per render pixel."""
        return self.width / RENDER_SIZE[0]

    def intrinsics(self, K_render: np.ndarray) -> np.ndarray:
        """(3, 3) intrinsics of a frame, from those of the 640 x 360 render (crop, then scale;
        pixel centres at integer coordinates)."""
        s = self.scale
        K = np.asarray(K_render, np.float64).copy()
        K[0, 0] *= s
        K[1, 1] *= s
        K[0, 2] = (K[0, 2] + 0.5) * s - 0.5
        K[1, 2] = (K[1, 2] - self.crop_top + 0.5) * s - 0.5
        return K

    def reduce(self, image: np.ndarray) -> np.ndarray:
        """(360, 640, 3) render -> (H, W, 3) frame."""
        rows = image[self.crop_top:self.crop_top + self.crop_height]
        return cv2.resize(rows, (self.width, self.height), interpolation=cv2.INTER_AREA)


@dataclasses.dataclass
class Camera:
    """The reduced rectified stereo rig of a frame folder: (3, 3) K, baseline (m), (4, 4) left pose."""

    K: np.ndarray
    baseline: float
    T_base_cam: np.ndarray


class ReplayError(ValueError):
    """An episode could not be replayed to the particles it recorded."""


class FrameRenderer:
    """Renders the rig's two colour images of a World and reduces them to a `FrameSpec`; one per
    process (it owns a GL context)."""

    def __init__(self, spec: FrameSpec):
        self.spec = spec
        self._renderer = None
        self._model = None

    def __call__(self, world) -> tuple[np.ndarray, np.ndarray]:
        """(left, right), each (H, W, 3) uint8."""
        import mujoco

        from services.sim.render import CAMERAS
        if self._model is not world.model:
            self.close()
            self._renderer = mujoco.Renderer(world.model, RENDER_SIZE[1], RENDER_SIZE[0])
            self._model = world.model
        out = []
        for cam in CAMERAS:
            self._renderer.update_scene(world.data, cam)
            out.append(self.spec.reduce(self._renderer.render()))
        return out[0], out[1]

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
        self._renderer = self._model = None


def camera(spec: FrameSpec) -> Camera:
    """The rig of frames of ``spec`` (the simulator's ZED-2i-like pair, cropped and reduced)."""
    from services.sim.render import BASELINE, camera_pose, intrinsics
    return Camera(K=spec.intrinsics(intrinsics(*RENDER_SIZE)), baseline=BASELINE, T_base_cam=camera_pose(0))


def replay_frames(ep: ds.Episode, renderer: FrameRenderer) -> tuple[np.ndarray, np.ndarray]:
    """Replay a generated episode and render every frame.

    Returns:
        (left, right), each (T, H, W, 3) uint8.

    Raises:
        ReplayError: the replayed particles drift from the recorded ones (not a simulator
            episode of this generator, or a different simulator version).
    """
    from services.sim.episode import make_world
    if ep.generator_version != ds.GENERATOR_VERSION:
        raise ReplayError(f"episode seed {ep.seed} was made by {ep.generator_version!r}; only "
                          f"{ds.GENERATOR_VERSION!r} episodes replay")
    world, _, _ = make_world(ep.task, ep.seed)
    T = ep.n_frames
    left = np.empty((T, renderer.spec.height, renderer.spec.width, 3), np.uint8)
    right = np.empty_like(left)
    for t in range(T):
        if t > 0:
            world.step(ep.actions[t - 1])
        err = float(np.abs(world.particles() - ep.points[t]).max())
        if err > REPLAY_TOLERANCE:
            raise ReplayError(f"{ep.task} seed {ep.seed}: replayed particles are {err * 1000:.2f} mm from the "
                              f"recorded ones at frame {t} (tolerance {REPLAY_TOLERANCE * 1000:g} mm)")
        left[t], right[t] = renderer(world)
    return left, right


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _write_atomic_h5(path: Path, left: np.ndarray, right: np.ndarray) -> None:
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        with h5py.File(tmp, "w") as f:
            for name, arr in (("left", left), ("right", right)):
                f.create_dataset(name, data=arr, compression="gzip", compression_opts=1,
                                 chunks=(1, *arr.shape[1:]))
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _write_index(folder: Path, index: dict) -> None:
    tmp = folder / f".{INDEX}.tmp"
    tmp.write_text(json.dumps(index, indent=1) + "\n")
    os.replace(tmp, folder / INDEX)


_RENDERER: FrameRenderer | None = None


def _render_one(job: tuple) -> dict:
    """Replay and write one episode's frames (runs in a worker process)."""
    global _RENDERER
    src, dst, spec = job
    if _RENDERER is None or _RENDERER.spec != spec:
        _RENDERER = FrameRenderer(spec)
    t0 = time.perf_counter()
    try:
        left, right = replay_frames(ds.read_episode(src, render=False), _RENDERER)
    except (ReplayError, FloatingPointError, ValueError, OSError) as exc:
        return {"file": Path(src).name, "error": f"{type(exc).__name__}: {exc}"}
    _write_atomic_h5(Path(dst), left, right)
    return {"file": Path(src).name, "sha256": _sha256(Path(dst)), "seconds": time.perf_counter() - t0}


def _worker_init() -> None:
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    os.environ.setdefault("LP_NUM_THREADS", "1")


def frames_folder(data_dir: str | os.PathLike, spec: FrameSpec) -> Path:
    return Path(data_dir) / spec.folder_name


def ensure_frames(data_dir: str | os.PathLike, spec: FrameSpec, split: str | None = None, workers: int = 1,
                  progress: bool = False) -> Path:
    """Render the frames of the episodes of ``split`` (all when None) that are not rendered yet.

    Returns:
        The frames folder.

    Raises:
        ReplayError: some episodes could not be replayed (the others are written and listed).
    """
    from services.worldmodel.checkpoint import manifest_sha256
    data_dir = Path(data_dir)
    folder = frames_folder(data_dir, spec)
    folder.mkdir(exist_ok=True)
    for tmp in folder.glob(".*.tmp"):
        tmp.unlink()
    sha = manifest_sha256(data_dir)
    cam = camera(spec)
    index = {"format": FORMAT, "spec": dataclasses.asdict(spec), "render_size": list(RENDER_SIZE),
             "K": cam.K.tolist(), "baseline": cam.baseline, "T_base_cam": np.asarray(cam.T_base_cam).tolist(),
             "episodes": {}}
    if (folder / INDEX).exists():
        old = json.loads((folder / INDEX).read_text())
        if old.get("format") != FORMAT or old.get("spec") != index["spec"]:
            raise ValueError(f"{folder} holds frames of another format or size; remove it")
        index["episodes"] = {f: e for f, e in old["episodes"].items() if (folder / f).exists()}
    manifest = ds.load_manifest(data_dir)
    entries = {e["file"]: e for e in manifest["episodes"]}
    # an episode regenerated since its frames were made (new checksum) is rendered again
    index["episodes"] = {f: e for f, e in index["episodes"].items()
                         if f in entries and e.get("episode_sha256") == entries[f]["sha256"]}
    index["dataset_manifest_sha256"] = sha
    wanted = [p for p in ds.episode_paths(data_dir, split)]
    jobs = [(str(p), str(folder / p.name), spec) for p in wanted if p.name not in index["episodes"]]
    if not jobs:
        _write_index(folder, index)
        return folder
    log.info("rendering %d episodes' frames (%dx%d) into %s", len(jobs), spec.width, spec.height, folder)
    from tqdm import tqdm
    bar = tqdm(total=len(jobs), desc=f"frames {spec.width}x{spec.height}", unit="ep", disable=not progress)
    pool = None
    failed = []
    try:
        if workers <= 1 or len(jobs) == 1:
            results = map(_render_one, jobs)
        else:  # a fresh forkserver: a child forked from a process that used software GL deadlocks
            pool = mp.get_context("forkserver").Pool(min(workers, len(jobs)), initializer=_worker_init)
            results = pool.imap_unordered(_render_one, jobs)
        for r in results:
            bar.update(1)
            if "error" in r:
                failed.append(r)
                log.error("frames of %s: %s", r["file"], r["error"])
                continue
            index["episodes"][r["file"]] = {"sha256": r["sha256"], "episode_sha256": entries[r["file"]]["sha256"]}
            _write_index(folder, index)
    finally:
        bar.close()
        if pool is not None:
            pool.terminate()
            pool.join()
    _write_index(folder, index)
    if failed:
        raise ReplayError(f"{len(failed)} of {len(jobs)} episodes could not be rendered: "
                          + "; ".join(f"{r['file']}: {r['error']}" for r in failed[:3]))
    return folder


def read_frames(folder: str | os.PathLike, episode_file: str) -> tuple[np.ndarray, np.ndarray]:
    """(left, right) (T, H, W, 3) uint8 of one episode from a frames folder."""
    path = Path(folder) / episode_file
    if not path.exists():
        raise FileNotFoundError(f"no frames for {episode_file} in {folder} (render them with ensure_frames)")
    with h5py.File(path, "r") as f:
        return f["left"][()], f["right"][()]


def read_camera(folder: str | os.PathLike) -> Camera:
    """The rig recorded in a frames folder's index."""
    index = json.loads((Path(folder) / INDEX).read_text())
    return Camera(K=np.array(index["K"]), baseline=float(index["baseline"]), T_base_cam=np.array(index["T_base_cam"]))

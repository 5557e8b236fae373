"""Our episode datasets as LeRobotDataset v3.0 and back (`pf data export|import --format lerobot`).

A LeRobotDataset v3.0 folder (the format of huggingface/lerobot, `codebase_version` "v3.0") holds:

```
meta/info.json                               codebase_version, fps, features (dtype, shape, names), path templates
meta/stats.json                              min / max / mean / std / count per numeric feature, over all frames
meta/tasks.parquet                           one row per task string (the pandas index) with its task_index
meta/episodes/chunk-000/file-000.parquet     per episode: episode_index, tasks, length, data/chunk_index,
                                             data/file_index, dataset_from_index, dataset_to_index, videos/...
data/chunk-000/file-000.parquet              one row per frame: the features below + timestamp, frame_index,
                                             episode_index, index, task_index
videos/observation.images.left/chunk-000/file-000.mp4   the left frames of every episode, one after another
meta/particleformer.json                     what our layout has beyond LeRobot's: manifest, seeds, objects, splits, layouts
```

Features (T frames, N particles, M tool points, K arms): `observation.particles` (N, 3) float32,
`observation.material` (N,) uint8, `observation.object_id` (N,) uint16, `observation.tool_points` (M, 3)
float32, `observation.tool_arm` (M,) uint8, `observation.state` (7K,) float32 (each arm's end-effector xyz +
quaternion w x y z), `action` (3K,) float32 (the commanded displacement from this frame to the next; the
last frame of an episode has none and carries zeros), for a `pf collect`ed dataset what perception saw
(`observation.perceived.particles` (P, 3) float32, `.valid` (P,) bool, `.material` (P,) uint8), and, where
the dataset was rendered,
`observation.images.left` / `.right` as video. Point clouds are fixed-shape float32 features: every frame of
a dataset has the same N (true of each task, docs/dataset.md).

The parquet files are written with pyarrow alone (the `datasets` library and lerobot are not needed to
export); lerobot reads them with `datasets` cast to the features of `meta/info.json`
(`hf_features_spec`). `import_lerobot` reads such a folder back into our HDF5 layout; numeric arrays,
objects, seeds, splits and the task come back bit for bit (the videos are lossy and are not imported:
an imported dataset has no `render/`).
"""

from __future__ import annotations

import json
import logging
import shutil
from pathlib import Path

import numpy as np

from services.sim import dataset as ds

log = logging.getLogger(__name__)

CODEBASE_VERSION = "v3.0"
CHUNKS_SIZE = 1000
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
TASKS_PATH = "meta/tasks.parquet"
INFO_PATH = "meta/info.json"
STATS_PATH = "meta/stats.json"
PF_META_PATH = "meta/particleformer.json"
ROBOT_TYPE = "particleformer_sim"
VIDEO_CODEC = "mp4v"  # MPEG-4 part 2 through OpenCV (a project dependency); ffmpeg and PyAV decode it
VIDEO_KEYS = {"left": "observation.images.left", "right": "observation.images.right"}
#: one instruction per task, the LeRobot task string of its episodes
TASK_TEXT = {
    "box_pushing": "push the box to the goal pose",
    "rope": "push the rope into the goal shape",
    "granular": "push the granular pile into the goal region",
    "cloth": "move the cloth by one grasped corner",
    "cloth_gathering": "lift the cloth to gather the grains on it",
    "rope_maneuver": "drive the rope held at both ends around the box",
    "rope_sweeping": "sweep the grains with the rope held at both ends",
}
INDEX_FEATURES = {
    "timestamp": {"dtype": "float32", "shape": [1], "names": None},
    "frame_index": {"dtype": "int64", "shape": [1], "names": None},
    "episode_index": {"dtype": "int64", "shape": [1], "names": None},
    "index": {"dtype": "int64", "shape": [1], "names": None},
    "task_index": {"dtype": "int64", "shape": [1], "names": None},
}


def features_for(n: int, m: int, k: int, image_shape: tuple[int, int] | None, fps: int,
                 perceived: int | None = None) -> dict:
    """The `features` of `meta/info.json` for N particles, M tool points, K arms (and H x W video, and P
    perceived particle slots of a `pf collect`ed dataset: ``perceived``)."""
    state_names = [f"{arm}_{c}" for arm in range(k) for c in ("x", "y", "z", "qw", "qx", "qy", "qz")]
    feats = {
        "observation.particles": {"dtype": "float32", "shape": [n, 3], "names": ["particle", "xyz"]},
        "observation.material": {"dtype": "uint8", "shape": [n], "names": ["particle"]},
        "observation.object_id": {"dtype": "uint16", "shape": [n], "names": ["particle"]},
        "observation.tool_points": {"dtype": "float32", "shape": [m, 3], "names": ["tool_point", "xyz"]},
        "observation.tool_arm": {"dtype": "uint8", "shape": [m], "names": ["tool_point"]},
        "observation.state": {"dtype": "float32", "shape": [7 * k], "names": state_names},
        "action": {"dtype": "float32", "shape": [3 * k],
                   "names": [f"{arm}_d{c}" for arm in range(k) for c in ("x", "y", "z")]},
    }
    if perceived is not None:
        feats.update(perceived_features(perceived))
    if image_shape is not None:
        h, w = image_shape
        for key in VIDEO_KEYS.values():
            feats[key] = {"dtype": "video", "shape": [h, w, 3], "names": ["height", "width", "channels"],
                          "info": {"video.height": h, "video.width": w, "video.codec": "mpeg4",
                                   "video.pix_fmt": "yuv420p", "video.is_depth_map": False, "video.fps": fps,
                                   "video.channels": 3, "has_audio": False}}
    return {**feats, **INDEX_FEATURES}


def perceived_features(p: int) -> dict:
    """What perception saw in a `pf collect`ed dataset (P slots, `valid` where a slot holds a particle)."""
    return {
        "observation.perceived.particles": {"dtype": "float32", "shape": [p, 3], "names": ["slot", "xyz"]},
        "observation.perceived.valid": {"dtype": "bool", "shape": [p], "names": ["slot"]},
        "observation.perceived.material": {"dtype": "uint8", "shape": [p], "names": ["slot"]},
    }


def hf_features_spec(features: dict) -> dict:
    """The Hugging Face `datasets` features (as `Features.to_dict()` spells them) that lerobot derives from
    `info.json`'s features: shape (1,) a Value, (k,) a fixed-length List, (a, b) an Array2D; videos are
    not in the parquet."""
    out = {}
    for key, ft in features.items():
        shape, dtype = list(ft["shape"]), ft["dtype"]
        if dtype in ("video", "image"):
            continue
        if shape == [1]:
            out[key] = {"dtype": dtype, "_type": "Value"}
        elif len(shape) == 1:
            out[key] = {"feature": {"dtype": dtype, "_type": "Value"}, "length": shape[0], "_type": "List"}
        elif len(shape) == 2:
            out[key] = {"shape": shape, "dtype": dtype, "_type": "Array2D"}
        else:
            raise ValueError(f"feature {key}: shape {shape} is not exported (1-D or 2-D only)")
    return out


def _column(values: np.ndarray):
    """A pyarrow column from (F, ...) frames: scalars, fixed-size lists (F, k), lists of lists (F, a, b)."""
    import pyarrow as pa

    values = np.ascontiguousarray(values)
    if values.ndim == 1:
        return pa.array(values)
    if values.ndim == 2:
        return pa.FixedSizeListArray.from_arrays(pa.array(values.reshape(-1)), values.shape[1])
    f, a, b = values.shape  # Array2D's storage: a list of lists
    inner = pa.ListArray.from_arrays(pa.array(np.arange(0, f * a * b + 1, b, dtype=np.int32)),
                                     pa.array(values.reshape(-1)))
    return pa.ListArray.from_arrays(pa.array(np.arange(0, f * a + 1, a, dtype=np.int32)), inner)


def _write_parquet(path: Path, columns: dict, hf_features: dict | None = None) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    table = pa.table(columns)
    if hf_features is not None:
        table = table.replace_schema_metadata({"huggingface": json.dumps({"info": {"features": hf_features}})})
    path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(table, path)


def _tasks_table(tasks: list[str]):
    """`meta/tasks.parquet` as lerobot writes it with pandas: the task strings are the frame's index."""
    import pyarrow as pa

    pandas_meta = {
        "index_columns": ["__index_level_0__"], "column_indexes": [],
        "columns": [{"name": "task_index", "field_name": "task_index", "pandas_type": "int64",
                     "numpy_type": "int64", "metadata": None},
                    {"name": None, "field_name": "__index_level_0__", "pandas_type": "unicode",
                     "numpy_type": "object", "metadata": None}],
        "creator": {"library": "pyarrow", "version": pa.__version__}, "pandas_version": "2.2.0",
    }
    table = pa.table({"task_index": pa.array(range(len(tasks)), pa.int64()), "__index_level_0__": pa.array(tasks)})
    return table.replace_schema_metadata({"pandas": json.dumps(pandas_meta)})


def _stats(frames: dict[str, np.ndarray]) -> dict:
    """min / max / mean / std / count over the frame axis, keeping each feature's shape (as lerobot's
    compute_stats does for non-image features)."""
    out = {}
    for key, v in frames.items():
        v64 = v.astype(np.float64)
        out[key] = {"min": v64.min(axis=0).tolist(), "max": v64.max(axis=0).tolist(),
                    "mean": v64.mean(axis=0).tolist(), "std": v64.std(axis=0).tolist(), "count": [len(v)]}
    return out


def _write_video(path: Path, frames: np.ndarray, fps: int) -> None:
    """(F, H, W, 3) RGB frames into one MPEG-4 file."""
    import cv2

    path.parent.mkdir(parents=True, exist_ok=True)
    f, h, w, _ = frames.shape
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*VIDEO_CODEC), fps, (w, h))
    if not writer.isOpened():
        raise RuntimeError(f"OpenCV cannot write {VIDEO_CODEC} video to {path}")
    try:
        for frame in frames:
            writer.write(np.ascontiguousarray(frame[:, :, ::-1]))  # OpenCV wants BGR
    finally:
        writer.release()


def export_lerobot(src: str | Path, dst: str | Path, video: bool = True, overwrite: bool = False) -> dict:
    """Write the dataset folder ``src`` (generated or `pf collect`ed) as a LeRobotDataset v3.0 in ``dst``.

    Args:
        video: write the stereo frames of a rendered dataset as videos (False: numbers only).
        overwrite: replace an existing ``dst``.

    Returns:
        `meta/info.json` as written.

    Raises:
        FileExistsError: ``dst`` exists and ``overwrite`` is False.
        ValueError: episodes disagree on N, M or K (a LeRobot feature has one shape).
    """
    src, dst = Path(src), Path(dst)
    manifest = ds.load_manifest(src)
    if dst.exists():
        if not overwrite:
            raise FileExistsError(f"{dst} exists; remove it or pass --overwrite")
        shutil.rmtree(dst)
    entries = sorted(manifest["episodes"], key=lambda e: e["file"])
    if not entries:
        raise ValueError(f"{src}: the manifest lists no episodes")
    fps = int(round(1.0 / float(manifest["frame_period"])))
    episodes = [ds.read_episode(src / e["file"], render=video) for e in entries]
    first = episodes[0]
    shape = (first.points.shape[1], first.tool_points.shape[1], first.n_arms)
    for e, ep in zip(entries, episodes, strict=True):
        if (ep.points.shape[1], ep.tool_points.shape[1], ep.n_arms) != shape:
            raise ValueError(f"{e['file']}: N, M, K = {(ep.points.shape[1], ep.tool_points.shape[1], ep.n_arms)}, "
                             f"the first episode has {shape}: a LeRobot feature has one shape")
    rendered = video and all(ep.render is not None for ep in episodes)
    image_shape = tuple(first.render.left.shape[1:3]) if rendered else None
    slots = {ep.perceived.points.shape[1] if ep.perceived is not None else None for ep in episodes}
    if len(slots) > 1:
        raise ValueError(f"{src}: episodes disagree on perception's slots ({sorted(map(str, slots))}): a LeRobot "
                         "feature has one shape")
    features = features_for(*shape, image_shape, fps, perceived=slots.pop())
    tasks = sorted({TASK_TEXT.get(ep.task, ep.task) for ep in episodes})

    cols: dict[str, list[np.ndarray]] = {k: [] for k in features if features[k]["dtype"] != "video"}
    ep_rows: dict[str, list] = {"episode_index": [], "tasks": [], "length": [], "data/chunk_index": [],
                                "data/file_index": [], "dataset_from_index": [], "dataset_to_index": [],
                                "meta/episodes/chunk_index": [], "meta/episodes/file_index": []}
    video_rows: dict[str, list] = {}
    start = 0
    for i, ep in enumerate(episodes):
        t = ep.n_frames
        task_text = TASK_TEXT.get(ep.task, ep.task)
        cols["observation.particles"].append(ep.points)  # (T, N, 3)
        cols["observation.material"].append(np.broadcast_to(ep.material, (t, *ep.material.shape)))
        cols["observation.object_id"].append(np.broadcast_to(ep.object_id, (t, *ep.object_id.shape)))
        cols["observation.tool_points"].append(ep.tool_points)
        cols["observation.tool_arm"].append(np.broadcast_to(ep.tool_arm, (t, *ep.tool_arm.shape)))
        cols["observation.state"].append(ep.ee_pose.reshape(t, -1))  # (T, 7K)
        if ep.perceived is not None:
            cols["observation.perceived.particles"].append(ep.perceived.points)  # (T, P, 3)
            cols["observation.perceived.valid"].append(ep.perceived.valid)  # (T, P)
            cols["observation.perceived.material"].append(np.broadcast_to(ep.perceived.material,
                                                                          (t, *ep.perceived.material.shape)))
        cols["action"].append(np.vstack([ep.actions, np.zeros((1, ep.actions.shape[1]), np.float32)]))  # (T, 3K)
        cols["timestamp"].append((np.arange(t) / fps).astype(np.float32))
        cols["frame_index"].append(np.arange(t, dtype=np.int64))
        cols["episode_index"].append(np.full(t, i, np.int64))
        cols["index"].append(np.arange(start, start + t, dtype=np.int64))
        cols["task_index"].append(np.full(t, tasks.index(task_text), np.int64))
        for name, value in (("episode_index", i), ("tasks", [task_text]), ("length", t), ("data/chunk_index", 0),
                            ("data/file_index", 0), ("dataset_from_index", start), ("dataset_to_index", start + t),
                            ("meta/episodes/chunk_index", 0), ("meta/episodes/file_index", 0)):
            ep_rows[name].append(value)
        if rendered:
            for key in VIDEO_KEYS.values():
                for part, value in (("chunk_index", 0), ("file_index", 0), ("from_timestamp", start / fps),
                                    ("to_timestamp", (start + t) / fps)):
                    video_rows.setdefault(f"videos/{key}/{part}", []).append(value)
        start += t
    frames = {k: np.concatenate(v) for k, v in cols.items()}
    hf = hf_features_spec(features)
    _write_parquet(dst / DATA_PATH.format(chunk_index=0, file_index=0),
                   {k: _column(v) for k, v in frames.items()}, hf)
    import pyarrow as pa

    _write_parquet(dst / EPISODES_PATH.format(chunk_index=0, file_index=0),
                   {k: pa.array(v) for k, v in {**ep_rows, **video_rows}.items()})
    import pyarrow.parquet as pq

    pq.write_table(_tasks_table(tasks), dst / TASKS_PATH)
    if rendered:
        for side, key in VIDEO_KEYS.items():
            _write_video(dst / VIDEO_PATH.format(video_key=key, chunk_index=0, file_index=0),
                         np.concatenate([getattr(ep.render, side) for ep in episodes]), fps)
    numeric = {k: v for k, v in frames.items() if k not in INDEX_FEATURES or k == "timestamp"}
    (dst / STATS_PATH).write_text(json.dumps(_stats(numeric)) + "\n")
    info = {
        "codebase_version": CODEBASE_VERSION, "robot_type": ROBOT_TYPE, "total_episodes": len(episodes),
        "total_frames": start, "total_tasks": len(tasks), "chunks_size": CHUNKS_SIZE,
        "data_files_size_in_mb": 100, "video_files_size_in_mb": 200, "fps": fps,
        "splits": {"train": f"0:{len(episodes)}"}, "data_path": DATA_PATH,
        "video_path": VIDEO_PATH if rendered else None, "features": features,
    }
    (dst / INFO_PATH).write_text(json.dumps(info, indent=2) + "\n")
    pf_meta = {"manifest": {k: v for k, v in manifest.items() if k != "episodes"},
               "episodes": [{"file": e["file"], "split": e["split"], "seed": ep.seed, "task": ep.task,
                             "objects": ep.objects, "frame_period": ep.frame_period,
                             "generator_version": ep.generator_version, "layout": ep.layout}
                            for e, ep in zip(entries, episodes, strict=True)]}
    (dst / PF_META_PATH).write_text(json.dumps(pf_meta, indent=1) + "\n")
    log.info("exported %d episodes (%d frames) of %s to %s", len(episodes), start, src, dst)
    return info


def _read_frames(root: Path, info: dict) -> dict[str, np.ndarray]:
    """Every frame of every data file, as numpy arrays in the features' dtypes and shapes."""
    import pyarrow.parquet as pq

    files = sorted((root / "data").glob("chunk-*/file-*.parquet"))
    if not files:
        raise ValueError(f"{root}: no data/chunk-*/file-*.parquet")
    tables = [pq.read_table(f) for f in files]
    out = {}
    for key, ft in info["features"].items():
        if ft["dtype"] in ("video", "image"):
            continue
        parts = []
        for table in tables:
            col = table.column(key).combine_chunks()
            for _ in range(0 if ft["shape"] == [1] else len(ft["shape"])):  # (k,): one list level; (a, b): two
                col = col.flatten()
            parts.append(col.to_numpy(zero_copy_only=False))
        flat = np.concatenate(parts).astype(np.dtype(ft["dtype"]), copy=False)
        shape = [] if ft["shape"] == [1] else list(ft["shape"])
        out[key] = flat.reshape(-1, *shape)
    return out


def import_lerobot(src: str | Path, dst: str | Path, overwrite: bool = False) -> dict:
    """Read the LeRobotDataset v3.0 ``src`` (one written by `export_lerobot`, or any with the features of
    `features_for`) into our layout in ``dst``: one HDF5 file per episode and a manifest, so that `pf train`
    trains on it.

    Returns:
        the manifest written.

    Raises:
        ValueError: not a v3.0 dataset, or a feature we need is missing.
    """
    src, dst = Path(src), Path(dst)
    info = json.loads((src / INFO_PATH).read_text())
    if info.get("codebase_version") != CODEBASE_VERSION:
        raise ValueError(f"{src}: codebase_version {info.get('codebase_version')!r}, expected {CODEBASE_VERSION!r}")
    need = ["observation.particles", "observation.material", "observation.object_id", "observation.tool_points",
            "observation.tool_arm", "observation.state", "action"]
    missing = [k for k in need if k not in info["features"]]
    if missing:
        raise ValueError(f"{src}: features {missing} are missing; a particle dataset needs {need}")
    if dst.exists():
        if not overwrite:
            raise FileExistsError(f"{dst} exists; remove it or pass --overwrite")
        shutil.rmtree(dst)
    dst.mkdir(parents=True)
    frames = _read_frames(src, info)
    pf_meta_path = src / PF_META_PATH
    pf_meta = json.loads(pf_meta_path.read_text()) if pf_meta_path.exists() else None
    import pyarrow.parquet as pq

    tasks = pq.read_table(src / TASKS_PATH).to_pydict()
    task_of = dict(zip(tasks["task_index"], tasks["__index_level_0__"], strict=True))
    episode_index = frames["episode_index"]
    n_eps = int(info["total_episodes"])
    frame_period = 1.0 / float(info["fps"])
    manifest_base = pf_meta["manifest"] if pf_meta else None
    entries = []
    task_name = ""
    for i in range(n_eps):
        rows = np.flatnonzero(episode_index == i)
        rows = rows[np.argsort(frames["frame_index"][rows], kind="stable")]
        meta = pf_meta["episodes"][i] if pf_meta else None
        k = info["features"]["observation.state"]["shape"][0] // 7
        material = frames["observation.material"][rows[0]]
        object_id = frames["observation.object_id"][rows[0]]
        objects = meta["objects"] if meta else [
            {"id": int(o), "name": f"object_{int(o)}", "material": int(material[object_id == o][0])}
            for o in np.unique(object_id)]
        task_name = meta["task"] if meta else task_of[int(frames["task_index"][rows[0]])]
        ep = ds.Episode(
            task=task_name, seed=meta["seed"] if meta else i,
            points=frames["observation.particles"][rows], material=material, object_id=object_id,
            objects=objects, tool_points=frames["observation.tool_points"][rows],
            tool_arm=frames["observation.tool_arm"][rows[0]], actions=frames["action"][rows[:-1]],
            ee_pose=frames["observation.state"][rows].reshape(len(rows), k, 7),
            frame_period=meta["frame_period"] if meta else frame_period,
            generator_version=meta["generator_version"] if meta else f"lerobot-{CODEBASE_VERSION}",
            layout=meta.get("layout", ds.LEGACY_LAYOUT) if meta else ds.LEGACY_LAYOUT)
        if "observation.perceived.particles" in frames:
            ep.perceived = ds.Perceived(points=frames["observation.perceived.particles"][rows],
                                        valid=frames["observation.perceived.valid"][rows],
                                        material=frames["observation.perceived.material"][rows[0]])
        file = meta["file"] if meta else ds.episode_filename(i)
        ds.write_episode(dst / file, ep)
        split = meta["split"] if meta else ds.assign_split(i, n_eps)
        entries.append(ds.manifest_entry(dst, file, ep.seed, split, ep.n_frames))
    if manifest_base is not None:
        manifest = {**manifest_base, "episodes": entries}
    else:
        materials = sorted({int(x) for x in np.unique(frames["observation.material"])} - {ds.END_EFFECTOR})
        manifest = {**ds.new_manifest(task_name, materials, {"source": f"lerobot {src}"}, frame_period),
                    "episodes": entries}
    ds.write_manifest(dst, manifest)
    log.info("imported %d episodes from %s into %s", n_eps, src, dst)
    return manifest

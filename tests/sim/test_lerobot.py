"""`pf data export --format lerobot` and `pf data import --format lerobot`: the LeRobotDataset v3.0 format
as lerobot's loader reads it (info.json, the parquet files through Hugging Face `datasets` with the declared
features, indices consistent with meta/episodes, tasks, stats, videos), values equal to ours, and a round
trip back into our layout that is bit for bit; a `LeRobotDataset` load where lerobot imports."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import numpy as np
import pytest

from services.sim import dataset as ds
from services.sim.datagen import DatagenConfig, generate
from services.sim.lerobot import (CODEBASE_VERSION, DATA_PATH, EPISODES_PATH, TASK_TEXT, VIDEO_KEYS,
                                  hf_features_spec)
from tests.conftest import REPO, pf_command

EPISODES, FRAMES = 3, 4


@pytest.fixture(scope="module")
def exported(tmp_path_factory) -> tuple[Path, Path, dict]:
    """A rendered box_pushing dataset (3 episodes of 4 frames, 64 x 48 images) and its export."""
    root = tmp_path_factory.mktemp("lerobot")
    src, out = root / "pf", root / "lerobot"
    generate(DatagenConfig("box_pushing", episodes=EPISODES, out=str(src), frames=FRAMES, render=True,
                           width=64, height=48), progress=False)
    got = subprocess.run(pf_command("data", "export", "--format", "lerobot", str(src), str(out)), cwd=REPO,
                         capture_output=True, text=True, timeout=300)
    assert got.returncode == 0, got.stderr
    assert "LeRobotDataset v3.0" in got.stdout and "observation.particles" in got.stdout, got.stdout
    return src, out, json.loads((out / "meta/info.json").read_text())


def _episodes(src: Path) -> list[ds.Episode]:
    return [ds.read_episode(p) for p in ds.episode_paths(src)]


def test_info_json_declares_v3_features_and_paths(exported):
    _, out, info = exported
    assert info["codebase_version"] == CODEBASE_VERSION == "v3.0"
    assert info["fps"] == 10 and info["total_episodes"] == EPISODES and info["total_frames"] == EPISODES * FRAMES
    assert info["data_path"] == DATA_PATH and info["video_path"].startswith("videos/{video_key}/")
    f = info["features"]
    assert f["observation.particles"] == {"dtype": "float32", "shape": [150, 3], "names": ["particle", "xyz"]}
    assert f["observation.material"]["dtype"] == "uint8" and f["observation.state"]["shape"] == [7]
    assert f["action"]["shape"] == [3]
    for key in ("timestamp", "frame_index", "episode_index", "index", "task_index"):
        assert f[key]["shape"] == [1]
    assert f[VIDEO_KEYS["left"]]["dtype"] == "video" and f[VIDEO_KEYS["left"]]["shape"] == [48, 64, 3]
    assert (out / "meta/stats.json").is_file() and (out / "meta/tasks.parquet").is_file()


def test_parquet_loads_with_datasets_into_exactly_the_declared_features(exported):
    datasets = pytest.importorskip("datasets")
    src, out, info = exported
    features = datasets.Features.from_dict(hf_features_spec(info["features"]))
    data = datasets.Dataset.from_parquet(str(out / DATA_PATH.format(chunk_index=0, file_index=0)),
                                         features=features)
    assert data.features == features
    assert set(data.column_names) == {k for k, v in info["features"].items() if v["dtype"] != "video"}
    assert len(data) == info["total_frames"]
    frames = data.with_format("numpy")
    episodes = _episodes(src)
    particles = np.asarray(frames["observation.particles"])
    assert particles.dtype == np.float32 and particles.shape == (EPISODES * FRAMES, 150, 3)
    np.testing.assert_array_equal(particles, np.concatenate([e.points for e in episodes]))
    np.testing.assert_array_equal(np.asarray(frames["observation.state"]),
                                  np.concatenate([e.ee_pose.reshape(FRAMES, -1) for e in episodes]))
    actions = np.asarray(frames["action"]).reshape(EPISODES, FRAMES, -1)
    for e, a in zip(episodes, actions, strict=True):
        np.testing.assert_array_equal(a[:-1], e.actions)
        assert not a[-1].any()  # the last frame commands nothing
    np.testing.assert_array_equal(np.asarray(frames["observation.material"])[0], episodes[0].material)

    # the index columns against meta/episodes, as lerobot's loader relies on them
    eps = datasets.Dataset.from_parquet(str(out / EPISODES_PATH.format(chunk_index=0, file_index=0)))
    index, ep_index, frame_index = (np.asarray(frames[k]) for k in ("index", "episode_index", "frame_index"))
    np.testing.assert_array_equal(index, np.arange(len(data)))
    timestamps = np.asarray(frames["timestamp"])
    for row in eps:
        lo, hi = row["dataset_from_index"], row["dataset_to_index"]
        assert hi - lo == row["length"] == FRAMES
        assert (ep_index[lo:hi] == row["episode_index"]).all()
        np.testing.assert_array_equal(frame_index[lo:hi], np.arange(FRAMES))
        np.testing.assert_allclose(timestamps[lo:hi], np.arange(FRAMES) / info["fps"], atol=1e-6)
        assert row["tasks"] == [TASK_TEXT["box_pushing"]]
        assert row[f"videos/{VIDEO_KEYS['left']}/from_timestamp"] == pytest.approx(lo / info["fps"])
        assert row["data/chunk_index"] == 0 and row["data/file_index"] == 0


def test_tasks_stats_and_videos(exported):
    pd = pytest.importorskip("pandas")
    src, out, info = exported
    tasks = pd.read_parquet(out / "meta/tasks.parquet")  # as lerobot reads it: task strings are the index
    assert list(tasks.index) == [TASK_TEXT["box_pushing"]] and list(tasks["task_index"]) == [0]
    stats = json.loads((out / "meta/stats.json").read_text())
    points = np.concatenate([e.points for e in _episodes(src)])
    np.testing.assert_allclose(np.array(stats["observation.particles"]["min"]), points.min(axis=0))
    assert stats["observation.particles"]["count"] == [EPISODES * FRAMES]
    import cv2

    video = out / info["video_path"].format(video_key=VIDEO_KEYS["left"], chunk_index=0, file_index=0)
    cap = cv2.VideoCapture(str(video))
    n = 0
    first = None
    while True:
        ok, frame = cap.read()
        if not ok:
            break
        first = frame if first is None else first
        n += 1
    cap.release()
    assert n == EPISODES * FRAMES and first.shape == (48, 64, 3)
    left0 = _episodes(src)[0].render.left[0][:, :, ::-1].astype(np.int16)
    assert np.abs(first.astype(np.int16) - left0).mean() < 20  # lossy, but the same picture


def test_import_round_trips_bit_for_bit(exported, tmp_path):
    src, out, _ = exported
    back = tmp_path / "back"
    got = subprocess.run(pf_command("data", "import", "--format", "lerobot", str(out), str(back)), cwd=REPO,
                         capture_output=True, text=True, timeout=300)
    assert got.returncode == 0, got.stderr
    check = subprocess.run(pf_command("data", "check", str(back)), cwd=REPO, capture_output=True, text=True,
                           timeout=300)
    assert check.returncode == 0, check.stdout
    before, after = ds.load_manifest(src), ds.load_manifest(back)
    strip = lambda man: [{k: v for k, v in e.items() if k != "sha256"} for e in man["episodes"]]  # noqa: E731
    assert strip(after) == strip(before)
    assert {k: v for k, v in after.items() if k != "episodes"} == {k: v for k, v in before.items() if k != "episodes"}
    for a, b in zip(_episodes(src), _episodes(back), strict=True):
        for name in ("points", "material", "object_id", "tool_points", "tool_arm", "actions", "ee_pose"):
            x, y = getattr(a, name), getattr(b, name)
            assert x.dtype == y.dtype and x.shape == y.shape and x.tobytes() == y.tobytes(), name
        assert (a.task, a.seed, a.objects, a.frame_period, a.generator_version, a.layout) == \
            (b.task, b.seed, b.objects, b.frame_period, b.generator_version, b.layout)
        assert b.render is None  # videos are lossy: not imported


@pytest.mark.timeout(600)
def test_pf_train_trains_on_an_imported_dataset(exported, tmp_path):
    _, out, _ = exported
    back, model = tmp_path / "back", tmp_path / "model"
    got = subprocess.run(pf_command("data", "import", str(out), str(back)), cwd=REPO, capture_output=True, text=True,
                         timeout=300)
    assert got.returncode == 0, got.stderr
    got = subprocess.run(pf_command("train", "--task", "box_pushing", "--data", str(back), "--out", str(model),
                                    "--preset", "cpu-small", "--epochs", "1", "--steps-per-epoch", "2",
                                    "--batch-size", "2", "--k", "2", "--threads", "1", "--no-progress"),
                         cwd=REPO, capture_output=True, text=True, timeout=600)
    assert got.returncode == 0, got.stdout[-2000:] + got.stderr[-2000:]
    assert (model / "model.pt").is_file() and "val CD" in got.stdout + got.stderr


def test_an_existing_output_or_a_foreign_version_is_refused(exported, tmp_path):
    src, out, info = exported
    again = subprocess.run(pf_command("data", "export", str(src), str(out)), cwd=REPO, capture_output=True,
                           text=True, timeout=120)
    assert again.returncode == 1 and "exists" in again.stderr
    old = tmp_path / "old"
    (old / "meta").mkdir(parents=True)
    (old / "meta/info.json").write_text(json.dumps({**info, "codebase_version": "v2.1"}))
    got = subprocess.run(pf_command("data", "import", str(old), str(tmp_path / "x")), cwd=REPO,
                         capture_output=True, text=True, timeout=120)
    assert got.returncode == 1 and "v2.1" in got.stderr


def test_lerobot_loads_the_export(exported):
    try:
        from lerobot.datasets.lerobot_dataset import LeRobotDataset
    except Exception as exc:  # noqa: BLE001 (any import failure means the same: no lerobot here)
        pytest.skip(f"lerobot does not import here ({type(exc).__name__}: {exc}); it pins torch<2.11 and needs "
                    "torchvision, which do not install beside this project's CPU torch 2.13")
    _, out, info = exported
    data = LeRobotDataset("local/particleformer", root=out)
    assert data.num_episodes == EPISODES and data.num_frames == info["total_frames"]
    assert tuple(data[0]["observation.particles"].shape) == (150, 3)

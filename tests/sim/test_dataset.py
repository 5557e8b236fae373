"""Dataset writer/reader: round trip, atomicity, manifest and checksum verification."""

import json

import h5py
import numpy as np
import pytest

from services.sim import dataset as ds


def make_episode(T=5, N=7, M=4, K=1, seed=3, render=False):
    rng = np.random.default_rng(seed)
    rend = None
    if render:
        rend = ds.Render(left=rng.integers(0, 255, (T, 6, 8, 3)), right=rng.integers(0, 255, (T, 6, 8, 3)),
                         depth=rng.random((T, 6, 8)), segmentation=rng.integers(-1, 2, (T, 6, 8)),
                         K=np.eye(3), baseline=0.12, T_base_cam=np.eye(4))
    return ds.Episode(
        task="box_pushing", seed=seed, points=rng.random((T, N, 3)), material=np.full(N, ds.RIGID),
        object_id=np.ones(N), objects=[{"id": 1, "name": "box", "material": ds.RIGID}],
        tool_points=rng.random((T, M, 3)), tool_arm=np.arange(M) % K, actions=rng.random((T - 1, 3 * K)),
        ee_pose=rng.random((T, K, 7)), render=rend)


def test_round_trip_with_render(tmp_path):
    ep = make_episode(K=2, render=True)
    path = ds.write_episode(tmp_path / ds.episode_filename(7), ep)
    assert path.name == "episode_000007.h5"
    back = ds.read_episode(path)
    for name in ("points", "material", "object_id", "tool_points", "tool_arm", "actions", "ee_pose"):
        a, b = getattr(ep, name), getattr(back, name)
        assert a.dtype == b.dtype and np.array_equal(a, b), name
    assert back.objects == ep.objects and back.n_arms == 2 and back.seed == 3
    assert np.array_equal(back.render.left, ep.render.left)
    assert back.render.baseline == pytest.approx(0.12)
    assert ds.read_episode(path, render=False).render is None
    with h5py.File(path) as f:  # the contract's names, read without our code
        assert f["particles/points"].dtype == np.float32 and f["particles/material"].dtype == np.uint8
        assert f["particles/object_id"].dtype == np.uint16 and f.attrs["n_arms"] == 2
        assert f["render/segmentation"].dtype == np.int32 and f["render"].attrs["baseline"] == 0.12
        assert json.loads(f.attrs["objects_json"])[0]["name"] == "box"
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temp files left


def test_validation_names_the_field():
    with pytest.raises(ValueError, match="actions"):
        ep = make_episode()
        ds.Episode(**{**ep.__dict__, "actions": np.zeros((3, 3))})
    with pytest.raises(ValueError, match="NaN"):
        ep = make_episode()
        pts = ep.points.copy()
        pts[0, 0, 0] = np.nan
        ds.Episode(**{**ep.__dict__, "points": pts})
    with pytest.raises(ValueError, match="object_id"):
        ep = make_episode()
        ds.Episode(**{**ep.__dict__, "object_id": np.full(7, 5)})


def test_failed_write_leaves_nothing(tmp_path, monkeypatch):
    target = tmp_path / "episode_000000.h5"
    ds.write_episode(target, make_episode(seed=1))
    before = ds.file_sha256(target)

    def boom(*a, **k):
        raise OSError("disk full")

    monkeypatch.setattr(ds.os, "replace", boom)
    with pytest.raises(OSError):
        ds.write_episode(target, make_episode(seed=2))
    assert ds.file_sha256(target) == before  # old file intact
    assert [p.name for p in tmp_path.iterdir()] == ["episode_000000.h5"]


def test_split_is_pure_and_covers_all():
    splits = [ds.assign_split(i, 10) for i in range(10)]
    assert splits.count("train") == 8 and splits.count("val") == 1 and splits.count("test") == 1
    small = [ds.assign_split(i, 3) for i in range(3)]
    assert small == ["train", "val", "test"]
    assert [ds.assign_split(i, 1) for i in range(1)] == ["train"]
    with pytest.raises(ValueError, match="index"):
        ds.assign_split(10, 10)


def test_manifest_and_verify(tmp_path):
    man = ds.new_manifest("box_pushing", [ds.RIGID], {"episodes": 3})
    for i in range(3):
        name = ds.episode_filename(i)
        ds.write_episode(tmp_path / name, make_episode(seed=i))
        ds.upsert_entry(man, ds.manifest_entry(tmp_path, name, i, ds.assign_split(i, 3), 5))
    ds.write_manifest(tmp_path, man)
    loaded = ds.load_manifest(tmp_path)
    assert loaded["materials"] == [1] and len(loaded["episodes"]) == 3
    assert [p.name for p in ds.episode_paths(tmp_path, "val")] == ["episode_000001.h5"]
    assert len(ds.episode_paths(tmp_path)) == 3
    assert ds.verify_dataset(tmp_path) == []
    # corrupt one byte of one file: the checksum catches it
    p = tmp_path / ds.episode_filename(2)
    data = bytearray(p.read_bytes())
    data[len(data) // 2] ^= 0xFF
    p.write_bytes(bytes(data))
    (tmp_path / ds.episode_filename(0)).unlink()
    problems = ds.verify_dataset(tmp_path)
    assert any("000002" in s and "sha256" in s for s in problems)
    assert any("000000" in s and "missing" in s for s in problems)


def test_manifest_rejects_bad_split(tmp_path):
    man = ds.new_manifest("rope", [ds.ROPE], {})
    man["episodes"].append({"file": "x.h5", "seed": 0, "split": "holdout", "sha256": "", "frames": 2})
    ds.write_manifest(tmp_path, man)
    with pytest.raises(ValueError, match="holdout"):
        ds.load_manifest(tmp_path)

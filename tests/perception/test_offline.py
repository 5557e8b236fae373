"""`pf perceive` over a small rendered dataset (written with the dataset API from synthetic renders)."""

from __future__ import annotations

import json
import subprocess

import numpy as np

from services.perception.synthetic import box_surface_points
from services.sim.dataset import (Episode, Render, load_manifest, manifest_entry, new_manifest, read_episode,
                                  upsert_entry, verify_dataset, write_episode, write_manifest)
from tests.conftest import pf_command
from tests.perception.conftest import BLUE_BOX, RED_CLOTH, REPO


def _seen_faces(spacing):
    box = box_surface_points(BLUE_BOX, spacing)
    lo_y = BLUE_BOX.center[1] - BLUE_BOX.size[1] / 2
    box = box[(box[:, 2] > BLUE_BOX.size[2] - 1e-6) | (box[:, 1] < lo_y + 1e-6)]  # the faces the camera sees
    cloth = box_surface_points(RED_CLOTH, spacing)
    cloth = cloth[cloth[:, 2] > RED_CLOTH.center[2]]  # its top face
    return box, cloth


def _dataset(folder, scene, dense_truth=False):
    box, cloth = _seen_faces(0.005)
    pts = np.concatenate([box, cloth])
    T = 2
    cam = scene.camera
    surface = ids = None
    if dense_truth:  # the same faces on a 1.5 mm grid, as `World.surface_points` gives for sim episodes
        dbox, dcloth = _seen_faces(0.0015)
        surface = np.stack([np.concatenate([dbox, dcloth])] * T).astype(np.float32)
        ids = np.array([0] * len(dbox) + [1] * len(dcloth), np.uint16)
    render = Render(left=np.stack([scene.left] * T), right=np.stack([scene.right] * T),
                    depth=np.stack([scene.depth] * T), segmentation=np.stack([scene.segmentation] * T),
                    K=cam.K.astype(np.float32), baseline=cam.baseline, T_base_cam=cam.T_base_cam.astype(np.float32),
                    surface=surface, surface_object_id=ids)
    ep = Episode(task="box_pushing", seed=0, points=np.stack([pts] * T).astype(np.float32),
                 material=np.array([1] * len(box) + [4] * len(cloth), np.uint8),
                 object_id=np.array([0] * len(box) + [1] * len(cloth), np.uint16),
                 objects=[{"id": 0, "name": "box", "material": 1}, {"id": 1, "name": "cloth", "material": 4}],
                 tool_points=np.zeros((T, 4, 3), np.float32), tool_arm=np.zeros(4, np.uint8),
                 actions=np.zeros((T - 1, 3), np.float32), ee_pose=np.zeros((T, 1, 7), np.float32), render=render)
    folder.mkdir()
    write_episode(folder / "episode_000000.h5", ep)
    manifest = new_manifest("box_pushing", [1, 4], {})
    write_manifest(folder, upsert_entry(manifest, manifest_entry(folder, "episode_000000.h5", 0, "train", T)))
    return ep


def test_pf_perceive_stores_perceived_clouds_and_reports_accuracy(tmp_path, scene):
    data = tmp_path / "data"
    truth = _dataset(data, scene)
    sha_before = load_manifest(data)["episodes"][0]["sha256"]
    out = subprocess.run(pf_command("perceive", "--data", str(data), "--eval", "--json", str(tmp_path / "acc.json")),
                         cwd=REPO, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert "chamfer mm" in out.stdout
    ep = read_episode(data / "episode_000000.h5", render=False)
    P = int((truth.object_id == 0).sum() + (truth.object_id == 1).sum())  # budgets = ground-truth counts
    assert ep.perceived.points.shape == (2, P, 3) and ep.perceived.valid.all()
    assert (ep.perceived.material == truth.material).all()
    assert load_manifest(data)["episodes"][0]["sha256"] != sha_before and verify_dataset(data) == []
    rows = {r["object"]: r for r in json.loads((tmp_path / "acc.json").read_text())}
    # Chamfer of a ~400-point sample against a 5 mm grid: sampling alone contributes ~4 mm
    assert rows["box"]["frames"] == 2 and rows["box"]["chamfer_mm"] < 8
    assert rows["cloth"]["chamfer_mm"] < 8 and rows["cloth"]["iou"] == 1.0  # sim masks
    assert np.isnan(rows["box"]["dense_mm"])  # no dense truth in this dataset


def test_pf_perceive_judges_the_full_resolution_cloud_against_a_dense_truth(tmp_path, scene):
    _dataset(tmp_path / "data", scene, dense_truth=True)
    out = subprocess.run(pf_command("perceive", "--data", str(tmp_path / "data"), "--eval", "--json",
                                    str(tmp_path / "acc.json")), cwd=REPO, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    rows = {r["object"]: r for r in json.loads((tmp_path / "acc.json").read_text())}
    for name in ("box", "cloth"):
        # without the sparse sampling's floor the same clouds score lower, and true depth lower still
        assert rows[name]["dense_oracle_mm"] < rows[name]["dense_mm"] < rows[name]["chamfer_mm"], rows[name]
        assert rows[name]["dense_oracle_mm"] < 4.0


def test_pf_perceive_bad_folder(tmp_path, capsys):
    from services.cli import main

    assert main(["perceive", "--data", str(tmp_path)]) == 1
    assert "pf perceive" in capsys.readouterr().err
    assert main(["perceive", "--data", str(tmp_path), "--masks", "hsv"]) == 2


def test_visible_fraction_sees_the_faces_towards_the_camera_only(scene):
    from services.perception.offline import visible_fraction

    cam = scene.camera
    all_faces = box_surface_points(BLUE_BOX, 0.003)
    seen, _ = _seen_faces(0.003)
    c, size = np.asarray(BLUE_BOX.center), np.asarray(BLUE_BOX.size)
    back = all_faces[:, 1] > c[1] + size[1] / 2 - 1e-6  # the face away from the camera
    inner = (np.abs(all_faces[:, 0] - c[0]) < size[0] / 2 - 0.01) & (np.abs(all_faces[:, 2] - c[2]) < size[2] / 2 - 0.01)
    hidden = all_faces[back & inner]
    assert len(hidden) > 20
    args = (0, scene.depth, scene.segmentation, cam.K, cam.T_base_cam)
    assert visible_fraction(seen, *args) > 0.9
    assert visible_fraction(hidden, *args) == 0.0
    assert visible_fraction(seen, 1, *args[1:]) == 0.0  # another object's pixels do not count

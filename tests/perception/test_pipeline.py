"""The whole pipeline on rendered scenes with known geometry."""

from __future__ import annotations

import numpy as np
import pytest

from services.perception.calibration import StereoCalibration
from services.perception.config import PerceptionConfig
from services.perception.masks import mask_iou
from services.perception.pipeline import STAGES, Pipeline
from services.perception.synthetic import box_surface_points
from tests.perception.conftest import BLUE_BOX, GREEN_ROPE, OBJECTS, RED_CLOTH


def _calib(frame):
    cam = frame.camera
    return StereoCalibration.rectified(cam.K, cam.baseline, cam.size, cam.T_base_cam)


def _chamfer_one_way(a, b):
    """Mean distance from each point of a to its nearest in b."""
    return np.sqrt(((a[:, None] - b[None]) ** 2).sum(-1)).min(1).mean()


@pytest.fixture(scope="module")
def result(scene):
    return Pipeline(PerceptionConfig(objects=OBJECTS))(scene.left, scene.right, _calib(scene))


def test_box_of_known_size(result):
    box = result.objects[0]
    assert box.present and box.points.shape == (150, 3) and box.points.dtype == np.float32
    lo = np.asarray(BLUE_BOX.center) - np.asarray(BLUE_BOX.size) / 2
    hi = np.asarray(BLUE_BOX.center) + np.asarray(BLUE_BOX.size) / 2
    # every particle lies on the box, and the visible extent is the box's
    # depth noise is ~3 mm (1 sigma) at 0.9 m and FPS favours extremes: allow ~2.5 sigma
    assert (box.points > lo - 0.008).all() and (box.points < hi + 0.008).all()
    assert box.points[:, 0].min() < lo[0] + 0.008 and box.points[:, 0].max() > hi[0] - 0.008
    assert box.points[:, 2].max() == pytest.approx(hi[2], abs=0.005)
    surface = box_surface_points(BLUE_BOX)
    assert _chamfer_one_way(box.points, surface) < 0.003


@pytest.mark.parametrize("index,shape", [(1, RED_CLOTH), (2, GREEN_ROPE)])
def test_flat_objects_lie_on_their_top_faces(result, index, shape):
    obj = result.objects[index]
    assert obj.present
    top = shape.center[2] + shape.size[2] / 2
    assert np.median(np.abs(obj.points[:, 2] - top)) < 0.004
    centre = np.asarray(shape.center[:2])
    assert np.abs(obj.points[:, :2].mean(0) - centre).max() < 0.015


def test_masks_timings_and_assembly(result, scene):
    for obj in result.objects:
        assert mask_iou(result.labels, scene.segmentation, obj.id) > 0.9
    assert set(STAGES) | {"total"} == set(result.timings)
    assert result.timings["total"] >= sum(result.timings[s] for s in STAGES) * 0.99
    points, material, ids = result.concatenated()
    assert points.shape == (400, 3) and material.tolist() == [1] * 150 + [4] * 150 + [3] * 100
    assert ids.dtype == np.uint16 and np.isfinite(points).all()


def test_unseen_object_is_absent_not_nan(scene):
    objects = OBJECTS + [dict(id=9, name="yellow", material=2, budget=50, hsv=[[25, 150, 50, 35, 255, 255]])]
    config = PerceptionConfig(objects=objects)
    result = Pipeline(config)(scene.left, scene.right, _calib(scene))
    ghost = result.objects[-1]
    assert not ghost.present and ghost.points is None and ghost.reason == "not seen"
    points, material, ids = result.concatenated()
    assert points.shape[0] == 400 and 9 not in ids
    fixed, valid, mat = result.fixed(config)
    assert fixed.shape == (450, 3) and valid.sum() == 400 and not valid[400:].any()
    assert (fixed[400:] == 0).all() and (mat[400:] == 2).all() and np.isfinite(fixed).all()


def test_sim_segmentation_and_downscaled_input(scene):
    config = PerceptionConfig(objects=OBJECTS, masks="sim", output_size=(320, 180))
    result = Pipeline(config)(scene.left, scene.right, _calib(scene), scene.segmentation)
    assert result.labels.shape == (180, 320)
    box = result.objects[0]
    assert box.present
    assert _chamfer_one_way(box.points, box_surface_points(BLUE_BOX)) < 0.006

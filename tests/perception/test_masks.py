"""Mask providers: HSV ranges, simulator segmentation, an ONNX model run by cv2.dnn."""

from __future__ import annotations

import numpy as np
import pytest

from services.perception.config import ObjectSpec, PerceptionConfig
from services.perception.masks import (BACKGROUND, HsvMaskProvider, MaskError, OnnxMaskProvider,
                                       SimMaskProvider, make_mask_provider, mask_iou)
from tests.perception.conftest import colour_patch_image
from tests.perception.onnx_builder import conv1x1_model


def test_hsv_masks_match_the_rendered_segmentation(scene, config):
    labels = make_mask_provider(config)(scene.left)
    for obj in config.objects:
        assert mask_iou(labels, scene.segmentation, obj.id) > 0.9, obj.name  # thin rope ~0.92
    assert (labels[scene.segmentation == -1] == BACKGROUND).mean() > 0.99


def test_hsv_hue_wraps_and_first_object_wins():
    img = colour_patch_image()
    red = ObjectSpec(id=3, name="red", material=1, hsv=((170, 100, 50, 10, 255, 255),))
    also_red = ObjectSpec(id=4, name="red2", material=2, hsv=((0, 50, 50, 20, 255, 255),))
    labels = HsvMaskProvider((red, also_red), open_px=0)(img)
    assert (labels[:, :30] == 3).all()
    assert (labels[:, 30:] == BACKGROUND).all()


def test_sim_masks_keep_configured_ids_only():
    seg = np.array([[0, 1, 2], [-1, 7, 1]], np.int32)
    provider = SimMaskProvider((ObjectSpec(1, "a", 1), ObjectSpec(7, "b", 3)))
    labels = provider(np.zeros((2, 3, 3), np.uint8), seg)
    assert labels.tolist() == [[-1, 1, -1], [-1, 7, 1]]
    with pytest.raises(MaskError, match="segmentation"):
        provider(np.zeros((2, 3, 3), np.uint8), None)
    with pytest.raises(MaskError, match="segmentation is"):
        provider(np.zeros((4, 3, 3), np.uint8), seg)


def test_onnx_masks(tmp_path):
    # class 0 background (constant 0.3), class 1 "red" = R - G - B, class 2 "green" = G - R - B
    weight = np.array([[0, 0, 0], [1, -1, -1], [-1, 1, -1]], np.float32)
    path = tmp_path / "seg.onnx"
    path.write_bytes(conv1x1_model(weight, np.array([0.3, 0.0, 0.0], np.float32), (32, 20)))
    objects = (ObjectSpec(5, "red", 1, onnx_class=1), ObjectSpec(6, "green", 4, onnx_class=2))
    provider = OnnxMaskProvider(str(path), objects, (32, 20))
    img = colour_patch_image(40, 64)
    img[:10] = 0  # black rows: background
    labels = provider(img)
    assert labels.shape == (40, 64)
    assert (labels[12:, 2:30] == 5).all() and (labels[12:, 34:] == 6).all()
    assert (labels[:8] == BACKGROUND).all()
    cfg = PerceptionConfig(objects=[dict(id=5, name="red", material=1, onnx_class=1)], masks="onnx",
                           onnx_masks=str(path), onnx_input_size=(32, 20))
    assert isinstance(make_mask_provider(cfg), OnnxMaskProvider)


def test_onnx_bad_model_path(tmp_path):
    (tmp_path / "bad.onnx").write_bytes(b"not a model")
    with pytest.raises(MaskError, match="cannot load"):
        OnnxMaskProvider(str(tmp_path / "bad.onnx"), (ObjectSpec(1, "a", 1, onnx_class=1),), (8, 8))


def test_config_validation_names_the_field():
    with pytest.raises(ValueError, match="hsv ranges for every object"):
        PerceptionConfig(objects=[dict(id=1, name="a", material=1)])
    with pytest.raises(ValueError, match="material"):
        ObjectSpec(1, "a", 9)
    with pytest.raises(ValueError, match="unique"):
        PerceptionConfig(objects=[dict(id=1, name="a", material=1, hsv=[[0, 0, 0, 1, 1, 1]])] * 2)
    with pytest.raises(ValueError, match="num_disparities"):
        PerceptionConfig(objects=[dict(id=1, name="a", material=1, hsv=[[0, 0, 0, 1, 1, 1]])],
                         sgbm=dict(num_disparities=50))


def test_shipped_sim_configs_load():
    from services.perception.config import load_config, shipped_configs

    names = shipped_configs()
    assert {"box_pushing", "rope", "granular", "cloth", "cloth_gathering", "rope_maneuver", "rope_sweeping"} <= set(names)
    for name in names:
        config = load_config(name)
        assert config.masks == "hsv" and config.sgbm.depth_range == (0.5, 1.0)
    with pytest.raises(ValueError, match="shipped"):
        load_config("no_such_task")

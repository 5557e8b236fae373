"""Disparity providers on a plane at known depth and on the object scene."""

from __future__ import annotations

import numpy as np
import pytest

from services.perception.config import SgbmConfig
from services.perception.depth import (DepthError, OnnxDepthProvider, SgbmDepthProvider,
                                       disparity_to_depth, roi_box)
from tests.perception.onnx_builder import constant_stereo_model


def test_sgbm_plane_at_known_depth(plane):
    cam = plane.camera
    disparity = SgbmDepthProvider(SgbmConfig())(plane.left, plane.right)
    depth = disparity_to_depth(disparity, cam.K[0, 0] * cam.baseline)
    inner = np.zeros_like(disparity, bool)
    inner[10:-10, 80:-10] = True  # SGBM leaves the first num_disparities columns unmatched
    valid = depth[inner] > 0
    assert valid.mean() > 0.95
    err = np.abs(depth[inner][valid] - 0.8)
    # SGBM's parabola sub-pixel fit locks towards whole pixels: on a plane every pixel shares
    # the same fraction (41.57 px here), so the error is systematic, measured ~0.2 px = 4.6 mm.
    assert np.median(err) < 0.006
    assert np.percentile(err, 90) < 0.015


def test_sgbm_crop_matches_full_frame_inside_the_roi(scene):
    provider = SgbmDepthProvider(SgbmConfig())
    roi = scene.segmentation >= 0
    full = provider(scene.left, scene.right)
    crop = provider(scene.left, scene.right, roi)
    y0, y1, x0, x1 = provider.crop(roi.shape, roi)
    assert (y1 - y0) * (x1 - x0) < 0.5 * roi.size  # the crop is much smaller than the frame
    assert (crop[~np.pad(np.ones((y1 - y0, x1 - x0), bool), ((y0, roi.shape[0] - y1), (x0, roi.shape[1] - x1)))] == 0).all()
    both = roi & (full > 0) & (crop > 0)
    assert both.sum() > 0.9 * roi.sum()
    assert np.median(np.abs(full[both] - crop[both])) < 0.1
    # depth error on the objects
    cam = scene.camera
    depth = disparity_to_depth(crop, cam.K[0, 0] * cam.baseline)
    ok = roi & (depth > 0)
    assert np.median(np.abs(depth[ok] - scene.depth[ok])) < 0.006


def test_sgbm_empty_roi_gives_no_disparity(plane):
    provider = SgbmDepthProvider()
    out = provider(plane.left, plane.right, np.zeros(plane.left.shape[:2], bool))
    assert out.shape == plane.left.shape[:2] and not out.any()
    with pytest.raises(DepthError, match="differ"):
        provider(plane.left, plane.right[:10])


def test_roi_box():
    roi = np.zeros((10, 20), bool)
    assert roi_box(roi) is None
    roi[2:5, 7:9] = True
    assert roi_box(roi) == (2, 5, 7, 9)


def test_onnx_depth_is_scaled_to_the_image(tmp_path, plane):
    path = tmp_path / "stereo.onnx"
    path.write_bytes(constant_stereo_model(20.0, (160, 90)))
    provider = OnnxDepthProvider(str(path), (160, 90))
    disparity = provider(plane.left, plane.right)
    assert disparity.shape == (180, 320)
    assert np.allclose(disparity, 40.0)  # 20 px at half width is 40 px at full width


def test_disparity_to_depth():
    d = np.array([0.0, 10.0, 42.0], np.float32)
    assert disparity_to_depth(d, 42.0).tolist() == pytest.approx([0.0, 4.2, 1.0])

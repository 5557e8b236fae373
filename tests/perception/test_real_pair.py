"""SGBM on a real stereo pair with ground truth (Middlebury 2014 Motorcycle, shipped in scikit-image)."""

from __future__ import annotations

import numpy as np
import pytest

from services.perception.config import SgbmConfig
from services.perception.depth import SgbmDepthProvider

skimage_data = pytest.importorskip("skimage.data")


def test_sgbm_on_middlebury_motorcycle():
    left, right, truth = skimage_data.stereo_motorcycle()
    disparity = SgbmDepthProvider(SgbmConfig(num_disparities=64, block_size=3))(left, right)
    has_truth = np.isfinite(truth)
    has_truth[:, :64] = False
    ok = has_truth & (disparity > 0)
    err = np.abs(disparity[ok] - truth[ok])
    assert ok.sum() / has_truth.sum() > 0.9  # measured 0.924 with the left-right check
    assert np.median(err) < 0.3  # measured 0.18 px
    assert np.mean(err > 2) < 0.1  # measured 0.042

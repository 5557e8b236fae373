"""Rectification + downscaling with one remap: known dots land where the rectified camera says."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from services.perception.calibration import StereoCalibration
from services.perception.rectify import Rectifier


def _dot_image(pixels: np.ndarray, size: tuple[int, int], sigma: float = 2.0) -> np.ndarray:
    w, h = size
    img = np.zeros((h, w), np.float32)
    yy, xx = np.mgrid[0:h, 0:w]
    for u, v in pixels:
        r = 4 * int(sigma) + 1
        y0, y1, x0, x1 = int(v) - r, int(v) + r + 1, int(u) - r, int(u) + r + 1
        img[y0:y1, x0:x1] += np.exp(-((xx[y0:y1, x0:x1] - u) ** 2 + (yy[y0:y1, x0:x1] - v) ** 2) / (2 * sigma ** 2))
    return np.repeat((np.clip(img, 0, 1) * 255).astype(np.uint8)[..., None], 3, axis=2)


def _centroids(img: np.ndarray) -> np.ndarray:
    """Intensity-weighted centroid (u, v) of each blob."""
    gray = img[..., 0].astype(np.float64)
    n, lab = cv2.connectedComponents((img[..., 0] > 40).astype(np.uint8))
    out = []
    for i in range(1, n):
        yy, xx = np.nonzero(lab == i)
        wts = gray[yy, xx]
        out.append([(xx * wts).sum() / wts.sum(), (yy * wts).sum() / wts.sum()])
    return np.array(out)


def test_distorted_pair_rectifies_to_the_rectified_projection():
    size = (1280, 720)
    K1 = np.array([[700.0, 0, 640], [0, 700, 360], [0, 0, 1]])
    K2 = np.array([[705.0, 0, 650], [0, 703, 356], [0, 0, 1]])
    D1 = np.array([-0.08, 0.02, 0.0005, -0.0003, 0.0])
    D2 = np.array([-0.07, 0.015, -0.0002, 0.0004, 0.0])
    R, _ = cv2.Rodrigues(np.array([0.002, -0.004, 0.001]))
    T = np.array([-0.12, 0.0005, -0.0008])
    calib = StereoCalibration(size=size, K_left=K1, D_left=D1, K_right=K2, D_right=D2, R=R, T=T)
    # 3D points in the left camera frame, 1 m away, spread over the view
    gx, gy = np.meshgrid(np.linspace(-0.45, 0.45, 5), np.linspace(-0.25, 0.25, 3))
    X = np.stack([gx.ravel(), gy.ravel(), np.ones(gx.size)], 1)
    raw_l, _ = cv2.projectPoints(X, np.zeros(3), np.zeros(3), K1, D1)
    raw_r, _ = cv2.projectPoints(X, cv2.Rodrigues(R)[0], T, K2, D2)
    rect = Rectifier(calib, (640, 360))
    out_l, out_r = rect(_dot_image(raw_l.reshape(-1, 2), size), _dot_image(raw_r.reshape(-1, 2), size))
    assert out_l.shape == (360, 640, 3)
    # the rectified left frame is R1 * left frame; T_base_rect = T_base_cam @ R1^T
    R1 = rect.camera.T_base_rect[:3, :3].T
    Xr = X @ R1.T
    K = rect.camera.K
    expect_l = (Xr[:, :2] / Xr[:, 2:]) * [K[0, 0], K[1, 1]] + K[:2, 2]
    Xr_right = Xr - [rect.camera.baseline, 0, 0]
    expect_r = (Xr_right[:, :2] / Xr_right[:, 2:]) * [K[0, 0], K[1, 1]] + K[:2, 2]
    for found, expect in ((_centroids(out_l), expect_l), (_centroids(out_r), expect_r)):
        assert len(found) == len(expect)
        d = np.linalg.norm(found[:, None] - expect[None], axis=2).min(axis=1)
        assert d.max() < 0.3, d
    # rows agree between the two rectified images (epipolar lines horizontal)
    cl, cr = _centroids(out_l), _centroids(out_r)
    assert np.abs(np.sort(cl[:, 1]) - np.sort(cr[:, 1])).max() < 0.3
    assert rect.camera.baseline == pytest.approx(np.linalg.norm(T), rel=1e-3)


def test_rectified_input_is_only_scaled():
    K = np.array([[700.0, 0, 639.5], [0, 700, 359.5], [0, 0, 1]])
    calib = StereoCalibration.rectified(K, 0.12, (1280, 720))
    rect = Rectifier(calib, (640, 360))
    assert rect.identity
    assert rect.camera.K[0, 0] == pytest.approx(350.0)
    assert rect.camera.K[:2, 2].tolist() == pytest.approx([319.5, 179.5])  # centre stays the centre
    img = np.zeros((720, 1280, 3), np.uint8)
    img[100:140, 200:260] = 255
    out, _ = rect(img, img)
    ys, xs = np.nonzero(out[..., 0] > 127)
    assert (ys.min(), ys.max(), xs.min(), xs.max()) == (50, 69, 100, 129)
    same = Rectifier(StereoCalibration.rectified(K / [[2], [2], [1]], 0.12, (640, 360)), (640, 360))
    small = img[::2, ::2]
    assert same(small, small)[0] is small  # nothing to do: no copy


def test_wrong_size_is_rejected():
    calib = StereoCalibration.rectified(np.diag([500.0, 500.0, 1.0]), 0.12, (640, 360))
    with pytest.raises(ValueError, match="calibration expects 640x360"):
        Rectifier(calib, (640, 360))(np.zeros((720, 1280, 3), np.uint8), np.zeros((720, 1280, 3), np.uint8))

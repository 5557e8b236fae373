"""Hand-eye calibration's math (`services.perception.handeye`) on exact and noisy synthetic views,
and the ChArUco board found in an image of it."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from services.common.charuco import board_image
from services.perception import handeye as he
from services.perception.sources import load_extrinsics


def random_pose(rng, spread: float, angle: float) -> np.ndarray:
    axis = rng.normal(size=3)
    return he.rigid(cv2.Rodrigues(axis / np.linalg.norm(axis) * rng.uniform(0, angle))[0], rng.normal(size=3) * spread)


def views(rng, n: int, noise_mm: float = 0.0, turn: float = 0.4):
    T_base_cam, T_tool_board = random_pose(rng, 0.5, np.pi), random_pose(rng, 0.1, np.pi)
    tools = [random_pose(rng, 0.1, turn) for _ in range(n)]
    cams = []
    for T in tools:
        seen = np.linalg.inv(T_base_cam) @ T @ T_tool_board
        seen[:3, 3] += rng.normal(size=3) * noise_mm / 1000
        cams.append(seen)
    return T_base_cam, T_tool_board, tools, cams


def test_exact_views_give_the_camera_and_the_mount_back():
    T_base_cam, T_tool_board, tools, cams = views(np.random.default_rng(0), 10)
    result = he.solve_eye_to_hand(tools, cams)
    assert max(he.pose_error(result.T_base_cam, T_base_cam)) < 1e-6
    assert max(he.pose_error(result.T_tool_board, T_tool_board)) < 1e-6
    assert result.residual_mm.max() < 1e-6


def test_noise_shows_in_the_residual_and_stays_small_in_the_result():
    T_base_cam, _, tools, cams = views(np.random.default_rng(1), 15, noise_mm=0.5)
    result = he.solve_eye_to_hand(tools, cams)
    mm, deg = he.pose_error(result.T_base_cam, T_base_cam)
    assert mm < 3.0 and deg < 0.5, (mm, deg)
    assert 0.1 < np.median(result.residual_mm) < 2.0  # the residual sees the noise


def test_views_without_rotation_are_refused():
    _, _, tools, cams = views(np.random.default_rng(2), 8, turn=0.01)
    with pytest.raises(he.HandEyeError, match="rotations"):
        he.solve_eye_to_hand(tools, cams)
    with pytest.raises(he.HandEyeError, match="at least 3"):
        he.solve_eye_to_hand(tools[:2], cams[:2])


def test_the_board_is_found_where_it_is_in_an_image(tmp_path):
    img = board_image()
    K = np.array([[900.0, 0, 640], [0, 900.0, 360], [0, 0, 1]])
    # the board 0.6 m in front of the camera, turned 20 degrees: warp its texture by that homography
    R = cv2.Rodrigues(np.array([0.0, np.radians(20), 0.0]))[0]
    t = np.array([-0.07, -0.05, 0.6])
    px_per_m = img.shape[1] / 0.16
    S = np.array([[1 / px_per_m, 0, -0.01], [0, 1 / px_per_m, -0.01], [0, 0, 1]])  # texture px -> board metres
    H = K @ np.column_stack([R[:, 0], R[:, 1], t]) @ S
    frame = cv2.warpPerspective(img, H, (1280, 720), borderValue=128)
    found = he.detect_board(frame, K)
    assert found is not None
    T, corners, reprojection = found
    assert corners == 24 and reprojection < 0.5
    mm, deg = he.pose_error(T, he.rigid(R, t))
    assert mm < 3 and deg < 1.0, (mm, deg)  # one view of a resampled texture
    result = he.HandEyeResult(T, np.eye(4), np.array([0.2, 0.3]), np.array([0.01, 0.02]), 2)
    np.testing.assert_allclose(load_extrinsics(he.write_extrinsics(tmp_path / "x.yaml", result)), T, atol=1e-6)


def test_calibrate_reads_the_board_from_a_zed_side_by_side_stream(tmp_path):
    """`pf calibrate --zed`'s reader: raw left images of a ZED (here its side-by-side video) with the factory
    calibration's intrinsics and distortion, in which the board is found."""
    from services.launcher.calibrate import ZedFrames
    from tests.perception.test_calibration import ZED_CONF
    from tests.perception.test_sources import _sbs_video

    conf = tmp_path / "SN1234.conf"
    conf.write_text(ZED_CONF)
    from services.perception.calibration import read_zed_conf

    K = read_zed_conf(conf, "HD").K_left
    img = board_image()
    S = np.array([[0.16 / img.shape[1], 0, -0.01], [0, 0.16 / img.shape[1], -0.01], [0, 0, 1]])
    H = K @ np.column_stack([np.eye(3)[:, 0], np.eye(3)[:, 1], [-0.07, -0.05, 0.6]]) @ S
    left = cv2.cvtColor(cv2.warpPerspective(img, H, (1280, 720), borderValue=128), cv2.COLOR_GRAY2RGB)
    _sbs_video(tmp_path / "zed.avi", [(left, left)] * 40)
    frames = ZedFrames(str(tmp_path / "zed.avi"), str(conf))
    try:
        image = frames.after(0.0, timeout=10.0)
    finally:
        frames.close()
    np.testing.assert_allclose(image.K, K)
    assert image.T_true is None and image.dist is not None
    found = he.detect_board(image.left, image.K, image.dist)
    assert found is not None and found[1] >= 20

"""Back-projection, outlier filters and farthest-point sampling on known inputs."""

from __future__ import annotations

import numpy as np
import pytest

from services.perception.backproject import backproject, project
from services.perception.outliers import depth_mad_filter, statistical_filter
from services.perception.sampling import farthest_point_sampling
from services.perception.synthetic import SyntheticCamera


def test_backproject_inverts_project():
    cam = SyntheticCamera.look_at([0.3, -0.6, 0.7], [0.0, 0.0, 0.0])
    rng = np.random.default_rng(0)
    pts = rng.uniform([-0.2, -0.2, 0.0], [0.2, 0.2, 0.1], (500, 3))
    uv, z = project(pts, cam.K, cam.T_base_cam)
    back = backproject(uv[:, 0], uv[:, 1], z, cam.K, cam.T_base_cam)
    assert back.dtype == np.float32
    assert np.abs(back - pts).max() < 1e-5


def test_backproject_optical_axis_lands_on_target():
    cam = SyntheticCamera.look_at([0.0, -0.5, 0.5], [0.1, 0.0, 0.0], size=(641, 361))
    dist = np.linalg.norm(np.array([0.1, 0.5, -0.5]))
    p = backproject(np.array([320.0]), np.array([180.0]), np.array([dist]), cam.K, cam.T_base_cam)
    assert p[0].tolist() == pytest.approx([0.1, 0.0, 0.0], abs=1e-6)


def test_depth_mad_filter_removes_far_values():
    rng = np.random.default_rng(1)
    depth = np.concatenate([rng.normal(0.9, 0.003, 1000), [0.5, 1.4, 2.0]])
    keep = depth_mad_filter(depth, 4.0)
    assert keep[:1000].mean() > 0.99 and not keep[1000:].any()
    assert depth_mad_filter(np.full(5, 1.0), 3.0).all()
    assert depth_mad_filter(np.zeros(0), 3.0).size == 0


def test_statistical_filter_drops_isolated_points():
    rng = np.random.default_rng(2)
    cloud = rng.uniform(0, 0.05, (800, 3))
    stray = np.array([[0.3, 0.3, 0.3], [-0.2, 0.1, 0.0], [0.1, -0.3, 0.2]])
    keep = statistical_filter(np.concatenate([cloud, stray]), 12, 2.0)
    assert not keep[800:].any() and keep[:800].mean() > 0.95
    assert statistical_filter(cloud[:5], 12, 2.0).all()  # too few to judge: keep


def test_fps_is_deterministic_spread_and_order_independent():
    rng = np.random.default_rng(3)
    pts = rng.uniform(0, 1, (3000, 3)).astype(np.float32)
    idx = farthest_point_sampling(pts, 64)
    assert idx.shape == (64,) and len(set(idx.tolist())) == 64
    assert (farthest_point_sampling(pts, 64) == idx).all()
    perm = rng.permutation(3000)
    idx_p = farthest_point_sampling(pts[perm], 64)
    assert set(perm[idx_p].tolist()) == set(idx.tolist())
    # coverage: every point is near a sample, much nearer than for a random subset
    def cover(sel):
        return np.sqrt(((pts[:, None] - pts[sel][None]) ** 2).sum(-1)).min(1).max()
    assert cover(idx) < 0.8 * cover(rng.choice(3000, 64, replace=False))


def test_fps_fills_the_budget_from_few_points_and_thins_large_clouds():
    pts = np.arange(30, dtype=np.float32).reshape(10, 3)
    idx = farthest_point_sampling(pts, 25)
    assert idx.shape == (25,) and set(idx.tolist()) == set(range(10))
    big = np.random.default_rng(4).uniform(0, 1, (20000, 3))
    assert farthest_point_sampling(big, 10, max_input=1000).shape == (10,)
    with pytest.raises(ValueError):
        farthest_point_sampling(np.zeros((0, 3)), 5)


def test_complete_box_recovers_a_rotated_box_from_its_visible_faces():
    from services.perception.completion import complete_box

    yaw = np.radians(25.0)
    R = np.array([[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]])
    half = np.array([0.04, 0.025, 0.03])
    rng = np.random.default_rng(5)
    # the top face and the two faces towards -x / -y, with 1 mm noise
    top = np.c_[rng.uniform(-half[0], half[0], 400), rng.uniform(-half[1], half[1], 400), np.full(400, 2 * half[2])]
    side_x = np.c_[np.full(200, -half[0]), rng.uniform(-half[1], half[1], 200), rng.uniform(0, 2 * half[2], 200)]
    side_y = np.c_[rng.uniform(-half[0], half[0], 200), np.full(200, -half[1]), rng.uniform(0, 2 * half[2], 200)]
    seen = np.concatenate([top, side_x, side_y])
    seen[:, :2] = seen[:, :2] @ R.T + [0.45, 0.05]
    seen += rng.normal(0, 0.001, seen.shape)
    full = complete_box(seen, support_z=0.0)
    assert full[:, 2].min() == pytest.approx(0.0, abs=1e-6)
    assert full[:, 2].max() == pytest.approx(0.06, abs=0.003)
    local = (full[:, :2] - [0.45, 0.05]) @ R  # back into the box frame
    assert np.abs(local).max(axis=0) == pytest.approx(half[:2], abs=0.004)
    assert (full[:, 2] < 0.001).sum() > 100  # the hidden bottom face is there


def test_offset_from_camera_moves_along_the_ray():
    from services.perception.completion import offset_from_camera

    cam = np.array([1.0, 0.0, 0.5])
    pts = np.array([[0.5, 0.0, 0.0], [0.4, 0.1, 0.02]])
    out = offset_from_camera(pts, cam, 0.005)
    moved = out - pts
    assert np.linalg.norm(moved, axis=1) == pytest.approx([0.005, 0.005], abs=1e-6)
    assert (np.einsum("ij,ij->i", moved, pts - cam) > 0).all()  # away from the camera


def test_collapse_to_axis_recovers_a_curved_centreline():
    from services.perception.completion import collapse_to_axis

    rng = np.random.default_rng(6)
    s = rng.uniform(0, 0.3, 2000)
    centre = np.c_[s, 0.05 * np.sin(s / 0.3 * np.pi), np.full_like(s, 0.005)]  # a bent rope
    tangent = np.c_[np.ones_like(s), 0.05 * np.pi / 0.3 * np.cos(s / 0.3 * np.pi), np.zeros_like(s)]
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
    normal = np.c_[-tangent[:, 1], tangent[:, 0], np.zeros_like(s)]
    angle = rng.uniform(-1.2, 1.2, s.size)  # the upper half of the tube, as a camera above sees it
    surface = centre + 0.005 * (np.cos(angle)[:, None] * [0, 0, 1] + np.sin(angle)[:, None] * normal)
    from scipy.spatial import cKDTree

    from services.perception.completion import offset_from_camera

    shifted = offset_from_camera(surface, np.array([0.15, 0.0, 1.0]), 0.005)  # as the pipeline does first
    out = collapse_to_axis(shifted, 0.015)
    before = cKDTree(centre).query(shifted)[0].mean()
    after = cKDTree(centre).query(out)[0].mean()
    assert before > 0.0025 and after < 0.4 * before  # the spread across the tube is gone
    assert np.ptp(out[:, 0]) > 0.28  # the ends are not pulled in

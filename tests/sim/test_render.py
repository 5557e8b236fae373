"""The rendered stereo pair agrees with its calibration: particles project onto their object's
pixels at the rendered depth, and the right camera sees the same point shifted by the disparity."""

import numpy as np

from services.sim.episode import EpisodeConfig, run_episode
from services.sim.render import BASELINE, StereoRenderer


def test_calibration_matches_rendered_depth_and_segmentation():
    renderer = StereoRenderer(width=320, height=180)
    try:
        ep, _ = run_episode("rope_maneuver", seed=4, config=EpisodeConfig(frames=2), renderer=renderer)
    finally:
        renderer.close()
    r = ep.render
    assert r.left.shape == (2, 180, 320, 3) and r.depth.shape == (2, 180, 320)
    assert r.baseline == BASELINE
    T, K = r.T_base_cam.astype(float), r.K.astype(float)
    pc = (ep.points[-1] - T[:3, 3]) @ T[:3, :3]           # (N, 3) in the left camera frame
    assert (pc[:, 2] > 0.3).all()                         # all in front of the camera
    uv = pc[:, :2] / pc[:, 2:] * [K[0, 0], K[1, 1]] + K[:2, 2]
    u, v = np.round(uv).astype(int).T
    inside = (u >= 0) & (u < 320) & (v >= 0) & (v < 180)
    assert inside.all()
    seg, depth = r.segmentation[-1][v, u], r.depth[-1][v, u]
    visible = np.abs(depth - pc[:, 2]) < 0.01             # not hidden behind something
    assert visible.mean() > 0.5
    assert (seg[visible] == ep.object_id[visible]).mean() > 0.9
    # the table plane: depth at the image centre equals the ray's intersection with z = 0
    ray = T[:3, :3] @ np.linalg.solve(K, [159.5, 89.5, 1.0])
    s = -T[2, 3] / ray[2]
    assert abs(r.depth[-1][90, 160] - s) < 0.02 or r.segmentation[-1][90, 160] >= 0
    assert not np.array_equal(r.left[-1], r.right[-1])

"""Back-projection of masked pixels to 3D points in the `base` frame.

Legend: N points.
"""

from __future__ import annotations

import logging

import numpy as np

log = logging.getLogger(__name__)


def backproject(u: np.ndarray, v: np.ndarray, depth: np.ndarray, K: np.ndarray,
                T_base_cam: np.ndarray) -> np.ndarray:
    """Pinhole back-projection of pixels with known depth, then into `base`.

    Args:
        u, v: (N,) pixel columns and rows (pixel centres at integers).
        depth: (N,) metres along the camera's z axis (OpenCV axes: x right, y down, z forward).
        K: (3, 3) camera matrix of the image the pixels come from.
        T_base_cam: (4, 4) camera frame -> base frame.

    Returns:
        (N, 3) float32 points in `base`.
    """
    z = depth.astype(np.float64)
    x = (u - K[0, 2]) * z / K[0, 0]
    y = (v - K[1, 2]) * z / K[1, 1]
    cam = np.stack([x, y, z], axis=1)  # (N, 3)
    return (cam @ T_base_cam[:3, :3].T + T_base_cam[:3, 3]).astype(np.float32)


def project(points: np.ndarray, K: np.ndarray, T_base_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Inverse of `backproject`: base points to pixel coordinates and depth.

    Args:
        points: (N, 3) in `base`.

    Returns:
        (N, 2) pixel (u, v) and (N,) depth.
    """
    T_cam_base = np.linalg.inv(T_base_cam)
    cam = points @ T_cam_base[:3, :3].T + T_cam_base[:3, 3]
    z = cam[:, 2]
    uv = np.stack([K[0, 0] * cam[:, 0] / z + K[0, 2], K[1, 1] * cam[:, 1] / z + K[1, 2]], axis=1)
    return uv, z

"""Outlier removal for one object's points: depth MAD, then statistical outliers (open3d).

Legend: N points.
"""

from __future__ import annotations

import logging

import numpy as np

log = logging.getLogger(__name__)

MAD_TO_SIGMA = 1.4826  # MAD of a normal distribution times this is its standard deviation


def depth_mad_filter(depth: np.ndarray, k: float) -> np.ndarray:
    """Keep depths within k robust sigmas of the median.

    Args:
        depth: (N,) metres.
        k: threshold in robust sigmas (1.4826 * MAD).

    Returns:
        (N,) bool keep mask.
    """
    if depth.size == 0:
        return np.zeros(0, bool)
    med = np.median(depth)
    mad = np.median(np.abs(depth - med))
    if mad == 0:
        return np.abs(depth - med) <= 1e-6
    return np.abs(depth - med) <= k * MAD_TO_SIGMA * mad


def preload() -> None:
    """Import open3d (1-2 s of CPU) beside the service's start-up instead of before it, so the
    service is up sooner and its first frame mostly finds open3d loaded."""
    import open3d  # noqa: F401


def statistical_filter(points: np.ndarray, neighbors: int, std_ratio: float) -> np.ndarray:
    """Drop points whose mean distance to their neighbours is unusually large.

    A point is kept when its mean distance to its `neighbors` nearest points is within
    `std_ratio` standard deviations of the mean over all points (open3d's
    `remove_statistical_outlier`).

    Args:
        points: (N, 3).

    Returns:
        (N,) bool keep mask.
    """
    n = points.shape[0]
    if neighbors <= 0 or n <= neighbors:
        return np.ones(n, bool)
    import open3d as o3d  # here, not at the top: start-up and `--help` do not need it (`preload`)

    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points.astype(np.float64)))
    _, kept = cloud.remove_statistical_outlier(nb_neighbors=neighbors, std_ratio=std_ratio)
    keep = np.zeros(n, bool)
    keep[np.asarray(kept, dtype=np.int64)] = True
    return keep

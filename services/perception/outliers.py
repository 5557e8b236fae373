"""Outlier removal for one object's points: depth MAD, then statistical outliers (open3d's rule,
computed with a SciPy k-d tree: open3d alone is ~200 MB resident and seconds of start-up in a
process that needs one function of it).

Legend: N points.
"""

from __future__ import annotations

import logging

import numpy as np
from scipy.spatial import cKDTree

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
    # open3d's PointCloud.remove_statistical_outlier, step by step: the k nearest include the
    # point itself; a point whose mean is 0 (k copies of it) counts in the mean's divisor but not in
    # its sum, and is dropped; the spread is the sample standard deviation; the bound is strict
    dist, _ = cKDTree(points.astype(np.float64)).query(points.astype(np.float64), k=neighbors)  # (N, k)
    mean = dist.mean(axis=1)  # (N,)
    positive = mean > 0
    cloud_mean = mean[positive].sum() / n
    spread = np.sqrt(np.square(mean[positive] - cloud_mean).sum() / (n - 1))
    return positive & (mean < cloud_mean + std_ratio * spread)

"""Farthest-point sampling to a fixed particle budget, deterministic, several clouds at once.

Legend: C clouds (objects), N input points (per cloud, padded to the largest), K budget.
"""

from __future__ import annotations

import logging

import numpy as np

log = logging.getLogger(__name__)


def farthest_point_sampling(points: np.ndarray, k: int, max_input: int = 8192) -> np.ndarray:
    """Indices of k points spread as evenly as possible over one cloud.

    See `farthest_point_sampling_many`; this is the one-cloud case.

    Args:
        points: (N, 3) float.
        k: budget K >= 1.
        max_input: clouds larger than this are first thinned by a fixed stride.

    Returns:
        (K,) int64 indices into `points`.
    """
    return farthest_point_sampling_many([points], [k], max_input)[0]


def farthest_point_sampling_many(clouds: list[np.ndarray], budgets: list[int],
                                 max_input: int = 8192) -> list[np.ndarray]:
    """Farthest-point sampling of several clouds in one vectorised loop.

    Each cloud starts at its point farthest from its centroid (independent of the input order
    up to ties); each next point is the one farthest from all chosen so far. The loop runs
    max(K) times over a (C, N) distance table, so its cost is bound by numpy call overhead
    once, not once per object. A cloud with fewer than K points returns all of them, then
    repeats them in FPS order, so the budget is always met (duplicates add no geometry).

    Args:
        clouds: C arrays (N_c, 3), each with at least one point.
        budgets: C budgets K_c >= 1.
        max_input: clouds larger than this are first thinned by a fixed stride.

    Returns:
        C arrays (K_c,) int64 of indices into the corresponding cloud.
    """
    if len(clouds) != len(budgets):
        raise ValueError(f"{len(clouds)} clouds but {len(budgets)} budgets")
    if not clouds:
        return []
    pools = []
    for c, (pts, k) in enumerate(zip(clouds, budgets)):
        if pts.shape[0] == 0:
            raise ValueError(f"farthest_point_sampling needs at least one point (cloud {c} is empty)")
        if k < 1:
            raise ValueError(f"k must be >= 1, got {k} for cloud {c}")
        pool = np.arange(pts.shape[0])
        if pool.size > max_input:
            pool = pool[:: int(np.ceil(pool.size / max_input))]
        pools.append(pool)
    C = len(clouds)
    n = max(p.size for p in pools)
    xyz = np.zeros((3, C, n), np.float32)  # padded coordinates, per axis for in-place ufuncs
    dist = np.full((C, n), np.inf, np.float32)  # (C, N) squared distance to the chosen set
    for c, (pts, pool) in enumerate(zip(clouds, pools)):
        sub = pts[pool].astype(np.float32)
        xyz[:, c, : pool.size] = sub.T
        dist[c, pool.size:] = -1.0  # padding is never the farthest
    counts = np.array([p.size for p in pools])
    sizes = np.minimum(budgets, counts)
    centre = xyz.sum(axis=2) / counts  # (3, C) (padding is zero)
    spread = ((xyz - centre[:, :, None]) ** 2).sum(axis=0)
    spread[dist < 0] = -1.0
    cur = spread.argmax(axis=1)  # (C,)
    rows = np.arange(C)
    chosen = np.empty((C, int(sizes.max())), np.int64)
    acc, tmp = np.empty((C, n), np.float32), np.empty((C, n), np.float32)
    for i in range(int(sizes.max())):
        chosen[:, i] = cur
        np.subtract(xyz[0], xyz[0, rows, cur][:, None], out=acc)
        np.multiply(acc, acc, out=acc)
        for axis in (1, 2):
            np.subtract(xyz[axis], xyz[axis, rows, cur][:, None], out=tmp)
            np.multiply(tmp, tmp, out=tmp)
            acc += tmp
        np.minimum(dist, acc, out=dist)
        cur = dist.argmax(axis=1)
    out = []
    for c, pool in enumerate(pools):
        idx = pool[chosen[c, : sizes[c]]]
        out.append(idx if sizes[c] == budgets[c] else np.resize(idx, budgets[c]))
    return out

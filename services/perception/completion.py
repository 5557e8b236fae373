"""Shape priors that turn a one-view surface into the object's particles.

A camera sees a box's top and one or two sides; the hidden faces would be missing from the
particles, and which faces are visible changes as the box turns, which a world model would
read as motion. `complete_box` fits the box (footprint by the minimum-area rectangle of the
points seen from above, height from the top face, bottom on the support plane) and returns
points on all six faces. `offset_from_camera` moves surface points to the centres of the
spheres / tubes they lie on (grains, rope), which is what the simulator's particles track.

Legend: N points, K surface samples.
"""

from __future__ import annotations

import logging

import cv2
import numpy as np

log = logging.getLogger(__name__)


def complete_box(points: np.ndarray, support_z: float = 0.0, spacing: float = 0.003,
                 top_percentile: float = 97.0, trim: float = 1.0) -> np.ndarray:
    """Points on the six faces of the box that best explains a partial view.

    The footprint is the minimum-area rectangle of the top face's points, the height the top
    face's (robust) z above the support plane.

    Args:
        points: (N, 3) base frame, z up; the object rests on the plane z = support_z.
        support_z: height of the supporting table.
        spacing: grid spacing of the returned surface samples (metres).
        top_percentile: the top face height is this percentile of z (robust to noise).
        trim: percent of the top face's points ignored at each end of each footprint axis.

    Returns:
        (K, 3) float32 surface points; the input unchanged when the fit is degenerate.
    """
    top = float(np.percentile(points[:, 2], top_percentile))
    height = top - support_z
    # The footprint comes from the top face alone: side-face points carry the larger depth
    # errors of oblique views and any table pixel bleeding in at the bottom edge.
    band = max(0.006, 0.15 * height)
    top_face = points[points[:, 2] > top - band][:, :2].astype(np.float64)
    if height <= spacing or top_face.shape[0] < 3:
        return points.astype(np.float32)
    # Orientation from the minimum-area rectangle; extents from trimmed percentiles along its
    # axes, so a few points that stereo placed off the box do not stretch it.
    _, _, angle = cv2.minAreaRect(top_face.astype(np.float32))
    a = np.radians(angle)
    R = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    local2 = top_face @ R  # (N, 2) in the rectangle's axes
    lo, hi = np.percentile(local2, trim, axis=0), np.percentile(local2, 100 - trim, axis=0)
    w, d = hi - lo
    cx, cy = R @ ((lo + hi) / 2)
    if min(w, d) <= spacing:
        return points.astype(np.float32)
    half = np.array([w / 2, d / 2, height / 2])
    grids = [np.linspace(-h, h, max(2, int(np.ceil(2 * h / spacing)) + 1)) for h in half]
    faces = []
    for axis in range(3):
        u, v = [grids[i] for i in range(3) if i != axis]
        uu, vv = np.meshgrid(u, v, indexing="ij")
        for sign in (-1.0, 1.0):
            p = np.empty((uu.size, 3))
            others = [i for i in range(3) if i != axis]
            p[:, others[0]], p[:, others[1]] = uu.ravel(), vv.ravel()
            p[:, axis] = sign * half[axis]
            faces.append(p)
    local = np.concatenate(faces)  # (K, 3) box frame, centred
    out = np.empty_like(local)
    out[:, :2] = local[:, :2] @ R.T + [cx, cy]
    out[:, 2] = local[:, 2] + support_z + height / 2
    return out.astype(np.float32)


def offset_from_camera(points: np.ndarray, camera: np.ndarray, distance: float) -> np.ndarray:
    """Move each point `distance` further along its viewing ray.

    Args:
        points: (N, 3) base frame.
        camera: (3,) optical centre in base.
        distance: metres (a grain's or the rope's radius).
    """
    ray = points - camera
    ray /= np.linalg.norm(ray, axis=1, keepdims=True)
    return (points + distance * ray).astype(np.float32)


def collapse_to_axis(points: np.ndarray, radius: float, iterations: int = 2) -> np.ndarray:
    """Move points of a thin tube (a rope) onto its centreline.

    Each point is projected onto the principal line of its neighbours within `radius` (their
    centroid and the covariance's main eigenvector): the spread across the tube vanishes while
    the spacing along it is kept (plain neighbour averaging would also shorten the ends).

    Args:
        points: (N, 3) surface points (already offset towards the axis, see `offset_from_camera`).
        radius: neighbourhood radius, about twice the tube's radius or more.
        iterations: repetitions (each tightens the spread further).

    Returns:
        (N, 3) float32.
    """
    from scipy.spatial import cKDTree

    p = points.astype(np.float64)
    n = p.shape[0]
    for _ in range(iterations):
        pairs = cKDTree(p).query_pairs(radius, output_type="ndarray")  # (E, 2)
        rows = np.concatenate([pairs[:, 0], pairs[:, 1], np.arange(n)])  # both directions + itself
        cols = np.concatenate([pairs[:, 1], pairs[:, 0], np.arange(n)])
        q = p[cols]  # (E', 3) neighbour coordinates
        count = np.bincount(rows, minlength=n).astype(np.float64)  # (N,)
        centre = np.stack([np.bincount(rows, q[:, i], n) for i in range(3)], 1) / count[:, None]
        second = np.empty((n, 3, 3))
        for i in range(3):
            for j in range(i, 3):
                second[:, i, j] = second[:, j, i] = np.bincount(rows, q[:, i] * q[:, j], n) / count
        cov = second - centre[:, :, None] * centre[:, None, :]
        # main direction by power iteration: a tube's axis dominates its cross-section, and
        # batched 3x3 eigh costs more than the rest of this loop
        axis = cov[np.arange(n), :, np.argmax(np.einsum("nii->ni", cov), axis=1)]  # (N, 3)
        for _ in range(8):
            axis = np.einsum("nij,nj->ni", cov, axis)
            axis /= np.linalg.norm(axis, axis=1, keepdims=True) + 1e-30
        p = centre + np.einsum("ni,ni->n", p - centre, axis)[:, None] * axis
    return p.astype(np.float32)

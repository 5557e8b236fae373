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
                 top_percentile: float = 97.0) -> np.ndarray:
    """Points on the six faces of the box that best explains a partial view.

    Args:
        points: (N, 3) base frame, z up; the object rests on the plane z = support_z.
        support_z: height of the supporting table.
        spacing: grid spacing of the returned surface samples (metres).
        top_percentile: the top face height is this percentile of z (robust to noise).

    Returns:
        (K, 3) float32 surface points; the input unchanged when the fit is degenerate.
    """
    top = float(np.percentile(points[:, 2], top_percentile))
    height = top - support_z
    (cx, cy), (w, d), angle = cv2.minAreaRect(points[:, :2].astype(np.float32))
    if height <= spacing or min(w, d) <= spacing:
        return points.astype(np.float32)
    a = np.radians(angle)
    R = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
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

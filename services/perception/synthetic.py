"""Synthetic stereo scenes with known answers: a textured table and axis-aligned boxes.

Both cameras are ray-cast against the same 3D scene, and colour comes from a solid (3D)
value-noise texture, so the pair is geometrically exact (occlusions included) and textured
enough for block matching. Used by the tests and the benchmark; no simulator needed.

Legend: H, W image rows and columns; N points.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np


@dataclass(frozen=True)
class Box:
    """An axis-aligned box in `base` with a base colour (RGB 0..255)."""

    id: int
    center: tuple[float, float, float]
    size: tuple[float, float, float]
    rgb: tuple[int, int, int]


@dataclass(frozen=True)
class SyntheticCamera:
    """A rectified stereo pair: left camera pose, intrinsics, baseline."""

    K: np.ndarray
    size: tuple[int, int]
    baseline: float
    T_base_cam: np.ndarray

    @classmethod
    def look_at(cls, eye, target, size=(640, 360), hfov_deg: float = 85.0,
                baseline: float = 0.12) -> SyntheticCamera:
        """A camera at `eye` looking at `target` (base frame, z up), OpenCV axes."""
        eye, target = np.asarray(eye, float), np.asarray(target, float)
        fwd = target - eye
        fwd /= np.linalg.norm(fwd)
        right = np.cross(fwd, [0.0, 0.0, 1.0])
        right /= np.linalg.norm(right)
        down = np.cross(fwd, right)
        T = np.eye(4)
        T[:3, :3] = np.stack([right, down, fwd], axis=1)
        T[:3, 3] = eye
        w, h = size
        f = (w / 2) / np.tan(np.radians(hfov_deg) / 2)
        K = np.array([[f, 0, (w - 1) / 2], [0, f, (h - 1) / 2], [0, 0, 1]])
        return cls(K=K, size=(w, h), baseline=baseline, T_base_cam=T)


@dataclass
class SyntheticFrame:
    """What a renderer produces for one stereo pair (left camera's ground truth)."""

    left: np.ndarray          # (H, W, 3) uint8 RGB
    right: np.ndarray         # (H, W, 3) uint8 RGB
    depth: np.ndarray         # (H, W) float32 metres along the left camera's z
    segmentation: np.ndarray  # (H, W) int32 box id, -1 table / sky
    camera: SyntheticCamera
    boxes: tuple[Box, ...] = field(default_factory=tuple)


def _hash(i: np.ndarray, j: np.ndarray, k: np.ndarray, seed: int) -> np.ndarray:
    h = (i * 73856093) ^ (j * 19349663) ^ (k * 83492791) ^ (seed * 2654435761)
    h = (h ^ (h >> 13)) * 1274126177
    h = h ^ (h >> 16)
    return (h & 0xFFFF).astype(np.float32) / 65535.0


def solid_noise(points: np.ndarray, cell: float, seed: int) -> np.ndarray:
    """Trilinear value noise in [0, 1] at (N, 3) points with lattice spacing `cell` metres."""
    g = points / cell
    base = np.floor(g).astype(np.int64)
    f = (g - base).astype(np.float32)
    f = f * f * (3 - 2 * f)  # smoothstep keeps the gradient continuous
    out = np.zeros(points.shape[0], np.float32)
    for dx in (0, 1):
        wx = f[:, 0] if dx else 1 - f[:, 0]
        for dy in (0, 1):
            wy = f[:, 1] if dy else 1 - f[:, 1]
            for dz in (0, 1):
                wz = f[:, 2] if dz else 1 - f[:, 2]
                out += wx * wy * wz * _hash(base[:, 0] + dx, base[:, 1] + dy, base[:, 2] + dz, seed)
    return out


def _raycast(origin: np.ndarray, dirs: np.ndarray, boxes: tuple[Box, ...]) -> tuple[np.ndarray, np.ndarray]:
    """Nearest hit distance along each ray and the id hit (-1 table, -2 nothing). dirs (N, 3)."""
    n = dirs.shape[0]
    t_best = np.full(n, np.inf)
    ids = np.full(n, -2, np.int32)
    with np.errstate(divide="ignore", invalid="ignore"):
        t_table = -origin[2] / dirs[:, 2]
    hit = (t_table > 0) & np.isfinite(t_table)
    t_best[hit] = t_table[hit]
    ids[hit] = -1
    inv = np.where(np.abs(dirs) > 1e-12, 1.0 / np.where(dirs == 0, 1e-12, dirs), 1e12)
    for box in boxes:
        lo = np.asarray(box.center) - np.asarray(box.size) / 2
        hi = np.asarray(box.center) + np.asarray(box.size) / 2
        t1 = (lo - origin) * inv
        t2 = (hi - origin) * inv
        t_near = np.minimum(t1, t2).max(axis=1)
        t_far = np.maximum(t1, t2).min(axis=1)
        hit = (t_far >= t_near) & (t_near > 0) & (t_near < t_best)
        t_best[hit] = t_near[hit]
        ids[hit] = box.id
    return t_best, ids


def _render_view(T_base_cam: np.ndarray, K: np.ndarray, size: tuple[int, int], boxes: tuple[Box, ...],
                 seed: int, supersample: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    w, h = size
    s = supersample
    us, vs = np.meshgrid((np.arange(w * s) + 0.5) / s - 0.5, (np.arange(h * s) + 0.5) / s - 0.5)
    rays_cam = np.stack([(us - K[0, 2]) / K[0, 0], (vs - K[1, 2]) / K[1, 1], np.ones_like(us)], -1)
    rays_cam = rays_cam.reshape(-1, 3)  # z component 1: t is the camera depth
    dirs = rays_cam @ T_base_cam[:3, :3].T
    origin = T_base_cam[:3, 3]
    t, ids = _raycast(origin, dirs, boxes)
    hit = np.isfinite(t)
    pts = origin + dirs * np.where(hit, t, 0)[:, None]
    tex = 0.55 * solid_noise(pts, 0.004, seed) + 0.45 * solid_noise(pts, 0.011, seed + 1)
    colours = np.tile(np.array([150, 140, 120], np.float32), (ids.size, 1))  # table: greyish beige
    for box in boxes:
        colours[ids == box.id] = box.rgb
    rgb = colours * (0.35 + 0.9 * tex)[:, None]
    rgb[~hit] = 0
    rgb = np.clip(rgb, 0, 255).reshape(h * s, w * s, 3)
    img = cv2.resize(rgb.astype(np.float32), (w, h), interpolation=cv2.INTER_AREA) if s > 1 else rgb
    # depth and labels at pixel centres (the middle sub-sample)
    c = s // 2
    depth = np.where(hit, t, 0).reshape(h * s, w * s)[c::s, c::s].astype(np.float32)
    labels = ids.reshape(h * s, w * s)[c::s, c::s]
    labels = np.where(labels >= 0, labels, -1).astype(np.int32)
    return np.round(img).astype(np.uint8), depth, labels


def render_stereo(camera: SyntheticCamera, boxes: tuple[Box, ...] = (), seed: int = 0,
                  supersample: int = 2) -> SyntheticFrame:
    """Ray-cast a rectified stereo pair of a textured table (z = 0) with boxes on it.

    Args:
        camera: the left camera; the right one sits `baseline` along the left's x axis.
        boxes: boxes in `base`.
        seed: texture seed.
        supersample: sub-samples per pixel side (anti-aliasing).
    """
    left, depth, seg = _render_view(camera.T_base_cam, camera.K, camera.size, boxes, seed, supersample)
    T_right = camera.T_base_cam.copy()
    T_right[:3, 3] += camera.T_base_cam[:3, 0] * camera.baseline
    right, _, _ = _render_view(T_right, camera.K, camera.size, boxes, seed, supersample)
    return SyntheticFrame(left=left, right=right, depth=depth, segmentation=seg, camera=camera,
                          boxes=tuple(boxes))


def box_surface_points(box: Box, spacing: float = 0.004) -> np.ndarray:
    """(N, 3) points on the box's top and four side faces (what a camera above can see)."""
    lo = np.asarray(box.center) - np.asarray(box.size) / 2
    hi = np.asarray(box.center) + np.asarray(box.size) / 2
    axes = [np.linspace(lo[i], hi[i], max(2, int(np.ceil((hi[i] - lo[i]) / spacing)) + 1)) for i in range(3)]
    faces = []
    x, y = np.meshgrid(axes[0], axes[1], indexing="ij")
    faces.append(np.stack([x.ravel(), y.ravel(), np.full(x.size, hi[2])], 1))
    for i, j in ((0, 2), (1, 2)):
        a, b = np.meshgrid(axes[i], axes[j], indexing="ij")
        k = 1 - i  # the other horizontal axis
        for val in (lo[k], hi[k]):
            p = np.zeros((a.size, 3))
            p[:, i], p[:, j], p[:, k] = a.ravel(), b.ravel(), val
            faces.append(p)
    return np.concatenate(faces).astype(np.float32)

"""Toy box-pushing episodes in the simulator's dataset format, for tests, smoke runs and benches.

A rigid box (a grid of particles on the table) and a cylindrical pusher (a ring of tool points)
in the plane. Kinematic rules, no physics engine, so data is instant and exactly reproducible:

- ``attached``: the box is carried along by the pusher's motion every step.
- ``push``: the pusher moves freely; when its disc overlaps the box's footprint after the move,
  the box is translated along the push by the overlap (the pusher shoves it out of the way).

Episodes are written with ``services.sim.dataset`` (same HDF5 layout and manifest as real
generated data), so the training code cannot tell them apart.

Legend: T frames, N box particles, M pusher points.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from services.sim import dataset as ds

log = logging.getLogger(__name__)

TASK = "toy_box"
BOX_HALF = 0.04  # m, half side of the box footprint
PUSHER_RADIUS = 0.015  # m
MAX_STEP = 0.02  # m per control period


def _box_particles(centre: np.ndarray, per_side: int) -> np.ndarray:
    g = np.linspace(-BOX_HALF, BOX_HALF, per_side)
    xs, ys, zs = np.meshgrid(g, g, np.linspace(0.0, 2 * BOX_HALF, max(2, per_side // 2)), indexing="ij")
    grid = np.stack([xs.ravel(), ys.ravel(), zs.ravel()], axis=1)  # (N, 3)
    return (grid + centre).astype(np.float32)


def _pusher_points(centre: np.ndarray, m: int) -> np.ndarray:
    a = np.linspace(0, 2 * np.pi, m, endpoint=False)
    ring = np.stack([PUSHER_RADIUS * np.cos(a), PUSHER_RADIUS * np.sin(a), np.full(m, 0.02)], axis=1)
    return (ring + centre).astype(np.float32)  # (M, 3)


def _overlap_push(box_c: np.ndarray, pusher: np.ndarray, move: np.ndarray) -> np.ndarray:
    """Box translation when the pusher disc ends inside the box footprint grown by its radius."""
    rel = pusher[:2] - box_c[:2]
    reach = BOX_HALF + PUSHER_RADIUS
    if np.all(np.abs(rel) < reach) and np.linalg.norm(move[:2]) > 0:
        d = move[:2] / np.linalg.norm(move[:2])
        # Move the box along the push until the pusher is back on the grown footprint's boundary.
        lo, hi = 0.0, 2 * reach
        for _ in range(30):
            mid = 0.5 * (lo + hi)
            if np.all(np.abs(rel - mid * d) < reach):
                lo = mid
            else:
                hi = mid
        return np.array([hi * d[0], hi * d[1], 0.0])
    return np.zeros(3)


def _perceive(points: np.ndarray, rng: np.random.Generator, noise: float = 0.002) -> ds.Perceived:
    """A stand-in for perception: per frame a shuffled, noisy copy with ~10% of slots missing."""
    T, N, _ = points.shape
    out = np.zeros_like(points)
    valid = rng.random((T, N)) > 0.1
    valid[:, 0] = True
    for t in range(T):
        out[t] = points[t, rng.permutation(N)] + rng.normal(0, noise, (N, 3))
    out[~valid] = 0.0
    return ds.Perceived(points=out.astype(np.float32), valid=valid, material=np.full(N, ds.RIGID, np.uint8))


def make_episode(seed: int, frames: int = 20, mode: str = "attached", per_side: int = 4, tool_points: int = 8,
                 task: str = TASK, perceived: bool = False) -> ds.Episode:
    """One toy episode, determined by ``seed``.

    Args:
        seed: RNG seed.
        frames: T.
        mode: ``attached`` or ``push`` (see module doc).
        per_side: box grid resolution; N = per_side**2 * max(2, per_side // 2).
        tool_points: M.
        task: task name written into the episode.
        perceived: also store a perceived cloud (shuffled, noisy, ~10% missing: no correspondence).
    """
    if mode not in ("attached", "push"):
        raise ValueError(f"mode must be 'attached' or 'push', got {mode!r}")
    if frames < 2:
        raise ValueError(f"frames must be >= 2, got {frames}")
    rng = np.random.default_rng(seed)
    box_c = np.array([rng.uniform(0.3, 0.5), rng.uniform(-0.15, 0.15), 0.0])
    side = rng.uniform(0, 2 * np.pi)
    pusher = box_c + np.array([np.cos(side), np.sin(side), 0.0]) * (BOX_HALF + PUSHER_RADIUS + 0.005)
    heading = box_c[:2] - pusher[:2]
    pts, tool, acts, poses = [], [], [], []
    for t in range(frames):
        pts.append(_box_particles(box_c, per_side))
        tool.append(_pusher_points(pusher, tool_points))
        poses.append(np.r_[pusher + [0, 0, 0.02], 1.0, 0.0, 0.0, 0.0])
        if t == frames - 1:
            break
        # Mostly toward the box (so contact is common), with random turns and speeds.
        ang = np.arctan2(heading[1], heading[0]) + rng.normal(0, 0.6)
        move = np.array([np.cos(ang), np.sin(ang), 0.0]) * rng.uniform(0.2, 1.0) * MAX_STEP
        if mode == "attached":
            box_shift = move
        else:
            box_shift = _overlap_push(box_c, pusher + move, move)
        pusher = pusher + move
        box_c = box_c + box_shift
        heading = box_c[:2] - pusher[:2] if rng.random() < 0.7 else rng.normal(size=2)
        acts.append(move.astype(np.float32))
    n = pts[0].shape[0]
    points = np.stack(pts)
    return ds.Episode(
        task=task, seed=seed, points=points, material=np.full(n, ds.RIGID, np.uint8),
        object_id=np.zeros(n, np.uint16), objects=[{"id": 0, "name": "box", "material": ds.RIGID}],
        tool_points=np.stack(tool), tool_arm=np.zeros(tool_points, np.uint8), actions=np.stack(acts),
        ee_pose=np.stack(poses).astype(np.float32)[:, None, :], generator_version="pf-worldmodel-toy-1",
        perceived=_perceive(points, rng) if perceived else None)


def write_dataset(folder: str | Path, episodes: int = 12, frames: int = 20, mode: str = "attached",
                  seed: int = 0, **kw) -> Path:
    """Write ``episodes`` toy episodes and a manifest into ``folder`` (created if needed)."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    manifest = ds.new_manifest(kw.get("task", TASK), [ds.RIGID], {"mode": mode, "frames": frames, "seed": seed},
                               generator_version="pf-worldmodel-toy-1")
    for i in range(episodes):
        ep = make_episode(seed * 100003 + i, frames=frames, mode=mode, **kw)
        name = ds.episode_filename(i)
        ds.write_episode(folder / name, ep)
        ds.upsert_entry(manifest, ds.manifest_entry(folder, name, ep.seed, ds.assign_split(i, episodes), frames))
    ds.write_manifest(folder, manifest)
    log.info("wrote %d toy episodes (%s) to %s", episodes, mode, folder)
    return folder

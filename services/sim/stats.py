"""`pf data stats`: how often each material moves in a dataset's k-step windows (issue 39).

A world model can only learn an interaction the data shows. For every episode and every k-step
window (start frames t = 0 .. T - k - 1, the windows ``pf eval`` scores), each material's centroid
shift from frame t to t + k is measured; the window is a *moving* window of that material when the
shift is longer than ``MOVE_THRESHOLD_M``. Reported per material: the share of moving windows over
all splits and per split, with the counts.

Fast on large datasets: only ``particles/points`` and ``particles/material`` are read (h5py, no
checksum), and the shifts of one episode are one vectorised difference of centroids.

Legend: T frames, N particles, W = T - k windows.
"""

from __future__ import annotations

import os
from pathlib import Path

import h5py
import numpy as np

from services.sim.dataset import END_EFFECTOR, MATERIAL_NAMES, SPLITS, load_manifest

# A material "moves" in a k-step window when its true centroid moves more than this (metres)
# between the window's first frame and its last. ``pf eval``'s interaction metrics use the same.
MOVE_THRESHOLD_M = 0.005
DEFAULT_K = 5


def centroid_shifts(points: np.ndarray, material: np.ndarray, k: int) -> dict[int, np.ndarray]:
    """Length of each material's centroid shift over every k-step window of one episode.

    Args:
        points: (T, N, 3) particles.
        material: (N,) material code per particle.
        k: window length in steps.

    Returns:
        {material code: (W,) shift lengths in metres, W = max(T - k, 0)}, end effector aside.
    """
    out = {}
    for code in np.unique(material):
        if code == END_EFFECTOR:
            continue
        c = points[:, material == code].astype(np.float64).mean(1)  # (T, 3)
        out[int(code)] = np.linalg.norm(c[k:] - c[:-k], axis=1) if len(c) > k else np.zeros(0)
    return out


def dataset_stats(folder: str | os.PathLike, k: int = DEFAULT_K, threshold: float = MOVE_THRESHOLD_M) -> dict:
    """Share of moving windows per material, over all splits and per split.

    Returns:
        ``{"task", "episodes", "k", "threshold_m", "materials": {name: {"code", "all": counts,
        "train": counts, "val": counts, "test": counts}}}`` with counts ``{"moving", "windows", "share"}``
        (share None where a split has no window).
    """
    if k < 1:
        raise ValueError(f"k must be >= 1, got {k}")
    folder = Path(folder)
    manifest = load_manifest(folder)
    moving: dict[int, dict[str, int]] = {}
    windows: dict[int, dict[str, int]] = {}
    for e in manifest["episodes"]:
        with h5py.File(folder / e["file"], "r") as f:
            points, material = f["particles/points"][()], f["particles/material"][()]
        for code, length in centroid_shifts(points, material, k).items():
            for split in ("all", e["split"]):
                moving.setdefault(code, dict.fromkeys(("all", *SPLITS), 0))[split] += int((length > threshold).sum())
                windows.setdefault(code, dict.fromkeys(("all", *SPLITS), 0))[split] += len(length)
    mats = {}
    for code in sorted(moving):
        mats[MATERIAL_NAMES.get(code, str(code))] = {"code": code, **{
            s: {"moving": moving[code][s], "windows": windows[code][s],
                "share": moving[code][s] / windows[code][s] if windows[code][s] else None}
            for s in ("all", *SPLITS)}}
    return {"task": manifest["task"], "episodes": len(manifest["episodes"]), "k": k, "threshold_m": threshold,
            "materials": mats}


def stats_table(stats: dict) -> str:
    """``dataset_stats`` as a small Markdown table (a row per material, a column per split)."""
    cols = ("all", *SPLITS)
    lines = [f"{stats['task']}: {stats['episodes']} episodes, {stats['k']}-step windows in which a material's "
             f"centroid moves more than {1000 * stats['threshold_m']:g} mm",
             "", "| material | " + " | ".join(cols) + " |", "|---|" + "---|" * len(cols)]
    for name, m in stats["materials"].items():
        cells = [f"{100 * m[s]['share']:.1f} % ({m[s]['moving']} of {m[s]['windows']})" if m[s]["share"] is not None
                 else "–" for s in cols]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"

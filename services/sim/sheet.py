"""Contact sheet of a dataset: particles coloured by material and the tool, several frames per episode.

Each episode is one row pair: top-down (x-y) views above side (x-z) views, frames evenly spaced.
If the episode has rendered images, the left image of the last frame is added at the row's end.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from services.sim.dataset import MATERIAL_NAMES, episode_paths, load_manifest, read_episode
from services.sim.world import TABLE_CENTER, TABLE_HALF

log = logging.getLogger(__name__)

MATERIAL_COLOURS = {0: "#202020", 1: "#d62728", 2: "#2ca02c", 3: "#17becf", 4: "#1f3fbf"}


def contact_sheet(folder: str, out: str, episodes: int = 4, frames: int = 5) -> Path:
    """Draw the sheet to ``out`` (PNG) and return its path.

    Args:
        folder: dataset folder.
        out: PNG path.
        episodes: rows (first episodes of the manifest).
        frames: columns per episode.
    """
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    man = load_manifest(folder)
    paths = episode_paths(folder)[:episodes]
    if not paths:
        raise ValueError(f"{folder}: the manifest lists no episodes")
    eps = [read_episode(p) for p in paths]
    has_img = any(ep.render is not None for ep in eps)
    cols = frames + int(has_img)
    fig, axes = plt.subplots(2 * len(eps), cols, figsize=(2.4 * cols, 3.6 * len(eps)), squeeze=False,
                             gridspec_kw={"height_ratios": [2, 1] * len(eps)})
    lo, hi = TABLE_CENTER - TABLE_HALF, TABLE_CENTER + TABLE_HALF
    for r, (ep, path) in enumerate(zip(eps, paths)):
        idx = np.linspace(0, ep.n_frames - 1, frames).round().astype(int)
        colours = [MATERIAL_COLOURS.get(int(m), "#888888") for m in ep.material]
        for c, t in enumerate(idx):
            top, side = axes[2 * r, c], axes[2 * r + 1, c]
            p, tool = ep.points[t], ep.tool_points[t]
            top.scatter(p[:, 0], p[:, 1], s=3, c=colours, linewidths=0)
            top.scatter(tool[:, 0], tool[:, 1], s=6, c="k", marker="x", linewidths=0.8)
            top.set_xlim(lo[0], hi[0])
            top.set_ylim(lo[1], hi[1])
            top.set_aspect("equal")
            top.set_title(f"{path.stem[-6:]} seed {ep.seed} t={t}", fontsize=7)
            side.scatter(p[:, 0], p[:, 2], s=3, c=colours, linewidths=0)
            side.scatter(tool[:, 0], tool[:, 2], s=6, c="k", marker="x", linewidths=0.8)
            side.set_xlim(lo[0], hi[0])
            side.set_ylim(-0.01, 0.25)
            for ax in (top, side):
                ax.tick_params(labelsize=5)
        if has_img:
            ax = axes[2 * r, frames]
            if ep.render is not None:
                ax.imshow(ep.render.left[-1])
                ax.set_title("left image, last frame", fontsize=7)
            ax.axis("off")
            axes[2 * r + 1, frames].axis("off")
    names = {int(m): MATERIAL_NAMES[int(m)] for m in man["materials"]}
    legend = "  ".join(f"{n} ({MATERIAL_COLOURS[m]})" for m, n in names.items())
    fig.suptitle(f"{man['task']}: {len(man['episodes'])} episodes; top: x-y, bottom: x-z; "
                 f"materials {legend}; tool x", fontsize=8)
    fig.tight_layout()
    out_path = Path(out)
    fig.savefig(out_path, dpi=110)
    plt.close(fig)
    return out_path

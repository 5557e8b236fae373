"""Evaluation figures: rollout error per step, predicted vs true particles, attention heat map.

All figures are written with matplotlib's Agg backend (no display needed).

Legend: k steps, N object particles, M tool points, S = N + M tokens.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

log = logging.getLogger(__name__)

MATERIAL_COLOURS = {1: "tab:blue", 2: "tab:orange", 3: "tab:green", 4: "tab:purple"}


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save_figure(fig, path: str | Path) -> Path:
    """Lay ``fig`` out, write it to ``path`` and free it (pyplot keeps every open figure)."""
    fig.tight_layout()
    fig.savefig(path)
    _plt().close(fig)
    return Path(path)


def rollout_error_plot(path: str | Path, task: str, curves: dict[str, dict[str, list[float]]]) -> Path:
    """Error after each rollout step, one line per method.

    Args:
        path: PNG to write.
        task: title.
        curves: method label -> ``per_step`` dict of ``metrics.summarize`` (lists of k values).
    """
    plt = _plt()
    panels = (("mse", "MSE (m²)"), ("cd", "CD (m)"), ("cd_hd", "CD+HD (m)"))
    fig, axes = plt.subplots(1, len(panels), figsize=(4.2 * len(panels), 3.6), dpi=100)
    for ax, (key, title) in zip(axes, panels):
        for label, per in curves.items():
            v = per[key]
            ax.plot(range(1, len(v) + 1), v, marker="o", label=label)
        ax.set_xlabel("rollout step")
        ax.set_ylabel(title)
        ax.grid(True, alpha=0.3)
        ax.set_yscale("log")
    axes[0].legend(fontsize=8)
    fig.suptitle(f"{task}: rollout error vs step (test split)")
    return save_figure(fig, path)


def overlay_plot(path: str | Path, task: str, truth: np.ndarray, preds: dict[str, np.ndarray], material: np.ndarray,
                 tool: np.ndarray, steps: list[int], start: np.ndarray | None = None) -> Path:
    """Top-down (x, y) and side (x, z) views of predicted vs true particles after a few steps.

    Args:
        path: PNG to write.
        task: title.
        truth: (k, N, 3) true particles after each step.
        preds: method label -> (k, N, 3) predicted particles.
        material: (N,) codes (prediction colour).
        tool: (k, M, 3) tool points after each step.
        steps: 1-based steps to show (columns).
        start: optional (N, 3) state at the start of the window (drawn faint).
    """
    plt = _plt()
    rows = len(preds)
    fig, axes = plt.subplots(2 * rows, len(steps), figsize=(3.2 * len(steps), 2.8 * 2 * rows), dpi=90, squeeze=False)
    colours = np.array([MATERIAL_COLOURS.get(int(m), "tab:gray") for m in material])
    allp = np.concatenate([truth.reshape(-1, 3), tool.reshape(-1, 3)] + [p.reshape(-1, 3) for p in preds.values()])
    lo, hi = allp.min(0), allp.max(0)
    pad = 0.05 * (hi - lo).max() + 1e-3
    for r, (label, pred) in enumerate(preds.items()):
        for c, s in enumerate(steps):
            for v, (i, j, name) in enumerate(((0, 1, "y"), (0, 2, "z"))):
                ax = axes[2 * r + v, c]
                if start is not None:
                    ax.scatter(start[:, i], start[:, j], s=4, c="0.85", linewidths=0)
                ax.scatter(truth[s - 1, :, i], truth[s - 1, :, j], s=10, facecolors="none", edgecolors="k",
                           linewidths=0.5, label="true")
                ax.scatter(pred[s - 1, :, i], pred[s - 1, :, j], s=6, c=colours, linewidths=0, label="predicted")
                ax.scatter(tool[s - 1, :, i], tool[s - 1, :, j], s=6, c="red", marker="x", linewidths=0.8,
                           label="end effector")
                ax.set_xlim(lo[i] - pad, hi[i] + pad)
                ax.set_ylim(lo[j] - pad, hi[j] + pad)
                ax.set_aspect("equal", adjustable="box")
                ax.tick_params(labelsize=6)
                ax.set_title(f"{label}: step {s} ({'top' if v == 0 else 'side'})", fontsize=8)
                ax.set_ylabel(f"{name} (m)", fontsize=7)
    axes[0, 0].legend(fontsize=6, loc="best")
    fig.suptitle(f"{task}: predicted (colour) vs true (black rings) particles")
    return save_figure(fig, path)


def attention_plot(path: str | Path, title: str, amap) -> Path:
    """Block-wise attention heat map (paper Fig. 3): rows query particle i, columns key particle j."""
    plt = _plt()
    fig, (ax, axb) = plt.subplots(1, 2, figsize=(10, 4.6), dpi=100, gridspec_kw={"width_ratios": [1.4, 1]})
    w = amap.weights
    # Clip to the 1st..99th percentile: a few self-attention peaks would otherwise wash out the blocks.
    vmin, vmax = float(np.quantile(w, 0.01)), float(np.quantile(w, 0.99))
    if vmax <= vmin:
        vmin, vmax = float(w.min()), float(w.max()) + 1e-12
    im = ax.imshow(w, cmap="viridis", vmin=vmin, vmax=vmax, interpolation="nearest")
    for b in amap.bounds[1:-1]:
        ax.axhline(b - 0.5, color="w", lw=0.6)
        ax.axvline(b - 0.5, color="w", lw=0.6)
    mids = (amap.bounds[:-1] + amap.bounds[1:]) / 2 - 0.5
    ax.set_xticks(mids, amap.groups, rotation=30, ha="right", fontsize=7)
    ax.set_yticks(mids, amap.groups, fontsize=7)
    ax.set_xlabel("key particle j")
    ax.set_ylabel("query particle i")
    fig.colorbar(im, ax=ax, fraction=0.046)
    layer = "mean over layers" if amap.layer == -1 else f"layer {amap.layer + 1}"
    ax.set_title(f"attention i -> j ({layer}, heads averaged)", fontsize=9)
    imb = axb.imshow(amap.block, cmap="magma", vmin=0.0, vmax=1.0)
    for r in range(len(amap.groups)):
        for c in range(len(amap.groups)):
            axb.text(c, r, f"{amap.block[r, c]:.2f}", ha="center", va="center", fontsize=7,
                     color="w" if amap.block[r, c] < 0.6 else "k")
    axb.set_xticks(range(len(amap.groups)), amap.groups, rotation=30, ha="right", fontsize=7)
    axb.set_yticks(range(len(amap.groups)), amap.groups, fontsize=7)
    axb.set_title("share of a query's attention per group", fontsize=9)
    fig.colorbar(imb, ax=axb, fraction=0.046)
    fig.suptitle(title)
    return save_figure(fig, path)

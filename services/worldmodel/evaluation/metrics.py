"""Dynamics-prediction metrics of a world model on held-out episodes (paper Table 1 and 2).

For every test episode and every start frame t (with t + k < T, every ``stride`` frames) the
model is rolled out k steps from the ground-truth state at t with the recorded actions, feeding
it its own predictions. Each predicted cloud after step s = 1..k is compared with the true one:

- ``mse``: mean squared Euclidean error with known correspondences (m^2), ``geometry.mse``;
- ``cd``: Chamfer distance (m), ``geometry.chamfer``;
- ``hd``: Hausdorff distance as the benchmark defines it (m), ``geometry.hausdorff``;
- ``cd_hd``: ``cd + hd``, the paper's CD+HD.

Summaries: ``step1`` (the one-step prediction the paper's figures show), ``rollout`` (the mean
over the k steps) and ``per_step`` (the curve over s). Every window counts once.

Legend: W windows, k steps, N object particles, M tool points, A action width.
"""

from __future__ import annotations

import dataclasses
import logging
from pathlib import Path

import numpy as np
import torch

from services.common import geometry
from services.common.checks import at_least
from services.sim import dataset as ds

log = logging.getLogger(__name__)

METRICS = ("mse", "cd", "hd", "cd_hd")


@dataclasses.dataclass
class EvalConfig:
    """How windows are cut from the test episodes.

    Attributes:
        k: rollout steps per window (the paper trains and evaluates with k = 5).
        stride: frames between consecutive window starts.
        batch_size: windows per forward pass.
    """

    k: int = 5
    stride: int = 1
    batch_size: int = 64

    def __post_init__(self) -> None:
        at_least(self, 1, "k", "stride", "batch_size")


class NoMotion:
    """The reference "world model" that predicts nothing moves (x_{t+1} = x_t): a floor for every table."""

    name = "no-motion"
    kind = "no-motion"

    def rollout(self, points, material, ee_points, ee_arm, actions) -> torch.Tensor:
        """(B, N, 3) points, (B, H, A) actions -> (B, H, N, 3) copies of the points."""
        points = torch.as_tensor(points, dtype=torch.float32)
        return points.unsqueeze(1).expand(-1, actions.shape[1], -1, -1).clone()


def window_starts(frames: int, k: int, stride: int = 1) -> list[int]:
    """Start frames t of the k-step windows of a T-frame episode (t + k <= T - 1)."""
    return list(range(0, max(0, frames - k), stride))


def step_errors(pred: torch.Tensor, truth: torch.Tensor) -> dict[str, np.ndarray]:
    """Per-window, per-step errors of predicted against true clouds.

    Args:
        pred: (W, k, N, 3) predicted object particles.
        truth: (W, k, N, 3) true particles (same order: correspondence known).

    Returns:
        dict of (W, k) float64 arrays, keys ``METRICS``.
    """
    W, k, N, _ = pred.shape
    a = pred.reshape(W * k, N, 3).float()
    b = truth.reshape(W * k, N, 3).to(a)
    out = {"mse": geometry.mse(a, b), "cd": geometry.chamfer(a, b), "hd": geometry.hausdorff(a, b)}
    res = {key: v.double().cpu().numpy().reshape(W, k) for key, v in out.items()}
    res["cd_hd"] = res["cd"] + res["hd"]
    return res


@torch.no_grad()
def episode_rollouts(wm, ep: ds.Episode, cfg: EvalConfig) -> tuple[np.ndarray, torch.Tensor, torch.Tensor]:
    """Predicted and true k-step rollouts of every window of one episode.

    Args:
        wm: a ``WorldModel``.
        ep: the episode.
        cfg: windowing.

    Returns:
        ``(starts (W,), pred (W, k, N, 3), truth (W, k, N, 3))`` on the CPU; W may be 0.
    """
    starts = window_starts(ep.n_frames, cfg.k, cfg.stride)
    N = ep.points.shape[1]
    if not starts:
        empty = torch.zeros(0, cfg.k, N, 3)
        return np.zeros(0, int), empty, empty
    pts = torch.from_numpy(ep.points)  # (T, N, 3)
    tool = torch.from_numpy(ep.tool_points)  # (T, M, 3)
    acts = torch.from_numpy(ep.actions)  # (T-1, A)
    preds, truths = [], []
    for i in range(0, len(starts), cfg.batch_size):
        t = torch.tensor(starts[i:i + cfg.batch_size])
        steps = t[:, None] + torch.arange(cfg.k)  # (W, k) action indices
        pred = wm.rollout(pts[t], ep.material, tool[t], ep.tool_arm, acts[steps])  # (W, k, N, 3)
        preds.append(pred.cpu())
        truths.append(pts[steps + 1])
    return np.asarray(starts), torch.cat(preds), torch.cat(truths)


def evaluate_episodes(wm, paths: list[Path], cfg: EvalConfig, progress: bool = False,
                      interaction: bool = False) -> dict[str, np.ndarray]:
    """Per-window, per-step errors of ``wm`` over all windows of the episode files.

    Args:
        interaction: also gather each material's per-window centroid shifts and errors
            (``interaction.window_motion``) from the same rollouts.

    Returns:
        dict of (W, k) arrays (keys ``METRICS``) plus ``episode`` (W,) and ``start`` (W,), and with
        ``interaction`` the ``motion/<code>/<field>`` arrays (reduced by
        ``interaction.summarize_interaction``).
    """
    from tqdm import tqdm

    from services.worldmodel.evaluation.interaction import window_motion

    parts: dict[str, list[np.ndarray]] = {key: [] for key in (*METRICS, "episode", "start")}
    for i, path in enumerate(tqdm(paths, desc=f"eval {wm.name}", disable=not progress, leave=False)):
        ep = ds.read_episode(path, render=False)
        starts, pred, truth = episode_rollouts(wm, ep, cfg)
        if not len(starts):
            log.warning("%s has %d frames: no %d-step window", path, ep.n_frames, cfg.k)
            continue
        for key, v in step_errors(pred, truth).items():
            parts[key].append(v)
        if interaction:
            for key, v in window_motion(ep.points[starts], pred, truth, ep.material).items():
                parts.setdefault(key, []).append(v)
        parts["episode"].append(np.full(len(starts), i))
        parts["start"].append(starts)
    if not parts["start"]:
        raise ValueError(f"no episode of {len(paths)} has more than k={cfg.k} frames")
    return {key: np.concatenate(v) for key, v in parts.items()}


def summarize(errors: dict[str, np.ndarray]) -> dict:
    """One-step, k-step-mean and per-step means of per-window errors (plain floats, JSON-ready)."""
    out: dict = {"windows": int(errors["cd"].shape[0]), "step1": {}, "rollout": {}, "per_step": {}}
    for key in METRICS:
        if key not in errors:  # MSE of a model without correspondence (an image model's lifted clouds)
            continue
        e = errors[key]  # (W, k)
        out["step1"][key] = float(e[:, 0].mean())
        out["rollout"][key] = float(e.mean())
        out["per_step"][key] = [float(v) for v in e.mean(axis=0)]
    return out

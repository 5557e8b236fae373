"""Interaction metrics: how much of each material's motion a world model predicts (issue 39, point 1).

The paper's claim is about interactions between materials (the rope moves the grains, the lifted
cloth makes the grains slide). The whole-cloud errors of ``metrics`` mix every material, so a model
that learns the tool-held object and predicts nothing for the passive one can still rank well.
Here each material is scored on its own, on the windows where it really moves.

Over the test split's k-step windows (``metrics.window_starts``, the windows of the k-step table,
with the same rollout), for each material present in the task:

- **moving windows**: the windows whose true centroid of that material's particles moves more than
  ``MOVE_THRESHOLD_M`` (5 mm) between the window's first frame (t) and its last (t + k);
- **captured** (over the moving windows): the predicted centroid shift (prediction at t + k minus
  the true centroid at t) projected on the true centroid shift, divided by the true shift's length,
  aggregated as a *ratio of sums*: ``sum_w proj_w / sum_w |true_w|`` (long moves weigh more; one
  noisy short move cannot dominate). 0 = predicts no motion (or motion across the true one),
  1 = the true shift, 0.5 = half of it; it can exceed 1 or fall below 0. ``captured_median`` is the
  median of the per-window ratios ``proj_w / |true_w|``;
- **below no motion** (over the moving windows): ``1 - sum_w e_w(pred) / sum_w e_w(no motion)``, with
  ``e_w`` the CD+HD (``geometry.chamfer + geometry.hausdorff``) between the predicted and the true
  particles *of that material only*, averaged over the window's k steps; "no motion" keeps the
  material's particles where they were at t. 0 = no better than "nothing moves", 1 = exact;
  negative = worse than "nothing moves". CD+HD rather than MSE so that models without
  correspondence (an image model's lifted clouds) are scored the same way.

``windows`` (moving) and ``total`` (windows with that material) come with every figure.

The per-window figures are gathered during the rollout (``window_motion``, called by
``metrics.evaluate_episodes(..., interaction=True)``) under keys ``motion/<code>/<field>`` of the
errors dict, and reduced by ``summarize_interaction``.

Legend: W windows, k steps, N object particles.
"""

from __future__ import annotations

import numpy as np
import torch

from services.common import geometry
from services.sim.dataset import END_EFFECTOR, MATERIAL_NAMES
from services.sim.stats import MOVE_THRESHOLD_M  # noqa: F401 (re-exported: the one threshold, `pf data stats`' too)

# The per-window fields ``window_motion`` returns for each material.
FIELDS = ("true_shift", "pred_shift", "err", "err_still")
PREFIX = "motion/"


def motion_key(code: int, field: str) -> str:
    """Key of one per-window field of one material in an errors dict: ``motion/<code>/<field>``."""
    return f"{PREFIX}{int(code)}/{field}"


def _masked_cd_hd(a: torch.Tensor, b: torch.Tensor, mask: torch.Tensor | None = None) -> np.ndarray:
    """(n, P, 3) vs (n, Q, 3) -> (n,) CD + HD (float64); ``mask`` (n, P) marks a's valid points."""
    return (geometry.chamfer(a, b, mask) + geometry.hausdorff(a, b, mask)).double().cpu().numpy()


def window_motion(start: np.ndarray | torch.Tensor, pred: torch.Tensor, truth: torch.Tensor,
                  material: np.ndarray) -> dict[str, np.ndarray]:
    """Per-window, per-material centroid shifts and errors of one batch of k-step rollouts.

    Args:
        start: (W, N, 3) true particles at each window's first frame t.
        pred: (W, k, N, 3) predicted particles at t + 1 .. t + k.
        truth: (W, k, N, 3) true particles at t + 1 .. t + k.
        material: (N,) material code per particle.

    Returns:
        For each material code c present (end effector aside), ``motion_key(c, f)`` for f in ``FIELDS``:
        ``true_shift`` / ``pred_shift`` (W, 3) centroid shift from t to t + k (the prediction's from the
        true centroid at t), ``err`` / ``err_still`` (W,) CD+HD of that material's particles, mean over
        the k steps, of the prediction / of "nothing moves".
    """
    start = torch.as_tensor(start, dtype=torch.float32)
    pred, truth = pred.float(), truth.float()
    W, k, N, _ = pred.shape
    material = np.asarray(material)
    out: dict[str, np.ndarray] = {}
    for code in np.unique(material):
        if code == END_EFFECTOR:
            continue
        idx = torch.from_numpy(np.flatnonzero(material == code))
        s, p, t = start[:, idx], pred[:, :, idx], truth[:, :, idx]  # (W, n, 3), (W, k, n, 3) x 2
        c0 = s.mean(1)  # (W, 3)
        n = len(idx)
        still = s.unsqueeze(1).expand(-1, k, -1, -1)  # (W, k, n, 3)
        flat = (W * k, n, 3)
        out[motion_key(code, "true_shift")] = (t[:, -1].mean(1) - c0).double().numpy()
        out[motion_key(code, "pred_shift")] = (p[:, -1].mean(1) - c0).double().numpy()
        out[motion_key(code, "err")] = _masked_cd_hd(p.reshape(flat), t.reshape(flat)).reshape(W, k).mean(1)
        out[motion_key(code, "err_still")] = _masked_cd_hd(still.reshape(flat), t.reshape(flat)).reshape(W, k).mean(1)
    return out


def materials_in(errors: dict[str, np.ndarray]) -> list[int]:
    """Material codes that have per-window motion fields in ``errors``, ascending."""
    return sorted({int(key[len(PREFIX):].split("/")[0]) for key in errors if key.startswith(PREFIX)})


def material_summary(true_shift: np.ndarray, pred_shift: np.ndarray, err: np.ndarray, err_still: np.ndarray,
                     threshold: float = MOVE_THRESHOLD_M) -> dict:
    """Captured motion and error below "nothing moves" over the windows where the material moves.

    Args:
        true_shift, pred_shift: (W, 3) true and predicted centroid shifts over each window.
        err, err_still: (W,) the prediction's and "nothing moves"' error on the material's particles.
        threshold: a window counts when ``|true_shift| > threshold`` (metres).

    Returns:
        ``windows`` (moving), ``total``, ``captured`` (ratio of sums), ``captured_median``,
        ``below_no_motion`` (a fraction), ``cd_hd`` and ``cd_hd_no_motion`` (mean over the moving
        windows, m), ``true_shift_m`` and ``pred_along_m`` (mean true length and mean projection, m);
        the figures are None when no window moves.
    """
    length = np.linalg.norm(true_shift, axis=1)  # (W,)
    moving = length > threshold
    out: dict = {"windows": int(moving.sum()), "total": int(len(length))}
    if not moving.any():
        return {**out, **dict.fromkeys(("captured", "captured_median", "below_no_motion", "cd_hd", "cd_hd_no_motion",
                                        "true_shift_m", "pred_along_m"))}
    L = length[moving]
    proj = (pred_shift[moving] * true_shift[moving]).sum(1) / L  # (Wm,) predicted shift along the true one
    e, e0 = err[moving], err_still[moving]
    return {**out, "captured": float(proj.sum() / L.sum()), "captured_median": float(np.median(proj / L)),
            "below_no_motion": float(1.0 - e.sum() / e0.sum()) if e0.sum() > 0 else None,
            "cd_hd": float(e.mean()), "cd_hd_no_motion": float(e0.mean()),
            "true_shift_m": float(L.mean()), "pred_along_m": float(proj.mean())}


def summarize_interaction(errors: dict[str, np.ndarray], threshold: float = MOVE_THRESHOLD_M) -> dict:
    """The JSON-ready interaction section of one model: ``{"threshold_m", "error", "materials": {name: ...}}``.

    ``materials`` maps each material's name (``dataset.MATERIAL_NAMES``) to ``material_summary``'s
    figures plus its ``code``; ``errors`` holds the ``motion/<code>/<field>`` arrays of
    ``window_motion`` concatenated over the test windows.
    """
    mats = {}
    for code in materials_in(errors):
        fields = {f: errors[motion_key(code, f)] for f in FIELDS}
        mats[MATERIAL_NAMES.get(code, str(code))] = {"code": code, **material_summary(**fields, threshold=threshold)}
    return {"threshold_m": threshold, "error": "cd_hd", "materials": mats}


def lifted_window_motion(start: np.ndarray, truth: np.ndarray, material: np.ndarray, start_lift, clouds: list
                         ) -> dict[str, np.ndarray]:
    """``window_motion``'s fields for one window of an image model, whose prediction is lifted clouds.

    A lifted cloud has no correspondence with the true particles but has a material per slot, so
    each material's predicted shift is the centroid of its valid slots at t + k minus that of the
    lifted start frame (the model's own view of t: perception's offset cancels), and its error the
    CD+HD of its valid slots against the true particles of that material. A material perception
    finds in no slot of a cloud counts as not moved (shift 0) and is scored from the true start.

    Args:
        start: (N, 3) true particles at t; truth: (k, N, 3) at t + 1 .. t + k; material: (N,).
        start_lift: the lifted start frame (``dinowm.lift.Lifted``: points, valid, material).
        clouds: the k lifted predicted frames.

    Returns:
        ``motion_key(c, f)`` -> arrays with a leading window axis of 1.
    """
    out: dict[str, np.ndarray] = {}
    k = len(clouds)
    for code in np.unique(material):
        if code == END_EFFECTOR:
            continue
        sel = material == code
        s, t = start[sel].astype(np.float64), truth[:, sel].astype(np.float64)  # (n, 3), (k, n, 3)
        ok0 = start_lift.valid & (start_lift.material == code)
        preds, masks = [], []
        for c in clouds:
            ok = c.valid & (c.material == code)
            preds.append(c.points if ok.any() else np.broadcast_to(s.mean(0), c.points.shape))
            masks.append(ok if ok.any() else np.ones_like(ok))
        last = clouds[-1].valid & (clouds[-1].material == code)
        shift = (clouds[-1].points[last].mean(0) - start_lift.points[ok0].mean(0)) if last.any() and ok0.any() \
            else np.zeros(3)
        a = torch.from_numpy(np.stack(preds).astype(np.float32))  # (k, P, 3)
        b = torch.from_numpy(t.astype(np.float32))  # (k, n, 3)
        still = torch.from_numpy(np.broadcast_to(s, t.shape).astype(np.float32))
        out[motion_key(code, "true_shift")] = (t[-1].mean(0) - s.mean(0))[None]
        out[motion_key(code, "pred_shift")] = np.asarray(shift, np.float64)[None]
        out[motion_key(code, "err")] = _masked_cd_hd(a, b, torch.from_numpy(np.stack(masks))).reshape(1, k).mean(1)
        out[motion_key(code, "err_still")] = _masked_cd_hd(still, b).reshape(1, k).mean(1)
    return out

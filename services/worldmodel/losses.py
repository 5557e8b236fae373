"""Hybrid supervision (paper Eq. 6) and the evaluation metrics of k-step rollouts.

``L = alpha * CD + (1 - alpha) * HD_soft`` per predicted cloud against its target cloud, averaged
over the k rollout steps and the batch. Neither term needs correspondences, so targets may be
perceived point clouds. ``HD_soft`` is ``services.common.geometry.soft_hausdorff`` (log-mean-exp
of nearest-neighbour distances; see that module for why).

Legend: B windows, k steps, N predicted particles, P target points.
"""

from __future__ import annotations

import torch

from services.common import geometry


def _flat(pred, target, pred_mask, target_mask):
    B, k, N, _ = pred.shape
    a = pred.reshape(B * k, N, 3)
    b = target.reshape(B * k, target.shape[2], 3)
    ma = None if pred_mask is None else pred_mask.unsqueeze(1).expand(B, k, N).reshape(B * k, N)
    mb = None if target_mask is None else target_mask.reshape(B * k, target.shape[2])
    return a, b, ma, mb


def hybrid_loss(pred: torch.Tensor, target: torch.Tensor, pred_mask: torch.Tensor | None,
                target_mask: torch.Tensor | None, alpha: float, temperature: float) -> torch.Tensor:
    """Scalar hybrid loss of a batch of k-step rollouts.

    Args:
        pred: (B, k, N, 3) predicted object particles.
        target: (B, k, P, 3) target clouds.
        pred_mask: (B, N) bool valid predicted particles (the same at every step), or None.
        target_mask: (B, k, P) bool, or None.
        alpha: weight of Chamfer, in [0, 1]; 1 = Chamfer only (the paper's "w/o Hybrid").
        temperature: soft-Hausdorff temperature (metres).
    """
    if not 0.0 <= alpha <= 1.0:
        raise ValueError(f"alpha must be in [0, 1], got {alpha}")
    d_ab, d_ba, ma, mb = geometry.nearest_distances(*_flat(pred, target, pred_mask, target_mask))
    cd = geometry.masked_mean(d_ab, ma) + geometry.masked_mean(d_ba, mb)  # (B*k,)
    if alpha == 1.0:
        return cd.mean()
    hd = geometry.log_mean_exp(d_ab, ma, temperature) + geometry.log_mean_exp(d_ba, mb, temperature)
    return (alpha * cd + (1.0 - alpha) * hd).mean()


@torch.no_grad()
def rollout_metrics(pred: torch.Tensor, target: torch.Tensor, pred_mask: torch.Tensor | None,
                    target_mask: torch.Tensor | None, corresponds: bool) -> dict[str, torch.Tensor]:
    """Per-window metrics averaged over the k steps: ``cd``, ``hd`` (exact), ``mse`` if corresponding.

    Returns:
        dict of (B,) tensors.
    """
    B, k = pred.shape[:2]
    a, b, ma, mb = _flat(pred, target, pred_mask, target_mask)
    cd, hd = geometry.chamfer_hausdorff(a, b, ma, mb)
    out = {"cd": cd.view(B, k).mean(1), "hd": hd.view(B, k).mean(1)}
    if corresponds and a.shape == b.shape:
        m = ma if mb is None else (mb if ma is None else ma & mb)
        out["mse"] = geometry.mse(a, b, m).view(B, k).mean(1)
    return out

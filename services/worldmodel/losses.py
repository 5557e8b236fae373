"""Hybrid supervision (paper Eq. 6) and the evaluation metrics of k-step rollouts.

``L = alpha * CD + (1 - alpha) * HD_soft`` per predicted cloud against its target cloud, averaged
over the k rollout steps and the batch. Neither term needs correspondences, so targets may be
perceived point clouds. ``HD_soft`` is ``services.common.geometry.soft_hausdorff`` (log-mean-exp
of nearest-neighbour distances; see that module for why).

Pseudo-Huber distances (``smooth`` > 0, the training default): each nearest-neighbour distance d
becomes ``sqrt(d^2 + eps^2) - eps``, equal to ``d - eps`` for d >> eps and quadratic below eps.
Why: CD and HD are L1-like, every particle pulls with unit force whatever its error. Most
windows of real pushing data have a still object; once the model predicts a little motion there,
those particles pull back at full strength and pin the model at "nothing moves" (the median
trap of L1 regression). Measured on box_pushing (60 episodes, k=1, 100 AdamW steps, MSE on a
fixed set of training windows, identity = 4.96e-5 m^2): plain hybrid loss 4.96e-5 (no change),
MSE loss 4.27e-5, hybrid with eps = 3 mm 4.29e-5.
Evaluation metrics stay the exact definitions.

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
                target_mask: torch.Tensor | None, alpha: float, temperature: float,
                smooth: float = 0.0) -> torch.Tensor:
    """Scalar hybrid loss of a batch of k-step rollouts.

    Args:
        pred: (B, k, N, 3) predicted object particles.
        target: (B, k, P, 3) target clouds.
        pred_mask: (B, N) bool valid predicted particles (the same at every step), or None.
        target_mask: (B, k, P) bool, or None.
        alpha: weight of Chamfer, in [0, 1]; 1 = Chamfer only (the paper's "w/o Hybrid").
        temperature: soft-Hausdorff temperature (metres).
        smooth: epsilon (metres) of the pseudo-Huber distance ``sqrt(d^2 + eps^2) - eps`` used in
            place of each nearest-neighbour distance d; 0 = plain distances.
    """
    if not 0.0 <= alpha <= 1.0:
        raise ValueError(f"alpha must be in [0, 1], got {alpha}")
    d_ab, d_ba, ma, mb = geometry.nearest_distances(*_flat(pred, target, pred_mask, target_mask))
    if smooth > 0:
        # Padded entries stay 0: sqrt(0 + eps^2) - eps = 0.
        d_ab = (d_ab.square() + smooth**2).sqrt() - smooth
        d_ba = (d_ba.square() + smooth**2).sqrt() - smooth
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

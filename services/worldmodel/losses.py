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

Per-material matching (``groups``, ``--loss-groups material``): Eq. 6 is then taken per material,
each material's predicted particles against that material's target points, and averaged over the
materials present. Why: in a multi-material scene the whole-cloud nearest neighbour of a target
grain pushed ahead of a rope is often a predicted rope particle, so the grains the rope moves give
no gradient to the grains, and the rope's larger errors set the soft-Hausdorff term. Measured on
rope_sweeping (1,000 episodes, the shipped whole-cloud model): on test windows where a grain
moves over 1 cm the grains' mean predicted displacement is 0.03 cm against 0.27 cm true, and a
straight sweep that carries the pile 3-4 cm is predicted to move it 0.05 cm.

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
                smooth: float = 0.0, groups: torch.Tensor | None = None) -> torch.Tensor:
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
        groups: optional (B, N) codes (materials) shared by prediction slot i and target slot i
            (so P = N): the loss is taken per code and averaged over the codes present in each
            window and step (see the module doc). None: the whole cloud at once.
    """
    if not 0.0 <= alpha <= 1.0:
        raise ValueError(f"alpha must be in [0, 1], got {alpha}")
    if groups is None:
        return _hybrid(*_flat(pred, target, pred_mask, target_mask), alpha, temperature, smooth).mean()
    B, k, N, _ = pred.shape
    if groups.shape != (B, N) or target.shape[2] != N:
        raise ValueError(f"groups must be (B, N) = {(B, N)} with targets of N points, got groups "
                         f"{tuple(groups.shape)} and targets of {target.shape[2]}")
    pm = torch.ones(B, N, dtype=torch.bool, device=pred.device) if pred_mask is None else pred_mask
    tm = torch.ones(B, k, N, dtype=torch.bool, device=pred.device) if target_mask is None else target_mask
    total = pred.new_zeros(B * k)
    count = pred.new_zeros(B * k)
    for code in torch.unique(groups).tolist():
        member = groups == code  # (B, N)
        a, b, ma, mb = _flat(pred, target, pm & member, tm & member.unsqueeze(1))
        present = ma.any(1) & mb.any(1)  # (B*k,) rows where this group has points on both sides
        # rows without the group get every point (any finite value) and weight 0
        ma, mb = ma | ~present[:, None], mb | ~present[:, None]
        value = _hybrid(a, b, ma, mb, alpha, temperature, smooth)
        total = total + torch.where(present, value, torch.zeros_like(value))
        count = count + present.to(total.dtype)
    return (total / count.clamp_min(1.0)).mean()


def correspondence_loss(pred: torch.Tensor, target: torch.Tensor, pred_mask: torch.Tensor | None,
                        target_mask: torch.Tensor | None, smooth: float = 0.0,
                        groups: torch.Tensor | None = None) -> torch.Tensor:
    """Scalar mean distance of each predicted particle to its own target particle (metres).

    Only for targets that correspond slot by slot (simulator ground truth, ``Window.corresponds``);
    an auxiliary term beside Eq. 6 (``TrainConfig.match_weight``), not the paper's loss. With
    ``groups`` the mean is taken per code and averaged over the codes present, as in ``hybrid_loss``.

    Args:
        pred: (B, k, N, 3); target: (B, k, N, 3); pred_mask: (B, N) or None; target_mask: (B, k, N) or None.
        smooth: pseudo-Huber epsilon (metres) of each distance; 0 = plain distances.
        groups: optional (B, N) codes.
    """
    B, k, N, _ = pred.shape
    if target.shape != pred.shape:
        raise ValueError(f"correspondence needs targets shaped like the prediction {tuple(pred.shape)}, "
                         f"got {tuple(target.shape)}")
    d = (pred - target).square().sum(-1)  # (B, k, N)
    d = (d + smooth**2).sqrt() - smooth if smooth > 0 else (d + 1e-12).sqrt()
    valid = torch.ones(B, k, N, dtype=torch.bool, device=pred.device)
    if pred_mask is not None:
        valid = valid & pred_mask.unsqueeze(1)
    if target_mask is not None:
        valid = valid & target_mask
    codes = [None] if groups is None else torch.unique(groups).tolist()
    total = pred.new_zeros(B, k)
    count = pred.new_zeros(B, k)
    for code in codes:
        member = valid if code is None else valid & (groups == code).unsqueeze(1)
        n = member.sum(-1)  # (B, k)
        mean = torch.where(member, d, torch.zeros_like(d)).sum(-1) / n.clamp(min=1)
        total = total + torch.where(n > 0, mean, torch.zeros_like(mean))
        count = count + (n > 0).to(total.dtype)
    return (total / count.clamp(min=1.0)).mean()


def _hybrid(a: torch.Tensor, b: torch.Tensor, ma: torch.Tensor | None, mb: torch.Tensor | None, alpha: float,
            temperature: float, smooth: float) -> torch.Tensor:
    """(B,) hybrid loss of clouds a (B, N, 3) against b (B, P, 3) with their masks."""
    d_ab, d_ba, ma, mb = geometry.nearest_distances(a, b, ma, mb)
    if smooth > 0:
        # Padded entries stay 0: sqrt(0 + eps^2) - eps = 0.
        d_ab = (d_ab.square() + smooth**2).sqrt() - smooth
        d_ba = (d_ba.square() + smooth**2).sqrt() - smooth
    cd = geometry.masked_mean(d_ab, ma) + geometry.masked_mean(d_ba, mb)  # (B,)
    if alpha == 1.0:
        return cd
    hd = geometry.log_mean_exp(d_ab, ma, temperature) + geometry.log_mean_exp(d_ba, mb, temperature)
    return alpha * cd + (1.0 - alpha) * hd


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

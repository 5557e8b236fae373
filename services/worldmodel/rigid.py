"""Fewer particles on rigid bodies: the network steps a subsample, the whole body follows it rigidly.

A rigid box carries 150 ground-truth particles, and a world-model step costs in proportion to
the tokens (MLPs) and their square (attention). Yet a rigid body has six degrees of freedom: a
few well-spread particles say as much about its motion as all of them. With ``rigid_points = K``
(a field of the network config, so it travels in the checkpoint):

- training (``EpisodeWindows.reduce_rigid``) keeps K particles of each rigid object, chosen by
  farthest-point sampling on the episode's first frame and the same K in every frame, so the
  ground truth keeps its correspondence; the network learns on the reduced scene;
- every rollout (``StepModel.rollout``; the service, the planner and ``pf eval`` all go through
  it) whose scene holds more than K particles of a rigid material picks K of them the same way
  at the start, rolls the reduced scene out, and after each step moves the full body by the
  least-squares rigid motion (``rigid_fit``) that takes its K particles from the start to
  their predicted place. Other materials are the network's own predictions; the output holds
  every particle of the input, so the metrics of ``pf eval`` are on the full clouds.

One rigid body per rigid material code in a scene, as in every task here (training checks it
against the episodes' object ids and raises otherwise): two separate boxes of one material
would be fitted as one body, so such scenes must leave ``rigid_points`` at 0.

Legend: B samples, N particles, K kept per rigid body, N' = N - (rigid particles) + K, H horizon.
"""

from __future__ import annotations

import torch

from services.common.messages import RIGID

RIGID_MATERIALS = (RIGID,)
MIN_POINTS = 4  # a rigid fit needs three points off a line; four leave room for noise


def check_rigid_points(k: int) -> int:
    """``k`` as an int when it is 0 (off) or at least ``MIN_POINTS``; ValueError otherwise."""
    if isinstance(k, bool) or int(k) != k or not (k == 0 or k >= MIN_POINTS):
        raise ValueError(f"rigid_points must be 0 (off) or an integer >= {MIN_POINTS}, got {k!r}")
    return int(k)


def farthest_points(x: torch.Tensor, member: torch.Tensor, k: int) -> torch.Tensor:
    """Farthest-point sampling of up to ``k`` members per sample, deterministic.

    Starts from the member nearest the members' centroid, then repeatedly adds the member farthest
    from those chosen.

    Args:
        x: (B, N, 3) positions.
        member: (B, N) bool, the particles to choose among.
        k: how many to choose.
    Returns:
        (B, N) bool: the chosen particles (all members where a sample has k or fewer).
    """
    B, N, _ = x.shape
    x = x.detach()
    chosen = torch.zeros_like(member)
    counts = member.sum(1)  # (B,)
    w = member.unsqueeze(-1).to(x.dtype)
    centroid = (x * w).sum(1) / w.sum(1).clamp(min=1.0)  # (B, 3)
    inf = torch.tensor(float("inf"), dtype=x.dtype, device=x.device)
    d = torch.where(member, (x - centroid[:, None]).square().sum(-1), inf)  # (B, N)
    nearest = torch.full((B, N), float("inf"), dtype=x.dtype, device=x.device)  # to the chosen set
    rows = torch.arange(B, device=x.device)
    pick = d.argmin(1)  # (B,)
    for i in range(min(k, N)):
        live = counts > i  # samples that still have members to add
        chosen[rows[live], pick[live]] = True
        nearest = torch.minimum(nearest, (x - x[rows, pick][:, None]).square().sum(-1))
        pick = torch.where(member & ~chosen, nearest, -inf).argmax(1)
    return chosen


def rigid_fit(p: torch.Tensor, q: torch.Tensor, w: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Weighted least-squares rigid motion ``q ~ R p + t`` per sample (Kabsch, no reflection).

    Args:
        p, q: (B, N, 3) corresponding points before and after.
        w: (B, N) non-negative weights (0 leaves a point out).
    Returns:
        R (B, 3, 3) rotations, t (B, 3) translations.
    """
    w = w.to(p.dtype).unsqueeze(-1)  # (B, N, 1)
    total = w.sum(1).clamp(min=torch.finfo(p.dtype).tiny)  # (B, 1)
    pc, qc = (p * w).sum(1) / total, (q * w).sum(1) / total  # (B, 3)
    cov = ((p - pc[:, None]) * w).transpose(1, 2) @ (q - qc[:, None])  # (B, 3, 3)
    U, _, Vh = torch.linalg.svd(cov)
    V = Vh.transpose(1, 2)
    sign = torch.linalg.det(V @ U.transpose(1, 2)).sign()
    sign = torch.where(sign == 0, torch.ones_like(sign), sign)
    D = torch.diag_embed(torch.stack([torch.ones_like(sign), torch.ones_like(sign), sign], -1))
    R = V @ D @ U.transpose(1, 2)
    return R, qc - (R @ pc.unsqueeze(-1)).squeeze(-1)


def kept_slots(keep: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Compaction of the kept slots: ``keep`` (B, N) bool -> (index (B, N'), real (B, N') bool).

    ``index`` lists each row's kept slots first, in order (N' = the most any row keeps); ``real``
    marks the slots of ``index`` that are kept ones rather than padding.
    """
    n_keep = keep.sum(1)  # (B,)
    width = int(n_keep.max())
    index = torch.sort((~keep).to(torch.uint8), dim=1, stable=True).indices[:, :width]
    return index, torch.arange(width, device=keep.device) < n_keep[:, None]


class RigidReduction:
    """The reduced scene of one rollout and the way back to the full one.

    Args:
        obj_x: (B, N, 3) object particles at the start.
        material: (B, N) codes.
        obj_mask: (B, N) bool, True = real particle.
        k: particles kept per rigid body.

    Attributes:
        index: (B, N') long, the full-scene slot of each reduced slot.
        mask: (B, N') bool, real particles of the reduced scene.
        material: (B, N') codes of the reduced scene.
    """

    def __init__(self, obj_x: torch.Tensor, material: torch.Tensor, obj_mask: torch.Tensor, k: int) -> None:
        B, N, _ = obj_x.shape
        self.x0 = obj_x
        self.bodies = [(material == code) & obj_mask for code in RIGID_MATERIALS]  # (B, N) each
        rigid = torch.zeros_like(obj_mask)
        keep = torch.ones_like(obj_mask)
        self.kept = []
        for body in self.bodies:
            chosen = farthest_points(obj_x, body, k)
            self.kept.append(chosen)
            rigid |= body
            keep &= ~body | chosen
        self.index, slot = kept_slots(keep)  # (B, N') each
        self.mask = obj_mask.gather(1, self.index) & slot
        self.material = material.gather(1, self.index)
        self.rigid = rigid

    @staticmethod
    def needed(material: torch.Tensor, obj_mask: torch.Tensor, k: int) -> bool:
        """Whether any sample holds more than ``k`` particles of one rigid material."""
        return k > 0 and any(int(((material == code) & obj_mask).sum(1).max()) > k for code in RIGID_MATERIALS)

    def reduce(self, x: torch.Tensor) -> torch.Tensor:
        """(B, N, 3) full scene -> (B, N', 3) reduced."""
        return x.gather(1, self.index.unsqueeze(-1).expand(-1, -1, 3))

    def expand(self, traj: torch.Tensor) -> torch.Tensor:
        """(B, H, N', 3) reduced rollout -> (B, H, N, 3): other materials as predicted, each rigid body
        moved by the rigid fit of its kept particles from the start to each step's prediction."""
        B, H = traj.shape[:2]
        N = self.x0.shape[1]
        out = self.x0.unsqueeze(1).expand(B, H, N, 3).clone()
        out.scatter_(2, self.index[:, None, :, None].expand(B, H, -1, 3), traj)
        start = self.reduce(self.x0)  # (B, N', 3)
        flat = traj.reshape(B * H, -1, 3)
        for body, kept in zip(self.bodies, self.kept):
            if not bool(body.any()):
                continue
            w = kept.gather(1, self.index) & self.mask  # (B, N') the body's kept particles
            R, t = rigid_fit(start.repeat_interleave(H, 0), flat, w.repeat_interleave(H, 0))  # (B*H, 3, 3), (B*H, 3)
            R, t = R.view(B, H, 3, 3), t.view(B, H, 1, 3)
            moved = self.x0.unsqueeze(1) @ R.transpose(-1, -2) + t  # (B, H, N, 3)
            out = torch.where(body[:, None, :, None], moved, out)
        return out

"""Point-cloud distances shared by the world model (training, evaluation) and the planner (cost).

Definitions follow the benchmark code the paper compares against (GBND / AdaptiGraph), so numbers
are comparable with the paper's tables:

- Chamfer distance: mean nearest-neighbour Euclidean distance (not squared) from ``a`` to ``b``
  plus the same from ``b`` to ``a``.
- Hausdorff distance: the largest nearest-neighbour distance in each direction, the two
  directions summed (not their maximum).
- Soft Hausdorff (for training): the per-direction maximum is replaced by a log-mean-exp with a
  temperature ``T`` (metres) over the nearest-neighbour distances,
  ``T * log(mean_i exp(d_i / T))``. Chosen over a power mean and over log-sum-exp because it is
  bracketed by the exact quantities: ``max(d) - T log(n) <= soft <= max(d)``, and it falls to the
  mean (a Chamfer term) as ``T`` grows, so one parameter moves the loss between "average" and
  "worst case". Its gradient spreads over the particles with the largest errors (softmax
  weights) instead of only the single worst one, which is what the exact max gives and which
  trains poorly. The inner nearest-neighbour minimum stays exact (its sub-gradient already
  reaches every particle).
- MSE (evaluation with known correspondences): mean over particles of the squared Euclidean
  error ``||a_i - b_i||^2``.
- ``rigid_pose``: the planar rigid motion between two corresponding clouds (the box's pose as the
  closed loops judge it, and as the goal images of latent planning are made).
- Planar poses of clouds, as the planner's pose goals measure them: ``footprint_yaw`` (the long
  side of the smallest rectangle around the cloud, what a pose goal's yaw is), ``planar_yaw``
  (principal axis), ``planar_rotation`` (2-D Kabsch between corresponding clouds),
  ``footprint_sides``, ``pose_from_matrix``, ``wrap_angle``; and ``point_segment_distance``
  (the planner's penetration penalty and contact gate).

Padding masks are bool, True = valid. Every cloud must have at least one valid point; padded
coordinates must be finite (zeros are fine).

Implementation: squared distances by one batched matmul (``|a|^2 + |b|^2 - 2 a b^T``, on clouds
centred first to limit float32 cancellation) pick each point's neighbour without autograd; the
distance to that neighbour is then recomputed exactly from the coordinates, so values match a
brute-force reference to float precision and gradients are exact and finite, also for coincident
points (the norm is clamped away from zero).

Legend: B clouds in a batch, N points of ``a``, K points of ``b``, D coordinates (3).
"""

from __future__ import annotations

import dataclasses

import math

import numpy as np
import torch

__all__ = [
    "nearest_distances",
    "chamfer",
    "hausdorff",
    "soft_hausdorff",
    "chamfer_hausdorff",
    "mse",
    "masked_mean",
    "log_mean_exp",
    "rigid_pose",
    "wrap_angle",
    "planar_yaw",
    "footprint_yaw",
    "footprint_sides",
    "planar_rotation",
    "pose_from_matrix",
    "point_segment_distance",
]

_EPS_SQ = 1e-18  # squared-norm floor (1 nm): keeps sqrt's gradient finite at coincident points


def _valid_mask(mask: torch.Tensor | None, x: torch.Tensor, name: str) -> torch.Tensor | None:
    if mask is None:
        return None
    if not isinstance(mask, torch.Tensor) or mask.dtype != torch.bool:
        raise ValueError(f"{name} must be a bool tensor, got {getattr(mask, 'dtype', type(mask))}")
    if mask.shape != x.shape[:2]:
        raise ValueError(f"{name} shape {tuple(mask.shape)} does not match cloud {tuple(x.shape[:2])}")
    if not bool(mask.any(dim=1).all()):
        raise ValueError(f"{name}: every cloud needs at least one valid point")
    return mask.to(x.device)


def _check_pair(
    a: torch.Tensor, b: torch.Tensor, mask_a: torch.Tensor | None, mask_b: torch.Tensor | None
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None, torch.Tensor | None]:
    for name, x in (("a", a), ("b", b)):
        if not isinstance(x, torch.Tensor):
            raise ValueError(f"{name} must be a torch.Tensor, got {type(x).__name__}")
        if x.dim() != 3 or x.shape[1] == 0:
            raise ValueError(f"{name} must have shape (B, N, D) with N > 0, got {tuple(x.shape)}")
    if a.shape[2] != b.shape[2]:
        raise ValueError(f"coordinate width differs: a {a.shape[2]}, b {b.shape[2]}")
    if a.shape[0] != b.shape[0]:
        # A single target cloud (1, K, D) is compared with every cloud of the batch.
        if b.shape[0] == 1:
            b = b.expand(a.shape[0], -1, -1)
            if mask_b is not None and mask_b.shape[0] == 1:
                mask_b = mask_b.expand(a.shape[0], -1)
        elif a.shape[0] == 1:
            a = a.expand(b.shape[0], -1, -1)
            if mask_a is not None and mask_a.shape[0] == 1:
                mask_a = mask_a.expand(b.shape[0], -1)
        else:
            raise ValueError(f"batch sizes differ: a {a.shape[0]}, b {b.shape[0]}")
    return a, b, _valid_mask(mask_a, a, "mask_a"), _valid_mask(mask_b, b, "mask_b")


def _safe_norm(v: torch.Tensor) -> torch.Tensor:
    return v.pow(2).sum(-1).clamp_min(_EPS_SQ).sqrt()


@torch.no_grad()
def _nearest_indices(
    a: torch.Tensor, b: torch.Tensor, mask_a: torch.Tensor | None, mask_b: torch.Tensor | None
) -> tuple[torch.Tensor, torch.Tensor]:
    """Indices of each point's nearest neighbour in the other cloud: (B, N) into b, (B, K) into a."""
    # Centre both clouds on a common point so |x|^2 stays small next to the cross term.
    if mask_a is None:
        centre = a.mean(dim=1, keepdim=True)  # (B, 1, D)
    else:
        w = mask_a.unsqueeze(-1).to(a.dtype)
        centre = (a * w).sum(1, keepdim=True) / w.sum(1, keepdim=True)
    ac, bc = a - centre, b - centre
    a2 = ac.pow(2).sum(-1)  # (B, N)
    b2 = bc.pow(2).sum(-1)  # (B, K)
    d2 = torch.baddbmm(b2.unsqueeze(1), ac, bc.transpose(1, 2), alpha=-2.0)  # (B, N, K)
    d2.add_(a2.unsqueeze(2))
    if mask_b is not None:
        d2.masked_fill_(~mask_b.unsqueeze(1), math.inf)
    idx_ab = d2.min(dim=2).indices  # (B, N); min() is ~3x faster than argmin() on CPU
    if mask_a is not None:
        d2.masked_fill_(~mask_a.unsqueeze(2), math.inf)
    idx_ba = d2.min(dim=1).indices  # (B, K)
    return idx_ab, idx_ba


def nearest_distances(
    a: torch.Tensor,
    b: torch.Tensor,
    mask_a: torch.Tensor | None = None,
    mask_b: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None, torch.Tensor | None]:
    """Nearest-neighbour Euclidean distances in both directions.

    Args:
        a: (B, N, D) first clouds. A batch of 1 broadcasts against the other argument.
        b: (B, K, D) second clouds.
        mask_a: optional (B, N) bool, True = valid point.
        mask_b: optional (B, K) bool.

    Returns:
        ``(d_ab, d_ba, mask_a, mask_b)``: d_ab (B, N) distance of each point of a to b, d_ba (B, K)
        the reverse; distances of padded points are 0. The masks are returned broadcast.
    """
    a, b, mask_a, mask_b = _check_pair(a, b, mask_a, mask_b)
    idx_ab, idx_ba = _nearest_indices(a, b, mask_a, mask_b)
    d = a.shape[2]
    nn_b = b.gather(1, idx_ab.unsqueeze(-1).expand(-1, -1, d))  # (B, N, D)
    nn_a = a.gather(1, idx_ba.unsqueeze(-1).expand(-1, -1, d))  # (B, K, D)
    d_ab = _safe_norm(a - nn_b)  # (B, N)
    d_ba = _safe_norm(b - nn_a)  # (B, K)
    if mask_a is not None:
        d_ab = d_ab.masked_fill(~mask_a, 0.0)
    if mask_b is not None:
        d_ba = d_ba.masked_fill(~mask_b, 0.0)
    return d_ab, d_ba, mask_a, mask_b


def masked_mean(d: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
    """Mean of d (B, N) over dim 1, counting only valid entries (padded entries must be 0). (B,)"""
    if mask is None:
        return d.mean(dim=1)
    return d.sum(dim=1) / mask.sum(dim=1).to(d.dtype)


def log_mean_exp(d: torch.Tensor, mask: torch.Tensor | None, temperature: float) -> torch.Tensor:
    """Log-mean-exp of distances d (B, N) >= 0 over dim 1 at a temperature, padded entries excluded. (B,)"""
    # Shift by the max first: m + T*log(mean(exp((d - m)/T))) keeps float32 accurate for large T.
    if mask is None:
        m = d.amax(dim=1, keepdim=True)  # (B, 1)
        x = (d - m) / temperature
        count = torch.full(d.shape[:1], d.shape[1], dtype=d.dtype, device=d.device)
    else:
        m = d.amax(dim=1, keepdim=True)  # padded entries are 0 <= any distance
        x = ((d - m) / temperature).masked_fill(~mask, -math.inf)
        count = mask.sum(dim=1).to(d.dtype)
    return m.squeeze(1) + temperature * (torch.logsumexp(x, dim=1) - count.log())


def chamfer(a, b, mask_a=None, mask_b=None) -> torch.Tensor:
    """Chamfer distance: mean NN distance a->b plus mean NN distance b->a.

    Args:
        a: (B, N, D); b: (B, K, D); mask_a: (B, N) bool; mask_b: (B, K) bool.

    Returns:
        (B,) distances, in the units of the coordinates.
    """
    d_ab, d_ba, mask_a, mask_b = nearest_distances(a, b, mask_a, mask_b)
    return masked_mean(d_ab, mask_a) + masked_mean(d_ba, mask_b)


def hausdorff(a, b, mask_a=None, mask_b=None) -> torch.Tensor:
    """Hausdorff distance as the benchmark defines it: max NN distance a->b plus max b->a.

    Args:
        a: (B, N, D); b: (B, K, D); mask_a: (B, N) bool; mask_b: (B, K) bool.

    Returns:
        (B,) distances.
    """
    d_ab, d_ba, _, _ = nearest_distances(a, b, mask_a, mask_b)
    # Padded entries are 0 and distances are >= 0, so a plain max ignores them.
    return d_ab.amax(dim=1) + d_ba.amax(dim=1)


def soft_hausdorff(a, b, mask_a=None, mask_b=None, temperature: float = 0.01) -> torch.Tensor:
    """Differentiable Hausdorff approximation: log-mean-exp of NN distances, both directions summed.

    ``hausdorff - T*(log N + log K) <= soft_hausdorff <= hausdorff``; equal in the limit T -> 0.

    Args:
        a: (B, N, D); b: (B, K, D); mask_a: (B, N) bool; mask_b: (B, K) bool.
        temperature: T > 0, in the units of the coordinates (metres).

    Returns:
        (B,) soft distances.
    """
    if not (isinstance(temperature, (int, float)) and temperature > 0 and math.isfinite(temperature)):
        raise ValueError(f"temperature must be a finite number > 0, got {temperature!r}")
    d_ab, d_ba, mask_a, mask_b = nearest_distances(a, b, mask_a, mask_b)
    return log_mean_exp(d_ab, mask_a, temperature) + log_mean_exp(d_ba, mask_b, temperature)


def chamfer_hausdorff(a, b, mask_a=None, mask_b=None) -> tuple[torch.Tensor, torch.Tensor]:
    """Chamfer and Hausdorff distances from one nearest-neighbour pass (the planner's cost).

    Returns:
        ``(cd, hd)``, each (B,).
    """
    d_ab, d_ba, mask_a, mask_b = nearest_distances(a, b, mask_a, mask_b)
    cd = masked_mean(d_ab, mask_a) + masked_mean(d_ba, mask_b)
    hd = d_ab.amax(dim=1) + d_ba.amax(dim=1)
    return cd, hd


def mse(a: torch.Tensor, b: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
    """Mean squared Euclidean error with known correspondences (point i of a is point i of b).

    Args:
        a: (B, N, D) prediction; b: (B, N, D) target; mask: optional (B, N) bool.

    Returns:
        (B,) mean over valid points of ``||a_i - b_i||^2``.
    """
    if not isinstance(a, torch.Tensor) or not isinstance(b, torch.Tensor):
        raise ValueError("a and b must be torch tensors")
    if a.dim() != 3 or a.shape != b.shape:
        raise ValueError(f"a and b must have the same (B, N, D) shape, got {tuple(a.shape)} and {tuple(b.shape)}")
    mask = _valid_mask(mask, a, "mask")
    err = (a - b).pow(2).sum(-1)  # (B, N)
    if mask is not None:
        err = err.masked_fill(~mask, 0.0)
    return masked_mean(err, mask)


def rigid_pose(reference: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, float]:
    """The planar rigid motion (translation of the centroid, yaw) taking `reference` to `points`.

    Both are (N, 3) with the same particle order (ground truth keeps correspondence).
    Returns (centroid xy of `points`, yaw relative to `reference`).
    """
    a = reference[:, :2] - reference[:, :2].mean(0)
    b = points[:, :2] - points[:, :2].mean(0)
    h = a.T @ b
    yaw = math.atan2(h[0, 1] - h[1, 0], h[0, 0] + h[1, 1])
    return points[:, :2].mean(0), yaw


def wrap_angle(x: torch.Tensor, period: float) -> torch.Tensor:
    """Angle difference wrapped to [-period/2, period/2)."""
    return torch.remainder(x + period / 2, period) - period / 2


def planar_yaw(points: torch.Tensor) -> torch.Tensor:
    """Yaw of the principal axis of (..., N, 3) points in the xy plane, in (-pi/2, pi/2]. (...,)"""
    xy = points[..., :2] - points[..., :2].mean(dim=-2, keepdim=True)
    sxx = (xy[..., 0] ** 2).mean(-1)
    syy = (xy[..., 1] ** 2).mean(-1)
    sxy = (xy[..., 0] * xy[..., 1]).mean(-1)
    return 0.5 * torch.atan2(2 * sxy, sxx - syy)


def footprint_yaw(points: torch.Tensor) -> torch.Tensor:
    """Yaw of the long side of the smallest rectangle around (N, 3) points in the xy plane, in
    (-pi/2, pi/2]. ()

    The yaw a pose goal is measured by. Unlike the principal axis (``planar_yaw``) it depends only
    on the cloud's outline, not on how its points are spread inside it: a perceived box is the
    part of its surface the camera sees (the top, one or two sides), whose principal axis leans
    towards the visible sides by several degrees where the footprint does not.
    """
    w, h, angle = _min_area_rect(points)
    yaw = math.radians(angle if w >= h else angle + 90.0)
    yaw = (yaw + math.pi / 2) % math.pi - math.pi / 2
    return torch.tensor(yaw if yaw != -math.pi / 2 else math.pi / 2, dtype=points.dtype)


def footprint_sides(points: torch.Tensor) -> tuple[float, float]:
    """(long, short) sides in metres of the smallest rectangle around (N, 3) points in the xy plane."""
    w, h, _ = _min_area_rect(points)
    return max(w, h), min(w, h)


def _min_area_rect(points: torch.Tensor) -> tuple[float, float, float]:
    """(width, height, angle in degrees) of OpenCV's smallest rectangle around the points' xy."""
    import cv2

    xy = np.ascontiguousarray(points[..., :2].detach().cpu().numpy(), dtype=np.float32)
    (_, _), (w, h), angle = cv2.minAreaRect(xy)
    return float(w), float(h), float(angle)


def planar_rotation(ref: torch.Tensor, moved: torch.Tensor) -> torch.Tensor:
    """Yaw of the best 2-D rotation taking (N, 3) ``ref`` to (..., N, 3) ``moved`` (Kabsch). (...,)"""
    a = ref[..., :2] - ref[..., :2].mean(dim=-2, keepdim=True)  # (N, 2)
    b = moved[..., :2] - moved[..., :2].mean(dim=-2, keepdim=True)  # (..., N, 2)
    dot = (a * b).sum((-1, -2))
    cross = (a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]).sum(-1)
    return torch.atan2(cross, dot)


def pose_from_matrix(pose: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(4, 4) pose -> ((2,) xy position, () yaw about z)."""
    return pose[:2, 3], torch.atan2(pose[1, 0], pose[0, 0])


def point_segment_distance(p: torch.Tensor, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Distance of points (..., 1, N, 3) to segments a->b (..., M, 1, 3). Returns (..., M, N)."""
    ab = b - a
    t = ((p - a) * ab).sum(-1, keepdim=True) / (ab * ab).sum(-1, keepdim=True).clamp(min=1e-12)
    closest = a + t.clamp(0.0, 1.0) * ab
    return torch.linalg.norm(p - closest, dim=-1)


# -- planar poses (box_pushing's goals, numpy) --------------------------------------------------

@dataclasses.dataclass(frozen=True)
class PlanarPose:
    x: float
    y: float
    yaw: float  # radians

    def compose(self, dx: float, dy: float, dyaw: float) -> PlanarPose:
        return PlanarPose(self.x + dx, self.y + dy, wrap(self.yaw + dyaw))

    def matrix(self) -> np.ndarray:
        """(4, 4) homogeneous pose: rotation ``yaw`` about z, translation (x, y, 0)."""
        return pose_matrix(self.x, self.y, self.yaw)


def pose_matrix(x: float, y: float, yaw: float) -> np.ndarray:
    """(4, 4) homogeneous pose of a planar pose (a Goal's ``object_pose`` row)."""
    pose = np.eye(4)
    pose[:2, :2] = [[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]]
    pose[:2, 3] = x, y
    return pose


def wrap(angle: float) -> float:
    return (angle + math.pi) % (2 * math.pi) - math.pi

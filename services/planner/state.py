"""The planner's view of the world at one control step, and the tool path an action sequence implies.

Shape legend: B samples, H horizon, A action width (3 per arm), N object particles,
M end-effector points.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from services.common.messages import ParticleSnapshot


@dataclass(frozen=True)
class PlanState:
    """Object particles and tool points at one instant, as tensors.

    Attributes:
        points: (N, 3) object particles, base frame.
        material: (N,) uint8 material codes.
        object_id: (N,) object id per particle.
        ee_points: (M, 3) end-effector points.
        ee_arm: (M,) arm index per end-effector point.
        seq: the snapshot's sequence number (-1 when not from a snapshot).
        snapshot: the snapshot itself, when the state came from one (to forward over Zenoh).
    """

    points: torch.Tensor
    material: torch.Tensor
    object_id: torch.Tensor
    ee_points: torch.Tensor
    ee_arm: torch.Tensor
    seq: int = -1
    snapshot: ParticleSnapshot | None = None

    @classmethod
    def from_snapshot(cls, snap: ParticleSnapshot, device: str = "cpu") -> PlanState:
        """Wrap a decoded ParticleSnapshot (arrays are copied once, to ``device``)."""
        return cls(
            points=torch.tensor(np.asarray(snap.points), dtype=torch.float32, device=device),
            material=torch.tensor(np.asarray(snap.material), dtype=torch.uint8, device=device),
            object_id=torch.tensor(np.asarray(snap.object_id).astype(np.int64), device=device),
            ee_points=torch.tensor(np.asarray(snap.ee_points), dtype=torch.float32, device=device),
            ee_arm=torch.tensor(snap.ee_arm_or_zero.astype(np.int64), device=device),
            seq=int(snap.seq),
            snapshot=snap,
        )


def tool_path(ee_points: torch.Tensor, ee_arm: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
    """Positions of the tool points after each step of each action sequence.

    Tool point j moves by ``actions[:, h, 3*arm[j]:3*arm[j]+3]`` at step h (translation only,
    the dataset contract).

    Args:
        ee_points: (M, 3) tool points now.
        ee_arm: (M,) int arm index per point.
        actions: (B, H, A) with A = 3 * n_arms.

    Returns:
        (B, H, M, 3) tool points after steps 1..H.
    """
    b, h, a = actions.shape
    per_arm = actions.reshape(b, h, a // 3, 3).cumsum(dim=1)  # (B, H, arms, 3)
    return ee_points + per_arm[:, :, ee_arm.long()]  # (B, H, M, 3)

"""The pieces every world-model architecture shares: what goes in, how a rollout unrolls.

An architecture (``model.py``: ParticleFormer, ``gbnd.py``: GBND) owns only its one-step
network ``step``; the rest is here, written once:

- ``check_io``: the checks of the two config fields every architecture has (``materials``,
  ``action_dim``);
- ``Normalizer``: the position, motion and displacement scales saved with a model;
- ``MaterialOneHot``: an object particle's material code -> its one-hot row;
- ``tool_motion`` and ``unroll``: the autoregressive rollout, the model fed its own predictions
  and the tool points moved by their commanded motion;
- ``StepModel``: the base class whose ``rollout`` ties them together (in cache-sized chunks of the
  batch when no gradient is needed; and, for a config with
  ``rigid_points``, steps a subsample of each rigid body: ``services.worldmodel.rigid``).

Legend: B samples, H horizon, N object particles, M end-effector (tool) points, C materials,
A action width (3 per arm).
"""

from __future__ import annotations

import torch
from torch import nn

from services.worldmodel.rigid import RigidReduction


def check_io(materials: tuple[int, ...], action_dim: int) -> tuple[int, ...]:
    """``materials`` as ints after checking both fields; ValueError otherwise.

    Args:
        materials: material codes a model's one-hot covers (distinct, in 1..255).
        action_dim: A, a positive multiple of 3 (3 per arm).
    """
    materials = tuple(int(m) for m in materials)
    if not materials or any(not 1 <= m <= 255 for m in materials):
        raise ValueError(f"materials must be non-empty codes in 1..255, got {materials}")
    if len(set(materials)) != len(materials):
        raise ValueError(f"materials must be distinct, got {materials}")
    if action_dim < 3 or action_dim % 3:
        raise ValueError(f"action_dim must be a positive multiple of 3, got {action_dim}")
    return materials


class Normalizer(nn.Module):
    """Input/output scaling saved with the model.

    Buffers: ``pos_center`` (3,), ``pos_scale`` (), ``motion_scale`` (), ``delta_scale`` () in metres.
    """

    def __init__(self) -> None:
        super().__init__()
        self.register_buffer("pos_center", torch.zeros(3))
        self.register_buffer("pos_scale", torch.ones(()))
        self.register_buffer("motion_scale", torch.ones(()))
        self.register_buffer("delta_scale", torch.ones(()))

    def set(self, pos_center, pos_scale, motion_scale, delta_scale) -> None:
        """Set all four statistics (scales must be > 0)."""
        for name, v in (("pos_scale", pos_scale), ("motion_scale", motion_scale), ("delta_scale", delta_scale)):
            if not float(v) > 0:
                raise ValueError(f"{name} must be > 0, got {float(v)}")
        with torch.no_grad():
            self.pos_center.copy_(torch.as_tensor(pos_center, dtype=torch.float32))
            self.pos_scale.fill_(float(pos_scale))
            self.motion_scale.fill_(float(motion_scale))
            self.delta_scale.fill_(float(delta_scale))

    def as_dict(self) -> dict:
        return {"pos_center": [float(v) for v in self.pos_center], "pos_scale": float(self.pos_scale),
                "motion_scale": float(self.motion_scale), "delta_scale": float(self.delta_scale)}


class MaterialOneHot(nn.Module):
    """Material code -> one-hot row over a model's materials (shared by every architecture).

    Only object particles are looked up: a code outside the model's materials is an error, the end
    effector's code 0 too (its tokens get the zero row, the paper's m = 0, from the architecture
    itself). The lookup tables are non-persistent buffers, rebuilt from the config, so checkpoints
    hold none of this.
    """

    def __init__(self, materials: tuple[int, ...]):
        super().__init__()
        self.materials = tuple(materials)
        lut = torch.zeros(256, len(self.materials))
        for i, m in enumerate(self.materials):
            lut[m, i] = 1.0
        self.register_buffer("lut", lut, persistent=False)
        known = torch.zeros(256, dtype=torch.bool)
        known[list(self.materials)] = True
        self.register_buffer("known", known, persistent=False)

    def forward(self, material: torch.Tensor) -> torch.Tensor:
        """(..., N) integer codes -> (..., N, C) float one-hot."""
        material = material.long()
        if not bool(self.known[material].all()):
            bad = sorted(set(material.flatten().tolist()) - set(self.materials))
            raise ValueError(f"material codes {bad} unknown to this model (knows {list(self.materials)})")
        return self.lut[material]


def tool_motion(actions: torch.Tensor, tool_arm: torch.Tensor) -> torch.Tensor:
    """Per tool point and step, its arm's displacement: columns 3a..3a+3 of the action.

    Args:
        actions: (B, H, A) end-effector displacements, A = 3 per arm.
        tool_arm: (M,) or (B, M) arm index of each tool point.
    Returns:
        (B, H, M, 3)
    """
    B, H, A = actions.shape
    arm = tool_arm.long()
    if arm.dim() == 1:
        arm = arm.expand(B, -1)  # (B, M)
    cols = (3 * arm.unsqueeze(-1) + torch.arange(3, device=arm.device)).unsqueeze(1).expand(B, H, -1, 3)
    return actions.unsqueeze(2).expand(B, H, arm.shape[1], A).gather(3, cols)


def unroll(step, obj_x, onehot, tool_x, tool_u, obj_mask=None, tool_mask=None) -> torch.Tensor:
    """Autoregressive rollout shared by every architecture: the model is fed its own predictions
    and the tool points move by their commanded motion (inputs, not predictions).

    Args:
        step: `(x (B,N,3), onehot, tool_x (B,M,3), tool_u (B,M,3), obj_mask, tool_mask) -> (B,N,3)`.
        tool_u: (B, H, M, 3) from `tool_motion`.
    Returns:
        (B, H, N, 3) object particles after each step.
    """
    out = []
    x, tx = obj_x, tool_x
    for t in range(tool_u.shape[1]):
        x = step(x, onehot, tx, tool_u[:, t], obj_mask, tool_mask)
        tx = tx + tool_u[:, t]
        out.append(x)
    return torch.stack(out, dim=1)


class StepModel(nn.Module):
    """Base of every architecture: it keeps the config ``cfg`` (with ``materials`` and ``action_dim``),
    the ``Normalizer`` ``norm`` saved with the model and the ``MaterialOneHot`` ``onehot`` of its
    materials; a subclass builds its layers after ``super().__init__(cfg)`` and defines
    ``step(x, onehot, tool_x, tool_u, obj_mask, tool_mask) -> x'``."""

    # A rollout that autograd does not record runs on the CPU in chunks of about this many tokens
    # (samples x (N + M)): past a few thousand tokens a layer's activations no longer fit the caches
    # and every op, matmuls and elementwise alike, slows (bench/worldmodel.py measures it against
    # one chunk). Samples are independent, so the result is the same. 0 = the whole batch at once.
    inference_chunk_tokens: int = 4096

    def __init__(self, cfg) -> None:
        super().__init__()
        self.cfg = cfg
        self.norm = Normalizer()
        self.onehot = MaterialOneHot(cfg.materials)

    def material_onehot(self, material: torch.Tensor) -> torch.Tensor:
        """(..., N) integer codes -> (..., N, C) float one-hot. Raises ValueError on unknown codes."""
        return self.onehot(material)

    def rollout(
        self,
        obj_x: torch.Tensor,
        material: torch.Tensor,
        tool_x: torch.Tensor,
        tool_arm: torch.Tensor,
        actions: torch.Tensor,
        obj_mask: torch.Tensor | None = None,
        tool_mask: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Autoregressive H-step rollout, fed its own predictions (differentiable).

        Args:
            obj_x: (B, N, 3) object particles at the start.
            material: (N,) or (B, N) material codes.
            tool_x: (B, M, 3) tool points at the start.
            tool_arm: (M,) or (B, M) arm index of each tool point.
            actions: (B, H, A) commanded displacement per arm and step.
            obj_mask, tool_mask: optional padding masks (B, N) / (B, M).

        Returns:
            (B, H, N, 3) object particles after each step (every input particle, also where the
            network stepped a subsample of a rigid body). Without autograd on the CPU the batch is
            stepped in chunks of ``chunk_samples`` samples; the result is the same.
        """
        A = actions.shape[2]
        if A != self.cfg.action_dim:
            raise ValueError(f"actions have width {A}, model expects action_dim={self.cfg.action_dim}")
        B = obj_x.shape[0]
        per = self.chunk_samples(obj_x, tool_x)
        if per >= B:
            return self._rollout(obj_x, material, tool_x, tool_arm, actions, obj_mask, tool_mask)

        def rows(t: torch.Tensor | None, i: int) -> torch.Tensor | None:
            """Chunk i of a per-sample tensor; (N,) or (M,) codes are shared by every sample."""
            return t if t is None or t.dim() == 1 else t[i:i + per]

        return torch.cat([self._rollout(obj_x[i:i + per], rows(material, i), tool_x[i:i + per], rows(tool_arm, i),
                                        actions[i:i + per], rows(obj_mask, i), rows(tool_mask, i))
                          for i in range(0, B, per)], dim=0)

    def chunk_samples(self, obj_x: torch.Tensor, tool_x: torch.Tensor) -> int:
        """Samples per chunk of a rollout of ``obj_x`` (B, N, 3) with ``tool_x`` (B, M, 3): the fewest chunks of
        at most ``inference_chunk_tokens`` tokens, split evenly (a small last chunk costs nearly a full one's
        per-op overhead); B (one chunk) while autograd records, on other devices than the CPU, or with
        ``inference_chunk_tokens`` 0."""
        B, N, _ = obj_x.shape
        if not self.inference_chunk_tokens or torch.is_grad_enabled() or obj_x.device.type != "cpu":
            return B
        most = max(1, self.inference_chunk_tokens // (N + tool_x.shape[1]))
        chunks = -(-B // most)
        return -(-B // chunks)  # as many chunks, of equal size: 64 samples of at most 61 go as 32 + 32, not 61 + 3

    def _rollout(self, obj_x, material, tool_x, tool_arm, actions, obj_mask, tool_mask) -> torch.Tensor:
        """``rollout`` of one chunk."""
        u = tool_motion(actions, tool_arm)  # (B, H, M, 3)
        k = getattr(self.cfg, "rigid_points", 0)
        if k:
            B, N, _ = obj_x.shape
            mat = material.expand(B, N) if material.dim() == 1 else material
            mask = obj_mask if obj_mask is not None else torch.ones(B, N, dtype=torch.bool, device=obj_x.device)
            if RigidReduction.needed(mat, mask, k):
                red = RigidReduction(obj_x, mat, mask, k)
                traj = unroll(self.step, red.reduce(obj_x), self.material_onehot(red.material), tool_x, u,
                              red.mask, tool_mask)  # (B, H, N', 3)
                return red.expand(traj)
        onehot = self.material_onehot(material)  # (N, C) or (B, N, C)
        return unroll(self.step, obj_x, onehot, tool_x, u, obj_mask, tool_mask)

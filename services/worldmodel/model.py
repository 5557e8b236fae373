"""ParticleFormer: a Transformer over object and end-effector particles (paper section 3.2).

One step of the world model (Eq. 1), read top to bottom:

- ``f_proj`` (Eq. 2): per particle ``z = f_proj([x, m, u])`` with normalised position ``x``, the
  material one-hot ``m`` (all zeros for end-effector particles) and the normalised motion ``u``
  (zero for object particles, the commanded displacement of its arm for tool particles).
- ``f_dyn`` (Eq. 3): ``n_layers`` (L=3) pre-norm Transformer encoder blocks of multi-head
  self-attention over all N+M particles. No positional encoding: ``z`` already carries position
  and motion, and the model is a set function (invariant to permuting particles).
- ``f_pred`` (Eq. 4-5): a shared MLP maps each object token to a displacement, ``x' = x + dx``.
  Tool particles are inputs, not predictions: they move by their arm's commanded motion.

Normalisation is explicit (``Normalizer``): positions are centred and scaled by one isotropic
scale, motions and predicted displacements by their own scales; all four are buffers, so they
travel in the state dict and the checkpoint.

Legend: B samples, H horizon, N object particles, M end-effector (tool) points, S = N + M tokens,
C materials known to the model, A action width (3 per arm), D model width, h heads.
"""

from __future__ import annotations

import dataclasses
import functools
import logging

import torch
import torch.nn.functional as F
from torch import nn

from services.common.checks import at_least
from services.worldmodel.layers import StepModel, check_io
from services.worldmodel.registry import register_arch
from services.worldmodel.rigid import check_rigid_points

log = logging.getLogger(__name__)

KIND = "particleformer"
# ReLU in place: it overwrites the Linear output it follows (autograd keeps what ReLU's backward needs),
# which saves an allocation and a pass over the widest activation of each block; GELU has no in-place form
_ACTIVATIONS = {"gelu": nn.GELU, "relu": functools.partial(nn.ReLU, inplace=True)}


@dataclasses.dataclass
class ParticleFormerConfig:
    """Every hyperparameter of the ParticleFormer network.

    Attributes:
        materials: material codes the one-hot covers (0 end_effector is implicit: all zeros).
        action_dim: A, 3 per arm.
        d_model: token width D.
        n_heads: attention heads; must divide d_model.
        n_layers: encoder blocks L (the paper uses 3).
        ffn_ratio: hidden width of each block's MLP as a multiple of d_model.
        dropout: dropout in attention and MLPs (0 for deterministic rollouts).
        activation: ``gelu`` or ``relu`` in every MLP. ReLU (``nn.TransformerEncoderLayer``'s
            default) is ~10% faster per rollout on CPU, where the erf of GELU is not free.
        rigid_points: particles of each rigid body the network steps (0 = all of them): training
            keeps that many per rigid object, rollouts move the whole body by the rigid fit of
            those (``services.worldmodel.rigid``).
    """

    materials: tuple[int, ...] = (1,)
    action_dim: int = 3
    d_model: int = 64
    n_heads: int = 4
    n_layers: int = 3
    ffn_ratio: int = 4
    dropout: float = 0.0
    activation: str = "gelu"
    rigid_points: int = 0

    def __post_init__(self) -> None:
        self.materials = check_io(self.materials, self.action_dim)
        self.rigid_points = check_rigid_points(self.rigid_points)
        at_least(self, 1, "d_model", "n_heads", "n_layers", "ffn_ratio")
        if self.d_model % self.n_heads:
            raise ValueError(f"d_model ({self.d_model}) must be divisible by n_heads ({self.n_heads})")
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"dropout must be in [0, 1), got {self.dropout}")
        if self.activation not in _ACTIVATIONS:
            raise ValueError(f"activation must be one of {sorted(_ACTIVATIONS)}, got {self.activation!r}")

    @property
    def n_arms(self) -> int:
        return self.action_dim // 3

    @property
    def in_features(self) -> int:
        return 3 + len(self.materials) + 3


class SelfAttention(nn.Module):
    """Multi-head self-attention on PyTorch's fused kernel, with optional explicit weights."""

    def __init__(self, cfg: ParticleFormerConfig) -> None:
        super().__init__()
        self.n_heads = cfg.n_heads
        self.qkv = nn.Linear(cfg.d_model, 3 * cfg.d_model)
        self.out = nn.Linear(cfg.d_model, cfg.d_model)
        self.dropout = cfg.dropout

    def forward(self, z: torch.Tensor, key_mask: torch.Tensor | None, need_weights: bool = False):
        """Args: z (B, S, D); key_mask (B, S) bool, True = real token. Returns (B, S, D), weights|None."""
        B, S, D = z.shape
        q, k, v = self.qkv(z).view(B, S, 3, self.n_heads, D // self.n_heads).permute(2, 0, 3, 1, 4)  # (B, h, S, D/h)
        bias = None if key_mask is None else key_mask[:, None, None, :]  # (B, 1, 1, S) broadcast over queries
        weights = None
        if need_weights:
            # Analysis path: the same attention written out, so the weights can be returned.
            scores = (q @ k.transpose(-2, -1)) * (q.shape[-1] ** -0.5)  # (B, h, S, S)
            if bias is not None:
                scores = scores.masked_fill(~bias, float("-inf"))
            weights = scores.softmax(dim=-1)
            y = weights @ v
        else:
            y = F.scaled_dot_product_attention(q, k, v, attn_mask=bias,
                                               dropout_p=self.dropout if self.training else 0.0)
        y = y.transpose(1, 2).reshape(B, S, D)  # (B, S, D)
        return self.out(y), weights


class EncoderBlock(nn.Module):
    """Pre-norm Transformer encoder block: z + attn(LN z), then z + MLP(LN z)."""

    def __init__(self, cfg: ParticleFormerConfig) -> None:
        super().__init__()
        self.ln1 = nn.LayerNorm(cfg.d_model)
        self.attn = SelfAttention(cfg)
        self.ln2 = nn.LayerNorm(cfg.d_model)
        self.mlp = nn.Sequential(
            nn.Linear(cfg.d_model, cfg.ffn_ratio * cfg.d_model), _ACTIVATIONS[cfg.activation](),
            nn.Linear(cfg.ffn_ratio * cfg.d_model, cfg.d_model), nn.Dropout(cfg.dropout))

    def forward(self, z, key_mask, need_weights=False):
        a, w = self.attn(self.ln1(z), key_mask, need_weights)
        z = z + a
        z = z + self.mlp(self.ln2(z))
        return z, w


class ParticleFormer(StepModel):
    """The network ``x_{t+1} = f(x_t, u_t, M)`` (paper Eq. 1-5), batched with padding masks."""

    kind = KIND

    def __init__(self, cfg: ParticleFormerConfig) -> None:
        super().__init__(cfg)
        D = cfg.d_model
        act = _ACTIVATIONS[cfg.activation]
        self.f_proj = nn.Sequential(nn.Linear(cfg.in_features, D), act(), nn.Linear(D, D))  # Eq. 2
        self.f_dyn = nn.ModuleList(EncoderBlock(cfg) for _ in range(cfg.n_layers))  # Eq. 3
        self.ln_f = nn.LayerNorm(D)
        self.f_pred = nn.Sequential(nn.Linear(D, D), act(), nn.Linear(D, 3))  # Eq. 4
        # PyTorch's default (fan-in) init everywhere: at these widths it trains several times
        # faster than GPT-style N(0, 0.02). The last layer starts at zero, i.e. the identity
        # dynamics (dx = 0): training moves away from "nothing moves".
        nn.init.zeros_(self.f_pred[-1].weight)
        nn.init.zeros_(self.f_pred[-1].bias)

    def step(
        self,
        obj_x: torch.Tensor,
        obj_onehot: torch.Tensor,
        tool_x: torch.Tensor,
        tool_u: torch.Tensor,
        obj_mask: torch.Tensor | None = None,
        tool_mask: torch.Tensor | None = None,
        need_weights: bool = False,
    ):
        """One world-model step.

        Args:
            obj_x: (B, N, 3) object particles, metres.
            obj_onehot: (B, N, C) or (N, C) material one-hot (``material_onehot``).
            tool_x: (B, M, 3) tool points before the step.
            tool_u: (B, M, 3) commanded displacement of each tool point for this step.
            obj_mask, tool_mask: optional (B, N) / (B, M) bool, True = real particle.
            need_weights: also return each layer's attention weights (slower path).

        Returns:
            (B, N, 3) object particles after the step; with ``need_weights`` also a list of L
            tensors (B, h, S, S), tokens ordered objects then tool points.
        """
        B, N, _ = obj_x.shape
        nm = self.norm
        if obj_onehot.dim() == 2:
            obj_onehot = obj_onehot.expand(B, -1, -1)
        C = obj_onehot.shape[-1]
        obj_in = torch.cat([(obj_x - nm.pos_center) / nm.pos_scale, obj_onehot,
                            obj_x.new_zeros(B, N, 3)], dim=-1)  # (B, N, 3+C+3); u = 0 for objects
        tool_in = torch.cat([(tool_x - nm.pos_center) / nm.pos_scale, tool_x.new_zeros(B, tool_x.shape[1], C),
                             tool_u / nm.motion_scale], dim=-1)  # (B, M, 3+C+3); m = 0 for the tool
        z = self.f_proj(torch.cat([obj_in, tool_in], dim=1))  # (B, S, D)
        key_mask = None
        if obj_mask is not None or tool_mask is not None:
            om = obj_mask if obj_mask is not None else obj_x.new_ones(B, N, dtype=torch.bool)
            tm = tool_mask if tool_mask is not None else tool_x.new_ones(B, tool_x.shape[1], dtype=torch.bool)
            key_mask = torch.cat([om, tm], dim=1)  # (B, S)
        weights = []
        for block in self.f_dyn:
            z, w = block(z, key_mask, need_weights)
            weights.append(w)
        dx = self.f_pred(self.ln_f(z[:, :N])) * nm.delta_scale  # (B, N, 3), Eq. 4
        x_next = obj_x + dx  # Eq. 5
        return (x_next, weights) if need_weights else x_next


register_arch(KIND, ParticleFormerConfig, ParticleFormer)

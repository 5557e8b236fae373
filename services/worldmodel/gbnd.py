"""GBND: the graph-based neural dynamics baseline (Zhang et al. 2024; AdaptiGraph, Zhang et al. 2024).

A particle graph is rebuilt from the current positions at every step and a PropNet-style
message-passing network predicts each object particle's displacement, read top to bottom:

- ``build_graph``: object and tool particles form one set of S = N + M nodes. Node j sends to
  receiver i when j is among i's ``top_k`` nearest allowed nodes (itself included, at distance 0,
  as in the published code) AND their distance is below ``max_dist``. Padded nodes and
  tool-to-tool pairs are never connected; tool-to-object edges follow the same rule. With
  ``tool_edges="all"`` every object instead receives from every tool point (the published
  ``connect_tools_all`` switch; the paper's "end-effector connected to all cloth particles").
  The graph is E candidate edges per receiver with a validity mask, E the largest number of real
  k-NN edges any receiver of the batch has (at most ``top_k``), so memory grows with ``top_k`` and
  ``max_dist`` (the scaling the paper's appendix measures).
- ``particle_encoder``: MLP of the node inputs ``[x, m, u]``: normalised position, material one-hot
  (zeros for tool points) and normalised motion (zero for objects) -- the inputs ParticleFormer
  gets (paper Eq. 2).
- ``relation_encoder``: MLP of ``[inputs_receiver, inputs_sender, (x_r - x_s) / pos_scale]``.
- ``n_prop`` propagation steps: relation effect ``e_ij = relu(W [rel_ij, h_i, h_j])``, summed over
  each receiver's valid incoming edges, then the residual particle update
  ``h_i = relu(W [enc_i, sum_j e_ij] + h_i)``.
- ``predictor``: MLP of the object nodes' final effects -> displacement, ``x' = x + dx``.

The linear layers over concatenations are written as sums of per-part linear maps (the same
function), so the receiver part is computed once per node instead of once per edge.

Legend: B samples, H horizon, N object particles, M end-effector (tool) points, S = N + M nodes,
E candidate edges per receiver (<= min(top_k, S), plus M with ``tool_edges="all"``), C materials,
A action width, F node input width, D effect width.
"""

from __future__ import annotations

import dataclasses
import logging
import math

import torch
from torch import nn

from services.common.checks import at_least
from services.worldmodel.layers import StepModel, check_io
from services.worldmodel.registry import register_arch

log = logging.getLogger(__name__)

KIND = "gbnd"
TOOL_EDGES = ("knn", "all")


@dataclasses.dataclass
class GBNDConfig:
    """Every hyperparameter of the GBND network.

    Attributes:
        materials: material codes the one-hot covers (0 end_effector is implicit: all zeros).
        action_dim: A, 3 per arm.
        top_k: most incoming edges per receiver (the paper's ``TopK``).
        max_dist: edge radius in metres (the paper's ``MaxDist``).
        tool_edges: ``knn`` (tool points are ordinary candidates) or ``all`` (every object receives
            from every tool point).
        d_effect: effect width D (published ``nf_effect``).
        d_hidden: hidden width of the particle and relation encoders (``nf_particle``, ``nf_relation``).
        n_prop: propagation steps (published ``pstep``).
    """

    materials: tuple[int, ...] = (1,)
    action_dim: int = 3
    top_k: int = 10
    max_dist: float = 0.05
    tool_edges: str = "knn"
    d_effect: int = 64
    d_hidden: int = 64
    n_prop: int = 3

    def __post_init__(self) -> None:
        self.materials = check_io(self.materials, self.action_dim)
        at_least(self, 1, "top_k", "d_effect", "d_hidden", "n_prop")
        if not (self.max_dist > 0 and math.isfinite(self.max_dist)):
            raise ValueError(f"max_dist must be a finite distance > 0 (metres), got {self.max_dist}")
        if self.tool_edges not in TOOL_EDGES:
            raise ValueError(f"tool_edges must be one of {TOOL_EDGES}, got {self.tool_edges!r}")

    @property
    def in_features(self) -> int:
        return 3 + len(self.materials) + 3


@dataclasses.dataclass
class Graph:
    """Incoming edges of every node: receiver i gets from ``senders[b, i, e]`` where ``mask[b, i, e]``.

    Attributes:
        senders: (B, S, E) long sender node index (arbitrary where masked).
        mask: (B, S, E) bool, True = real edge.
    """

    senders: torch.Tensor
    mask: torch.Tensor

    @property
    def n_edges(self) -> torch.Tensor:
        """(B,) number of real edges."""
        return self.mask.sum(dim=(1, 2))


@torch.no_grad()
def build_graph(obj_x: torch.Tensor, tool_x: torch.Tensor, obj_mask: torch.Tensor | None,
                tool_mask: torch.Tensor | None, top_k: int, max_dist: float, tool_edges: str = "knn") -> Graph:
    """The interaction graph of one step (see the module doc for the rule).

    Args:
        obj_x: (B, N, 3) object particles.
        tool_x: (B, M, 3) tool points.
        obj_mask, tool_mask: (B, N) / (B, M) bool, True = real; None = all real.
        top_k: most incoming edges per receiver.
        max_dist: edge radius (same units as the positions).
        tool_edges: ``knn`` or ``all``.

    Returns:
        Graph over S = N + M nodes, objects first.
    """
    B, N, _ = obj_x.shape
    M = tool_x.shape[1]
    S = N + M
    dev = obj_x.device
    om = obj_mask if obj_mask is not None else torch.ones(B, N, dtype=torch.bool, device=dev)
    tm = tool_mask if tool_mask is not None else torch.ones(B, M, dtype=torch.bool, device=dev)
    x = torch.cat([obj_x, tool_x], dim=1)  # (B, S, 3)
    valid = torch.cat([om, tm], dim=1)  # (B, S)
    is_tool = torch.zeros(S, dtype=torch.bool, device=dev)
    is_tool[N:] = True
    d2 = (x.unsqueeze(2) - x.unsqueeze(1)).pow(2).sum(-1)  # (B, S, S) receiver i, sender j
    allowed = valid.unsqueeze(2) & valid.unsqueeze(1) & ~(is_tool[:, None] & is_tool[None, :])  # (B, S, S)
    if tool_edges == "all":
        # Tool senders are wired separately below; tool receivers get nothing (published switch).
        allowed = allowed & ~is_tool[None, None, :] & ~is_tool[None, :, None]
    d2 = d2.masked_fill(~allowed, math.inf)
    k = min(top_k, S)
    near_d2, senders = torch.topk(d2, k, dim=-1, largest=False)  # (B, S, k), nearest first
    mask = near_d2 < max_dist * max_dist  # inf (disallowed) fails too
    # Neighbours come nearest first, so each row's real edges are a prefix: drop the columns no
    # receiver uses (memory then follows the real edge count, as with the published edge lists).
    used = max(1, int(mask.sum(-1).max()))
    senders, mask = senders[..., :used], mask[..., :used]
    if tool_edges == "all" and M:
        tool_idx = torch.arange(N, S, device=dev).expand(B, S, M)
        tool_ok = om.unsqueeze(2) & tm.unsqueeze(1)  # (B, N, M) object receivers only
        tool_ok = torch.cat([tool_ok, torch.zeros(B, M, M, dtype=torch.bool, device=dev)], dim=1)  # (B, S, M)
        senders = torch.cat([senders, tool_idx], dim=2)
        mask = torch.cat([mask, tool_ok], dim=2)
    return Graph(senders=senders, mask=mask)


def _mlp(d_in: int, d_hidden: int, d_out: int, relu_out: bool) -> nn.Sequential:
    layers: list[nn.Module] = [nn.Linear(d_in, d_hidden), nn.ReLU(), nn.Linear(d_hidden, d_hidden), nn.ReLU(),
                               nn.Linear(d_hidden, d_out)]
    if relu_out:
        layers.append(nn.ReLU())
    return nn.Sequential(*layers)


def _gather_nodes(h: torch.Tensor, senders: torch.Tensor) -> torch.Tensor:
    """h (B, S, D) at sender indices (B, S, E) -> (B, S, E, D)."""
    B, S, E = senders.shape
    D = h.shape[-1]
    return h.gather(1, senders.reshape(B, S * E, 1).expand(-1, -1, D)).view(B, S, E, D)


class GBND(StepModel):
    """The network ``x_{t+1} = f(x_t, u_t, M)`` on a distance/top-k graph, batched with padding masks."""

    kind = KIND

    def __init__(self, cfg: GBNDConfig) -> None:
        super().__init__(cfg)
        F_in, D = cfg.in_features, cfg.d_effect
        self.particle_encoder = _mlp(F_in, cfg.d_hidden, D, relu_out=True)
        self.relation_encoder = _mlp(2 * F_in + 3, cfg.d_hidden, D, relu_out=True)
        # relation propagator relu(W [rel, h_r, h_s] + b), its three parts as separate maps
        self.rel_prop_rel = nn.Linear(D, D)
        self.rel_prop_recv = nn.Linear(D, D, bias=False)
        self.rel_prop_send = nn.Linear(D, D, bias=False)
        # particle propagator relu(W [enc, agg] + b + h) (residual)
        self.part_prop_enc = nn.Linear(D, D)
        self.part_prop_agg = nn.Linear(D, D, bias=False)
        self.predictor = _mlp(D, D, 3, relu_out=False)
        # Start as the identity dynamics (dx = 0), as ParticleFormer does: same training treatment.
        nn.init.zeros_(self.predictor[-1].weight)
        nn.init.zeros_(self.predictor[-1].bias)

    def graph(self, obj_x, tool_x, obj_mask=None, tool_mask=None) -> Graph:
        """This model's interaction graph of a state (see ``build_graph``)."""
        c = self.cfg
        return build_graph(obj_x, tool_x, obj_mask, tool_mask, c.top_k, c.max_dist, c.tool_edges)

    def step(self, obj_x: torch.Tensor, obj_onehot: torch.Tensor, tool_x: torch.Tensor, tool_u: torch.Tensor,
             obj_mask: torch.Tensor | None = None, tool_mask: torch.Tensor | None = None) -> torch.Tensor:
        """One world-model step on a graph built from the current positions.

        Args:
            obj_x: (B, N, 3) object particles, metres.
            obj_onehot: (B, N, C) or (N, C) material one-hot.
            tool_x: (B, M, 3) tool points before the step.
            tool_u: (B, M, 3) commanded displacement of each tool point for this step.
            obj_mask, tool_mask: optional (B, N) / (B, M) bool, True = real particle.

        Returns:
            (B, N, 3) object particles after the step.
        """
        B, N, _ = obj_x.shape
        M = tool_x.shape[1]
        nm = self.norm
        if obj_onehot.dim() == 2:
            obj_onehot = obj_onehot.expand(B, -1, -1)
        C = obj_onehot.shape[-1]
        g = self.graph(obj_x, tool_x, obj_mask, tool_mask)
        x = torch.cat([obj_x, tool_x], dim=1)  # (B, S, 3)
        p_in = torch.cat([
            (x - nm.pos_center) / nm.pos_scale,
            torch.cat([obj_onehot, obj_x.new_zeros(B, M, C)], dim=1),
            torch.cat([obj_x.new_zeros(B, N, 3), tool_u / nm.motion_scale], dim=1)], dim=-1)  # (B, S, F)
        p_s = _gather_nodes(p_in, g.senders)  # (B, S, E, F)
        p_r = p_in.unsqueeze(2).expand_as(p_s)
        rel_pos = (x.unsqueeze(2) - _gather_nodes(x, g.senders)) / nm.pos_scale  # (B, S, E, 3)
        emask = g.mask.unsqueeze(-1).to(x.dtype)  # (B, S, E, 1)
        rel_enc = self.relation_encoder(torch.cat([p_r, p_s, rel_pos], dim=-1))  # (B, S, E, D)
        enc = self.particle_encoder(p_in)  # (B, S, D)
        h = enc
        rel_base = self.rel_prop_rel(rel_enc)  # (B, S, E, D), constant over propagation steps
        enc_base = self.part_prop_enc(enc)  # (B, S, D)
        for _ in range(self.cfg.n_prop):
            e = torch.relu(rel_base + self.rel_prop_recv(h).unsqueeze(2)
                           + _gather_nodes(self.rel_prop_send(h), g.senders))  # (B, S, E, D)
            agg = (e * emask).sum(dim=2)  # (B, S, D) sum over incoming edges
            h = torch.relu(enc_base + self.part_prop_agg(agg) + h)  # residual update
        dx = self.predictor(h[:, :N]) * nm.delta_scale  # (B, N, 3)
        return obj_x + dx


register_arch(KIND, GBNDConfig, GBND)

"""ParticleFormer's attention ordered by material, for the block-wise heat map (paper Fig. 3).

Tokens are reordered so particles of one material are contiguous (materials by code, end-effector
points last, grouped by arm; the original order is kept inside a group, so a rope's sequential
connectivity shows up as a band along the diagonal). Weights are averaged over heads; a
``block`` matrix holds the mean attention from each group (row) to each group (column), summed
over the group's keys so that every row sums to 1 (the share of a query's attention a group gets).

Legend: N object particles, M end-effector points, S = N + M tokens, G groups, L layers, h heads.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import torch

from services.sim import dataset as ds


@dataclasses.dataclass
class AttentionMap:
    """Attention of one state, tokens reordered by group.

    Attributes:
        weights: (S, S) query (row) to key (column) weights, head-averaged, rows sum to 1.
        groups: group label of each block in order (``rope``, ``granular``, ``ee arm 0`` ...).
        bounds: (G + 1,) token index where each group starts (and the end).
        block: (G, G) attention share from group (row) to group (column).
        layer: which layer (0-based) the weights come from; -1 = mean over layers.
    """

    weights: np.ndarray
    groups: list[str]
    bounds: np.ndarray
    block: np.ndarray
    layer: int


def token_order(material: np.ndarray, tool_arm: np.ndarray) -> tuple[np.ndarray, list[str], np.ndarray]:
    """Permutation of the S tokens (objects then tools) that groups them by material / arm."""
    material = np.asarray(material).astype(int)
    tool_arm = np.asarray(tool_arm).astype(int)
    N = len(material)
    order, groups, bounds = [], [], [0]
    for m in sorted(set(material.tolist())):
        idx = np.flatnonzero(material == m)
        order.extend(idx.tolist())
        groups.append(ds.MATERIAL_NAMES.get(m, f"material {m}"))
        bounds.append(len(order))
    for a in sorted(set(tool_arm.tolist())):
        idx = N + np.flatnonzero(tool_arm == a)
        order.extend(idx.tolist())
        groups.append(f"end effector {a}" if len(set(tool_arm.tolist())) > 1 else "end effector")
        bounds.append(len(order))
    return np.asarray(order), groups, np.asarray(bounds)


@torch.no_grad()
def attention_map(wm, points: np.ndarray, material: np.ndarray, tool_points: np.ndarray, tool_arm: np.ndarray,
                  action: np.ndarray, layer: int = -1) -> AttentionMap:
    """Attention weights of a ParticleFormer ``WorldModel`` for one state and action.

    Args:
        wm: WorldModel whose ``net`` is a ParticleFormer (has ``step(..., need_weights=True)``).
        points: (N, 3) object particles; material: (N,) codes.
        tool_points: (M, 3); tool_arm: (M,) arm index.
        action: (A,) the step's commanded displacement.
        layer: layer index, or -1 for the mean over layers.

    Raises:
        ValueError: the model has no attention (GBND), or the layer does not exist.
    """
    net = wm.net
    if getattr(net, "kind", None) != "particleformer":
        raise ValueError(f"model {wm.name} ({wm.kind}) has no attention weights")
    dev = wm.device
    x = torch.as_tensor(points, dtype=torch.float32, device=dev)[None]
    tx = torch.as_tensor(tool_points, dtype=torch.float32, device=dev)[None]
    arm = torch.as_tensor(np.asarray(tool_arm).astype(np.int64), device=dev)
    act = torch.as_tensor(action, dtype=torch.float32, device=dev)
    cols = 3 * arm[:, None] + torch.arange(3, device=dev)  # (M, 3)
    tool_u = act[cols][None]  # (1, M, 3)
    onehot = net.material_onehot(torch.as_tensor(np.asarray(material).astype(np.int64), device=dev))
    _, weights = net.step(x, onehot, tx, tool_u, need_weights=True)  # L x (1, h, S, S)
    if not -1 <= layer < len(weights):
        raise ValueError(f"layer must be -1 or in [0, {len(weights)}), got {layer}")
    w = torch.stack(weights).mean(0) if layer == -1 else weights[layer]
    w = w[0].mean(0).double().cpu().numpy()  # (S, S) head-averaged
    order, groups, bounds = token_order(material, tool_arm)
    w = w[np.ix_(order, order)]
    G = len(groups)
    block = np.zeros((G, G))
    for r in range(G):
        for c in range(G):
            block[r, c] = w[bounds[r]:bounds[r + 1], bounds[c]:bounds[c + 1]].sum(1).mean()
    return AttentionMap(weights=w, groups=groups, bounds=bounds, block=block, layer=layer)

"""Network architectures behind one interface, and the ``WorldModel`` that serves any of them.

Two names describe a trained model:

- ``arch``: the network architecture, a key of this registry (``particleformer``, ``gbnd``).
- ``kind``: what was trained, the ``--model`` of ``pf train`` (``particleformer``,
  ``particleformer-cd`` = the paper's "w/o Hybrid" ablation trained with alpha = 1, ``gbnd``).
  ``MODEL_KINDS`` maps each kind to its arch and its loss defaults.

Adding an architecture (the GBND baseline in ``services/worldmodel/gbnd.py`` plugs in this way):

1. A config dataclass validated in ``__post_init__`` with at least the fields
   ``materials: tuple[int, ...]`` (object material codes for the one-hot; 0 end_effector is implicit)
   and ``action_dim: int`` (3 per arm). The trainer fills both from the dataset; everything else
   keeps its default unless a preset overrides it. ``dataclasses.asdict(cfg)`` must be plain
   JSON-like data (it is stored in the checkpoint) and ``Config(**asdict(cfg))`` must rebuild it.
2. An ``nn.Module`` built as ``Net(cfg)`` with:
   - ``cfg``: the config;
   - ``norm``: a ``services.worldmodel.layers.Normalizer`` (buffers pos_center, pos_scale,
     motion_scale, delta_scale; the trainer calls ``net.norm.set(...)`` from dataset statistics
     before training; the net must apply them itself);
   - ``rollout(obj_x (B,N,3), material (N,)|(B,N), tool_x (B,M,3), tool_arm (M,)|(B,M),
     actions (B,H,A), obj_mask=None (B,N) bool, tool_mask=None (B,M) bool) -> (B,H,N,3)``:
     autoregressive and differentiable (the trainer backpropagates the loss through it); tool
     points move by their arm's action (columns 3a:3a+3) each step; raise ``ValueError`` on
     material codes outside ``cfg.materials`` or on a wrong action width.
   - All state in ``state_dict()`` (parameters and buffers): the checkpoint holds nothing else.
3. At the end of the module: ``register_arch("gbnd", GBNDConfig, GBND)`` and add the kind to
   ``MODEL_KINDS`` below (``"gbnd": ModelKind("gbnd", alpha=...)``). ``_ARCH_MODULES`` names the
   module so a checkpoint of that arch loads without importing it by hand.

The training loop (``services.worldmodel.train``), the checkpoint format
(``services.worldmodel.checkpoint``) and ``WorldModel.rollout`` then work unchanged.

Legend: B samples, H horizon, N object particles, M end-effector points, A action width.
"""

from __future__ import annotations

import dataclasses
import importlib
import logging
from typing import Any

import numpy as np
import torch
from torch import nn

log = logging.getLogger(__name__)


@dataclasses.dataclass(frozen=True)
class Arch:
    name: str
    config_cls: type
    net_cls: type


@dataclasses.dataclass(frozen=True)
class ModelKind:
    """A trainable model: its architecture and the default weight of Chamfer in the hybrid loss."""

    arch: str
    alpha: float


MODEL_KINDS: dict[str, ModelKind] = {
    "particleformer": ModelKind("particleformer", alpha=0.5),
    "particleformer-cd": ModelKind("particleformer", alpha=1.0),  # paper's "w/o Hybrid"
    "gbnd": ModelKind("gbnd", alpha=0.5),  # the paper retrains GBND with the hybrid loss
    # DINO-WM: an image world model (services/worldmodel/dinowm/); alpha plays no part in its loss
    "dinowm": ModelKind("dinowm", alpha=0.5),
}

_ARCHS: dict[str, Arch] = {}
_ARCH_MODULES = {"particleformer": "services.worldmodel.model", "gbnd": "services.worldmodel.gbnd",
                 "dinowm": "services.worldmodel.dinowm.model"}


def register_arch(name: str, config_cls: type, net_cls: type) -> None:
    """Make an architecture buildable by name (call once, at the end of its module)."""
    if not dataclasses.is_dataclass(config_cls):
        raise ValueError(f"config_cls for {name!r} must be a dataclass, got {config_cls!r}")
    fields = {f.name for f in dataclasses.fields(config_cls)}
    if not {"materials", "action_dim"} <= fields:
        raise ValueError(f"config for {name!r} needs fields materials and action_dim, has {sorted(fields)}")
    _ARCHS[name] = Arch(name, config_cls, net_cls)


def get_arch(name: str) -> Arch:
    """The registered architecture ``name``, importing its module on first use."""
    if name not in _ARCHS and name in _ARCH_MODULES:
        importlib.import_module(_ARCH_MODULES[name])
    if name not in _ARCHS:
        raise ValueError(f"unknown architecture {name!r}; known: {sorted(set(_ARCHS) | set(_ARCH_MODULES))}")
    return _ARCHS[name]


def model_kind(kind: str) -> ModelKind:
    if kind not in MODEL_KINDS:
        raise ValueError(f"unknown model kind {kind!r}; known: {sorted(MODEL_KINDS)}")
    return MODEL_KINDS[kind]


def build_network(arch: str, config: dict[str, Any] | Any) -> nn.Module:
    """Build a network of ``arch`` from its config dataclass or a dict of its fields."""
    a = get_arch(arch)
    cfg = config if isinstance(config, a.config_cls) else a.config_cls(**dict(config))
    return a.net_cls(cfg)


def _as_tensor(x, name: str, dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    if isinstance(x, np.ndarray):
        x = torch.from_numpy(np.ascontiguousarray(x))
    elif not isinstance(x, torch.Tensor):
        try:
            x = torch.as_tensor(np.asarray(x))
        except (TypeError, ValueError) as e:
            raise ValueError(f"{name} must be an array, got {type(x).__name__}") from e
    if x.is_complex() or (x.dtype == torch.bool and dtype.is_floating_point):
        raise ValueError(f"{name} must hold real numbers, got {x.dtype}")
    return x.to(device=device, dtype=dtype)


class WorldModel:
    """A trained network ready for batched, gradient-free rollouts (the served API).

    Attributes:
        name: model name (from the checkpoint, e.g. ``particleformer-box_pushing``).
        kind: what was trained (``particleformer``, ``particleformer-cd``, ``gbnd``).
        arch: network architecture key.
        materials: object material codes the model knows (list of int).
        action_dim: A (3 per arm).
        n_arms: action_dim // 3.
        device: torch device the network lives on.
        net: the ``nn.Module`` (eval mode).
        meta: the checkpoint's metadata (task, dataset, metrics, git revision ...).
    """

    def __init__(self, net: nn.Module, name: str, kind: str, arch: str, meta: dict | None = None) -> None:
        self.net = net.eval()
        self.name = name
        self.kind = kind
        self.arch = arch
        self.materials = [int(m) for m in net.cfg.materials]
        self.action_dim = int(net.cfg.action_dim)
        self.n_arms = self.action_dim // 3
        self.meta = dict(meta or {})
        self.device = next(net.parameters()).device if any(True for _ in net.parameters()) else torch.device("cpu")

    def __repr__(self) -> str:
        return f"WorldModel(name={self.name!r}, kind={self.kind!r}, materials={self.materials}, device={self.device})"

    @torch.no_grad()
    def rollout(self, points, material, ee_points, ee_arm, actions) -> torch.Tensor:
        """Predict object particles after each of H steps for B action sequences.

        Args:
            points: (B, N, 3) float object particles (B may be 1: shared by all samples).
            material: (N,) uint8 material codes.
            ee_points: (B, M, 3) or (M, 3) end-effector points (B may be 1).
            ee_arm: (M,) uint8 arm index of each end-effector point.
            actions: (B, H, A) per-step commanded end-effector displacement.

        Returns:
            (B, H, N, 3) float32 tensor on ``self.device``.

        Raises:
            ValueError: shapes disagree, unknown material, arm index or action width.
        """
        dev = self.device
        actions = _as_tensor(actions, "actions", torch.float32, dev)
        points = _as_tensor(points, "points", torch.float32, dev)
        ee_points = _as_tensor(ee_points, "ee_points", torch.float32, dev)
        material = _as_tensor(material, "material", torch.long, dev)
        ee_arm = _as_tensor(ee_arm, "ee_arm", torch.long, dev)
        if actions.dim() != 3 or actions.shape[0] < 1 or actions.shape[1] < 1:
            raise ValueError(f"actions must be (B, H, A) with B, H >= 1, got {tuple(actions.shape)}")
        B, H, A = actions.shape
        if A != self.action_dim:
            raise ValueError(f"actions have width {A}, model {self.name} expects {self.action_dim}")
        if points.dim() == 2:
            points = points.unsqueeze(0)
        if ee_points.dim() == 2:
            ee_points = ee_points.unsqueeze(0)
        if points.dim() != 3 or points.shape[-1] != 3 or points.shape[1] < 1:
            raise ValueError(f"points must be (B, N, 3) with N >= 1, got {tuple(points.shape)}")
        if ee_points.dim() != 3 or ee_points.shape[-1] != 3:
            raise ValueError(f"ee_points must be (B, M, 3), got {tuple(ee_points.shape)}")
        for nm, x in (("points", points), ("ee_points", ee_points)):
            if x.shape[0] not in (1, B):
                raise ValueError(f"{nm} batch {x.shape[0]} must be 1 or B={B}")
        N, M = points.shape[1], ee_points.shape[1]
        if material.shape != (N,):
            raise ValueError(f"material must be ({N},), got {tuple(material.shape)}")
        if ee_arm.shape != (M,):
            raise ValueError(f"ee_arm must be ({M},), got {tuple(ee_arm.shape)}")
        if M and (int(ee_arm.min()) < 0 or int(ee_arm.max()) >= self.n_arms):
            raise ValueError(f"ee_arm values must be in [0, {self.n_arms}), got {sorted(set(ee_arm.tolist()))}")
        if not (torch.isfinite(points).all() and torch.isfinite(ee_points).all() and torch.isfinite(actions).all()):
            raise ValueError("points, ee_points and actions must be finite")
        points = points.expand(B, -1, -1)
        ee_points = ee_points.expand(B, -1, -1)
        return self.net.rollout(points, material, ee_points, ee_arm, actions)

    def card(self) -> dict:
        """Fields for a ModelCard (the service adds limits and device)."""
        return {"name": self.name, "kind": self.kind, "materials": list(self.materials),
                "action_dim": self.action_dim, "n_arms": self.n_arms,
                "config": dict(self.meta.get("config", {})), "metrics": dict(self.meta.get("metrics", {}))}

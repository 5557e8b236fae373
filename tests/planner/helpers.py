"""Shared test helpers: a small real ParticleFormer (and its checkpoint file) and snapshots."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from services.common.messages import ObjectInfo, ParticleSnapshot


def tiny_particleformer(name: str = "pf-tiny", materials=(1, 2), action_dim: int = 3, seed: int = 0):
    """A real (untrained) ParticleFormer WorldModel, small enough for CPU tests."""
    from services.worldmodel.registry import WorldModel, build_network

    torch.manual_seed(seed)
    net = build_network("particleformer", {"materials": tuple(materials), "action_dim": action_dim,
                                           "d_model": 32, "n_heads": 2, "n_layers": 2})
    net.norm.set(pos_center=[0.0, 0.0, 0.0], pos_scale=0.2, motion_scale=0.01, delta_scale=0.005)
    return WorldModel(net, name=name, kind="particleformer", arch="particleformer")


def save_tiny_checkpoint(path: Path, name: str = "pf-tiny", **kwargs) -> Path:
    """Write a real ParticleFormer checkpoint (``pf-worldmodel-1`` format) to ``path``."""
    from services.worldmodel.checkpoint import make_checkpoint, save_checkpoint

    wm = tiny_particleformer(name, **kwargs)
    return save_checkpoint(path, make_checkpoint(wm.net, name=name, kind="particleformer", arch="particleformer"))


def grid_snapshot(n_side: int = 5, spacing: float = 0.012, material: int = 2, scene: str = "test",
                  seq: int = 0, ee=((-0.06, 0.0, 0.01),)) -> ParticleSnapshot:
    """An n_side x n_side patch of particles around the origin and a tool beside it."""
    g = np.stack(np.meshgrid(np.arange(n_side), np.arange(n_side), indexing="ij"), -1).reshape(-1, 2) * spacing
    g = g - g.mean(0)
    n = len(g)
    points = np.concatenate([g, np.full((n, 1), 0.01)], 1).astype(np.float32)
    return ParticleSnapshot(
        seq=seq, scene=scene, points=points, material=np.full(n, material, np.uint8),
        object_id=np.zeros(n, np.uint16), objects=[ObjectInfo(id=0, name="pile", material=material)],
        ee_points=np.asarray(ee, np.float32), ee_arm=np.zeros(len(ee), np.uint8), source="sim-truth",
    )


def wait_served(client, model: str, timeout: float = 10.0) -> None:
    """Block until ``model``'s info queryable answers on ``client`` (declarations propagate
    asynchronously: a query sent before they arrive finds no queryable)."""
    import time

    from services.common import keys
    from services.common.bus import BusError
    from services.common.messages import ModelCard

    deadline = time.monotonic() + timeout
    while True:
        try:
            client.query(keys.worldmodel_info(model), None, ModelCard, timeout=1.0)
            return
        except BusError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.05)


#: loop settings for tests that call ``Controller.step`` back to back on a world that answers at
#: once: no settle time (the world has settled when ``send`` returns), a 0.5 s snapshot bound
SYNC = {"settle_time": 0.0, "snapshot_max_age": 0.5}


def toy_cost(**changes):
    """A ``CostConfig`` for the toy worlds of these tests: the planner's defaults, but a 2 m
    workspace box and no turn offset or re-approach paths (what the tests were tuned on)."""
    from services.planner.config import CostConfig

    base = {"workspace_low": (-1.0, -1.0, -0.05), "workspace_high": (1.0, 1.0, 1.0), "contact_turn": 0.0,
            "reapproach": False}
    return CostConfig(**{**base, **changes})

"""The simulator itself as a planning model: an oracle with the WorldModel rollout API.

``SimOracle.rollout`` predicts what the world model would, by simulating instead: it takes the
live world's MuJoCo data, copies all of it (``mj_copyData``: positions, velocities, mocap,
equality activity, solver warm start) into a private scratch ``MjData`` of the same model once per
sample, moves the tools by that
sample's actions one control period at a time exactly as ``World.step`` does (after the same
clipping as ``Simulator``: at most ``max_step`` per period, tools kept in the workspace) and reads
the particles after each step. MuJoCo is deterministic, so the oracle's prediction of an action
is what the live world then does: the upper bound of what a planner can get from a model.

The oracle plans from the *simulation* state, not from the particles it is given; ``points`` must
be the live world's particles now (checked, within ``sync_tolerance``), otherwise the caller is
asking about a state the oracle cannot reproduce.

Legend: B samples, H horizon, N object particles, M tool points, K arms, A = 3 K action width.
"""

from __future__ import annotations

import copy
import logging

import mujoco
import numpy as np
import torch

from services.sim.world import WORKSPACE_HI, WORKSPACE_LO, World

log = logging.getLogger(__name__)


class SimOracle:
    """``rollout(points, material, ee_points, ee_arm, actions) -> (B, H, N, 3)`` by simulation.

    Args:
        world: the live world (read, never stepped); its state at call time is the start state.
        max_step: the simulator's longest tool displacement per period (m), as ``Simulator``.
        sync_tolerance: largest allowed gap (m) between the given points and the live particles.
        name: model name.

    Attributes:
        kind, materials, action_dim: as a WorldModel's.
    """

    kind = "sim-oracle"

    def __init__(self, world: World, max_step: float = 0.05, sync_tolerance: float = 1e-3,
                 name: str = "oracle") -> None:
        if not max_step > 0:
            raise ValueError(f"SimOracle.max_step must be > 0, got {max_step!r}")
        self.world = world
        self.max_step = float(max_step)
        self.sync_tolerance = float(sync_tolerance)
        self.name = name
        self.materials = sorted({int(m) for m in world.material})
        self.action_dim = 3 * world.n_arms
        # the same World (model, trackers, tool ids) over a private MjData: grasps that edit the
        # live model are seen, and stepping the scratch never touches the live data
        self._scratch = copy.copy(world)
        self._scratch.data = mujoco.MjData(world.model)
        self.rollouts = 0

    def _clip(self, tool: np.ndarray, action: np.ndarray) -> np.ndarray:
        """(K, 3) tool positions, (K, 3) displacements -> displacements as the Simulator applies them."""
        norm = np.linalg.norm(action, axis=1, keepdims=True)
        action = action * np.minimum(1.0, self.max_step / np.maximum(norm, 1e-12))
        return np.clip(tool + action, WORKSPACE_LO, WORKSPACE_HI) - tool

    @torch.no_grad()
    def rollout(self, points, material, ee_points, ee_arm, actions) -> torch.Tensor:
        """Simulate B action sequences from the live world's state.

        Args:
            points: (B, N, 3) or (N, 3) object particles now (all samples share the live state).
            material: (N,) material codes (checked against the world's).
            ee_points: (B, M, 3) end-effector points (unused: the tools are in the MuJoCo state).
            ee_arm: (M,) arm of each end-effector point (unused, as ee_points).
            actions: (B, H, A) per-step tool displacements.

        Returns:
            (B, H, N, 3) float32 particles after each step.

        Raises:
            ValueError: wrong shapes, or points that are not the live world's particles.
        """
        u = torch.as_tensor(actions, dtype=torch.float32).cpu().numpy().astype(float)
        if u.ndim != 3 or u.shape[2] != self.action_dim:
            raise ValueError(f"actions must be (B, H, {self.action_dim}), got {u.shape}")
        live = self.world.particles()  # (N, 3)
        pts = torch.as_tensor(points, dtype=torch.float32).cpu().numpy().reshape(-1, *live.shape[-2:])
        if pts.shape[1:] != live.shape or np.asarray(material).shape != (live.shape[0],):
            raise ValueError(f"points {pts.shape} / material do not match the world's {live.shape[0]} particles")
        gap = float(np.abs(pts - live).max())
        if gap > self.sync_tolerance:
            raise ValueError(f"points are {gap * 1000:.1f} mm from the live world's particles: the oracle "
                             "simulates from the live state only")
        sim = self._scratch
        b, h, _ = u.shape
        out = np.empty((b, h, *live.shape), np.float32)  # (B, H, N, 3)
        for i in range(b):
            mujoco.mj_copyData(sim.data, self.world.model, self.world.data)
            for t in range(h):
                step = self._clip(sim.tool_pos(), u[i, t].reshape(self.world.n_arms, 3))
                sim.step(step.reshape(-1))
                out[i, t] = sim.particles()
        self.rollouts += b
        return torch.from_numpy(out)

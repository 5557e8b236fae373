"""The kinds of goal the planner plans for, behind one protocol (``GoalKind``): a goal *cloud*
(``CloudGoal``) or an object's planar goal *pose* (``PoseGoal``). ``costs.PlanningCost`` adds
its penalties to the task term of whichever kind it is given; adding a kind of goal is one more
class here and one more branch in ``make_goal``.

- **Cloud goal** (the paper's "normalised CD + HD"): the predicted final cloud is compared with
  the goal cloud by Chamfer (CD) and Hausdorff (HD) distance (``services.common.geometry``). Each
  is divided by its value at the *reference* state (the cloud when the goal was set), then the
  two are averaged: ``task = (CD / CD_ref + HD / HD_ref) / 2``. So the task cost is unitless,
  1.0 means "no better than when we started", 0 means "on the goal", and CD and HD weigh the same
  whatever the scene's scale. The reach test uses the raw Chamfer distance in metres. No shaping.
- **Area goal** (the paper's sweeping test): bring a share of the particles (those of
  ``task_materials``, or all) inside a disc on the table. ``task`` is the particles' mean distance
  (xy) outside a disc ``area_margin`` smaller than the target, divided by that at the reference
  state: 1.0 is "no better than the start", 0 "all well inside"; particles already inside cost
  nothing, so the plan pushes the stragglers and is not asked to spread a pile over the disc as a
  filled goal cloud's Chamfer would. Reached: the share inside the disc itself.
- **Pose goal** (rigid task): the object's planar pose (centroid x, y and yaw) is read from its
  particles. The yaw of the current cloud is that of its footprint (``footprint_yaw``); the
  predicted yaw is that plus the rotation (2-D Kabsch) from the current to the predicted
  particles. Yaw is compared modulo ``yaw_symmetry`` (pi for a rectangular box, pi/2 for a square
  one). ``task = |dp| / pos_scale + |dyaw| / yaw_scale`` (the position weighs
  ``turn_position_weight`` once a turn is what is left). Its shaping and MPPI proposals are the
  pushing heuristics (``pushing.Pushing``).

Shape legend: B samples, N object particles, M end-effector points, K goal points.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Protocol

import numpy as np
import torch

from services.common.geometry import (chamfer_hausdorff, footprint_sides, footprint_yaw, planar_rotation,
                                      pose_from_matrix, wrap_angle)
from services.planner.pushing import PoseTarget, Pushing
from services.planner.sweeping import Sweeping, rope_length
from services.planner.state import PlanState

if TYPE_CHECKING:
    from services.planner.config import CostConfig

#: what the rollout service needs to compute a task term itself: goal cloud (K, 3), cost weights
RemoteTask = tuple[np.ndarray, dict[str, float]]


class GoalKind(Protocol):
    """What the cost asks of a goal."""

    def task(self, state: PlanState, clouds: torch.Tensor) -> torch.Tensor:
        """The task term for (B, N, 3) clouds of ``state``'s particles. (B,)"""

    def reached(self, state: PlanState, tolerance: float, yaw_tolerance: float) -> tuple[bool, float]:
        """Whether ``state`` is at the goal, and the error compared with ``tolerance``."""

    def goal_cloud(self, state: PlanState) -> torch.Tensor:
        """(K, 3) what the goal looks like (the live view draws it)."""

    def remote_task(self) -> RemoteTask | None:
        """What makes the rollout service's ``return="cost"`` equal ``task`` (None: it cannot)."""

    def contact(self, state: PlanState, tool: torch.Tensor, final: torch.Tensor) -> torch.Tensor:
        """The shaping term, (B,): tool (B, H, M, 3), final (B, N, 3)."""

    def proposals(self, state: PlanState, horizon: int, max_step: float, clearance: float) -> torch.Tensor | None:
        """Action sequences (E, H, A) for MPPI to weigh beside its samples, or None."""


class CloudGoal:
    """Bring the particles (those of ``task_materials``, or all) onto a goal cloud.

    Args:
        config: the cost's ``CostConfig``.
        goal_points: (K, 3) the goal cloud.
        reference: the state the task term is normalised against (the cloud when the goal was set).
    """

    def __init__(self, config: CostConfig, goal_points: torch.Tensor, reference: PlanState | None) -> None:
        if reference is None:
            raise ValueError("a cloud goal needs the reference state it is normalised against")
        self.config = config
        self.goal_points = torch.as_tensor(goal_points, dtype=torch.float32)  # (K, 3)
        cd, hd = self.distances(reference, reference.points[None])
        self.cd_ref = float(cd[0].clamp(min=1e-6))
        self.hd_ref = float(hd[0].clamp(min=1e-6))

    def _task_mask(self, state: PlanState) -> torch.Tensor | None:
        if self.config.task_materials is None:
            return None
        codes = torch.tensor(list(self.config.task_materials), dtype=torch.uint8, device=state.material.device)
        return torch.isin(state.material, codes)

    def distances(self, state: PlanState, clouds: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Raw (CD, HD) in metres of (B, N, 3) clouds of ``state``'s particles to the goal. (B,), (B,)"""
        mask = self._task_mask(state)
        if mask is not None:
            clouds = clouds[:, mask]
        goal = self.goal_points.to(clouds.device)[None]  # (1, K, 3)
        return chamfer_hausdorff(clouds, goal)

    def task(self, state: PlanState, final: torch.Tensor) -> torch.Tensor:
        cd, hd = self.distances(state, final)
        return 0.5 * (cd / self.cd_ref + hd / self.hd_ref)

    def reached(self, state: PlanState, tolerance: float, yaw_tolerance: float) -> tuple[bool, float]:
        """Raw Chamfer distance (m) <= tolerance; the error is that distance."""
        cd, _ = self.distances(state, state.points[None])
        return float(cd[0]) <= tolerance, float(cd[0])

    def goal_cloud(self, state: PlanState) -> torch.Tensor:
        return self.goal_points

    def remote_task(self) -> RemoteTask | None:
        """Goal cloud and ``cost_weights`` that make the rollout service's ``return="cost"``
        (``w_cd * CD + w_hd * HD`` of the final cloud, every particle) equal this task term; None
        with ``task_materials``."""
        if self.config.task_materials is not None:
            return None
        return self.goal_points.cpu().numpy(), {"chamfer": 0.5 / self.cd_ref, "hausdorff": 0.5 / self.hd_ref}

    def contact(self, state: PlanState, tool: torch.Tensor, final: torch.Tensor) -> torch.Tensor:
        return tool.new_zeros(tool.shape[0])  # no single push point (ropes, piles, grasped cloth)

    def proposals(self, state: PlanState, horizon: int, max_step: float, clearance: float) -> None:
        return None


class AreaGoal:
    """Bring at least ``share`` of the particles (those of ``task_materials``, or all) inside a disc.

    Args:
        config: the cost's ``CostConfig`` (``area_margin``: how far inside the rim the task term
            stops counting, m).
        area: (x, y, radius, share): the disc in the table plane (m) and the share to bring inside.
        reference: the state the task term is normalised against (the cloud when the goal was set).
    """

    def __init__(self, config: CostConfig, area: torch.Tensor, reference: PlanState | None) -> None:
        if reference is None:
            raise ValueError("an area goal needs the reference state it is normalised against")
        area = torch.as_tensor(area, dtype=torch.float32)
        self.config = config
        self.centre, self.radius, self.share = area[:2], float(area[2]), float(area[3])
        self.inner = max(self.radius - config.area_margin, 0.0)
        self.ref = float(self.outside(reference, reference.points[None])[0].clamp(min=1e-4))
        length = rope_length(reference)
        self.sweep = (Sweeping(self.centre, length, config.area_min_spread, config.area_max_spread)
                      if length is not None else None)

    def _mask(self, state: PlanState) -> torch.Tensor:
        if self.config.task_materials is None:
            return torch.ones_like(state.material, dtype=torch.bool)
        codes = torch.tensor(list(self.config.task_materials), dtype=torch.uint8, device=state.material.device)
        return torch.isin(state.material, codes)

    def _radii(self, state: PlanState, clouds: torch.Tensor) -> torch.Tensor:
        """Distance (xy, m) of each goal particle from the disc's centre. (B, n)"""
        return torch.linalg.norm(clouds[:, self._mask(state), :2] - self.centre.to(clouds.device), dim=-1)

    def outside(self, state: PlanState, clouds: torch.Tensor) -> torch.Tensor:
        """Mean distance (m) of the goal particles outside the inner disc, (B,) for (B, N, 3) clouds."""
        return torch.relu(self._radii(state, clouds) - self.inner).mean(dim=-1)

    def task(self, state: PlanState, final: torch.Tensor) -> torch.Tensor:
        return self.outside(state, final) / self.ref

    def reached(self, state: PlanState, tolerance: float, yaw_tolerance: float) -> tuple[bool, float]:
        """The share inside the disc >= ``share``; the error is the share still outside."""
        inside = float((self._radii(state, state.points[None])[0] <= self.radius).float().mean())
        return inside >= self.share, 1.0 - inside

    def goal_cloud(self, state: PlanState) -> torch.Tensor:
        """(n, 3) the disc filled evenly (a sunflower pattern) at the goal particles' mean height."""
        n = int(self._mask(state).sum().clamp(min=1))
        i = torch.arange(n, dtype=torch.float32) + 0.5
        r, theta = self.radius * torch.sqrt(i / n), i * math.pi * (3.0 - math.sqrt(5.0))
        z = state.points[self._mask(state), 2].mean() if n else torch.tensor(0.0)
        return torch.stack([self.centre[0] + r * torch.cos(theta), self.centre[1] + r * torch.sin(theta),
                            z.expand(n)], dim=1)

    def remote_task(self) -> None:
        return None  # the rollout service computes cloud distances only

    def contact(self, state: PlanState, tool: torch.Tensor, final: torch.Tensor) -> torch.Tensor:
        """The grippers' spread outside ``area_min_spread`` .. ``area_max_spread`` (``Sweeping.spread_cost``);
        0 without a rope."""
        if self.sweep is None:
            return tool.new_zeros(tool.shape[0])
        return self.sweep.spread_cost(state, tool)

    def proposals(self, state: PlanState, horizon: int, max_step: float, clearance: float) -> torch.Tensor | None:
        """A held rope's bend-and-carry paths towards the disc (``sweeping.Sweeping``), or None."""
        if self.sweep is None:
            return None
        return self.sweep.proposals(state, state.points[self._mask(state)], horizon, max_step)


class PoseGoal:
    """Bring one object to a planar pose.

    Args:
        config: the cost's ``CostConfig``.
        object_id: the object.
        pose: (4, 4) its goal pose.
        reference: the state when the goal was set (a square footprint there halves the yaw period).
    """

    def __init__(self, config: CostConfig, object_id: int, pose: torch.Tensor, reference: PlanState | None) -> None:
        self.config = config
        self.yaw_symmetry = config.yaw_symmetry  # pi/2 below for a square footprint
        self.goal_object = object_id
        self.goal_xy, self.goal_yaw = pose_from_matrix(torch.as_tensor(pose, dtype=torch.float32))
        if reference is not None and bool((reference.object_id == self.goal_object).any()):
            w, h = footprint_sides(reference.points[reference.object_id == self.goal_object])
            if abs(w - h) < config.square_tolerance * max(w, h):
                self.yaw_symmetry = math.pi / 2
        self.push = Pushing(config, PoseTarget(self.goal_object, self.goal_xy, self.goal_yaw, self.yaw_symmetry))

    def object_pose(self, state: PlanState, clouds: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Planar pose of the goal object in (B, N, 3) clouds of ``state``: (B, 2) xy, (B,) yaw."""
        sel = state.object_id == self.goal_object
        if not bool(sel.any()):
            raise ValueError(f"goal object {self.goal_object} has no particles in the snapshot")
        ref = state.points[sel]  # (n, 3)
        moved = clouds[:, sel]  # (B, n, 3)
        yaw = footprint_yaw(ref).to(ref.device) + planar_rotation(ref, moved)
        return moved[..., :2].mean(dim=1), yaw

    def task(self, state: PlanState, final: torch.Tensor) -> torch.Tensor:
        xy, yaw = self.object_pose(state, final)
        dp = torch.linalg.norm(xy - self.goal_xy.to(xy.device), dim=-1)
        dyaw = wrap_angle(yaw - self.goal_yaw.to(yaw.device), self.yaw_symmetry).abs()
        pos_weight = self.config.turn_position_weight if self.push.turn_geometry(state) is not None else 1.0
        return pos_weight * dp / self.config.pos_scale + dyaw / self.config.yaw_scale

    def reached(self, state: PlanState, tolerance: float, yaw_tolerance: float) -> tuple[bool, float]:
        """Position error (m) <= tolerance and yaw error <= yaw_tolerance; the error is the position error."""
        xy, yaw = self.object_pose(state, state.points[None])
        dp = float(torch.linalg.norm(xy[0] - self.goal_xy))
        dyaw = float(wrap_angle(yaw[0] - self.goal_yaw, self.yaw_symmetry).abs())
        return dp <= tolerance and dyaw <= yaw_tolerance, dp

    def goal_cloud(self, state: PlanState) -> torch.Tensor:
        """The goal object's particles in ``state`` moved (about their centroid, in the plane) to the
        goal pose, turned the least that the cost counts as the goal yaw (a box is symmetric)."""
        xy, yaw = self.object_pose(state, state.points[None])
        moved = state.points[state.object_id == self.goal_object]  # (n, 3)
        turn = float(wrap_angle(self.goal_yaw - yaw[0], self.yaw_symmetry))  # the smallest turn the cost accepts
        c, s = math.cos(turn), math.sin(turn)
        rot = torch.tensor([[c, -s], [s, c]], dtype=moved.dtype, device=moved.device)
        planar = (moved[:, :2] - xy[0]) @ rot.T + self.goal_xy.to(moved.device)
        return torch.cat([planar, moved[:, 2:]], dim=1)

    def remote_task(self) -> None:
        return None  # the rollout service computes cloud distances only

    def contact(self, state: PlanState, tool: torch.Tensor, final: torch.Tensor) -> torch.Tensor:
        return self.push.contact(state, tool, final)

    def proposals(self, state: PlanState, horizon: int, max_step: float, clearance: float) -> torch.Tensor | None:
        return self.push.proposals(state, horizon, max_step, clearance)


def make_goal(config: CostConfig, goal_points: torch.Tensor | None, goal_pose: tuple[int, torch.Tensor] | None,
              reference: PlanState | None, goal_area: torch.Tensor | None = None) -> GoalKind:
    """The goal kind for exactly one of a goal cloud, an (object id, (4, 4) pose) and an area
    (x, y, radius, share)."""
    if sum(g is not None for g in (goal_points, goal_pose, goal_area)) != 1:
        raise ValueError("PlanningCost needs exactly one of goal_points, goal_pose and goal_area")
    if goal_area is not None:
        return AreaGoal(config, goal_area, reference)
    if goal_points is not None:
        return CloudGoal(config, goal_points, reference)
    return PoseGoal(config, int(goal_pose[0]), goal_pose[1], reference)

"""Planning costs: task distance to a goal plus penalties (paper section 3.4).

The total cost of a sample is

    c = task + w_ws * workspace + w_pen * penetration + w_act * action + w_con * contact

The task term is the goal's (``goal_kinds``: a goal cloud, an object's goal pose, or an area); so is the
shaping term ``contact`` (pose goals: the pushing heuristics of ``pushing.py``; cloud goals: 0).
The shaping orders the samples the task term cannot (those that leave the object where it is);
with ``contact_progress`` > 0 it fades out for a sample as its task term improves on the current
state's, and is gone once the gain reaches ``contact_progress``: a push that already brings the
object closer is judged by the task alone, not charged for where it leaves the tool (a push
that turns a box slides the tool along its side, which the shaping charges as contact lost).

With ``pf planner --rollout-return cost`` the rollout service computes the cloud task term
itself (``RemoteCosts``; the planner passes ``0.5 / CD_ref`` and ``0.5 / HD_ref`` as the
service's cost weights, so the value is the same) and only B floats cross the network.

Penalties (both goal kinds), each a mean over samples' steps so they do not scale with H:

- workspace: how far tool points (and, if ``object_workspace``, predicted particles) leave the
  workspace box, in units of ``workspace_margin``;
- penetration: tool point paths (segment from one step's position to the next) passing closer than
  ``clearance`` to particles of ``no_pass_materials`` (the objects at the start of that step, as
  predicted), in units of ``clearance``; the tool may touch but not go through. Particles are a
  sampling of the object, so ``clearance`` should be about the particle spacing: a path may slip
  between particles further apart than that;
- action: mean squared step length in units of ``action_scale``.

Shape legend: B samples, H horizon (T = H with a trajectory, 1 with final states only),
A action width, N object particles, M end-effector points, K goal points.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from services.common.geometry import point_segment_distance
from services.planner.config import CostConfig  # noqa: F401 (its home is config.py; the cost's config)
from services.planner.goal_kinds import GoalKind, make_goal
from services.planner.state import PlanState, tool_path


@dataclass
class RemoteCosts:
    """What a rollout service answering ``return="cost"`` gives instead of clouds.

    Attributes:
        task: (B,) the task term, computed by the service with the weights of
            ``PlanningCost.remote_task()``; the penalties are then computed here against the
            objects where they are now (as with final states only).
    """

    task: torch.Tensor


class PlanningCost:
    """``cost(state, actions (B, H, A), trajectory (B, T, N, 3)) -> (B,)`` for one goal.

    Args:
        config: a ``CostConfig``.
        goal_points: (K, 3) goal cloud, or None with ``goal_pose``.
        goal_pose: (object_id, (4, 4) pose) of the object to bring to a pose.
        goal_area: (x, y, radius, share) of a disc to bring a share of the particles into.
        reference: state the cloud and area task costs are normalised against (required for both).
    """

    def __init__(
        self,
        config: CostConfig,
        *,
        goal_points: torch.Tensor | None = None,
        goal_pose: tuple[int, torch.Tensor] | None = None,
        goal_area: torch.Tensor | None = None,
        reference: PlanState | None = None,
    ) -> None:
        self.config = c = config
        self.goal: GoalKind = make_goal(config, goal_points, goal_pose, reference, goal_area)
        self._low = torch.tensor(c.workspace_low, dtype=torch.float32)
        self._high = torch.tensor(c.workspace_high, dtype=torch.float32)
        self._no_pass = torch.tensor(list(c.no_pass_materials), dtype=torch.uint8)

    # ---- the goal's terms --------------------------------------------------------------------
    def task(self, state: PlanState, clouds: torch.Tensor) -> torch.Tensor:
        """The task term alone for (B, N, 3) clouds of ``state``'s particles. (B,)"""
        return self.goal.task(state, clouds)

    def reached(self, state: PlanState, tolerance: float, yaw_tolerance: float) -> tuple[bool, float]:
        """Whether ``state`` is at the goal, and the error compared with the tolerance.

        Cloud goals: raw Chamfer distance (m) <= tolerance. Pose goals: position error (m) <=
        tolerance and yaw error <= yaw_tolerance; the error returned is the position error.
        """
        return self.goal.reached(state, tolerance, yaw_tolerance)

    def goal_cloud(self, state: PlanState) -> torch.Tensor:
        """(K, 3) what the goal looks like: the goal cloud, or for a pose goal the goal object's
        particles in ``state`` moved to the goal pose."""
        return self.goal.goal_cloud(state)

    def remote_task(self) -> tuple[np.ndarray, dict[str, float]] | None:
        """Goal cloud and ``cost_weights`` that make the rollout service's ``return="cost"`` equal
        this task term; None where it cannot (pose goals, ``task_materials``)."""
        return self.goal.remote_task()

    def proposals(self, state: PlanState, horizon: int, max_step: float, clearance: float) -> torch.Tensor | None:
        """The goal's paths for MPPI to weigh beside its samples (``Pushing.proposals``), or None."""
        return self.goal.proposals(state, horizon, max_step, clearance)

    # ---- penalties ---------------------------------------------------------------------------
    def _outside(self, points: torch.Tensor) -> torch.Tensor:
        """Per-point distance outside the workspace box, in margins. (..., P, 3) -> (...)"""
        low, high = self._low.to(points.device), self._high.to(points.device)
        out = torch.relu(low - points) + torch.relu(points - high)
        return (out.sum(-1) / self.config.workspace_margin).mean(-1)

    def _penetration(self, state: PlanState, tool: torch.Tensor, trajectory: torch.Tensor) -> torch.Tensor:
        """Tool segments through no-pass particles. tool (B, H, M, 3), trajectory (B, T, N, 3) -> (B,)"""
        sel = torch.isin(state.material, self._no_pass.to(state.material.device))
        if not bool(sel.any()):
            return tool.new_zeros(tool.shape[0])
        b, h = tool.shape[:2]
        start = torch.cat([state.ee_points.expand(b, 1, -1, -1), tool[:, :-1]], dim=1)  # (B, H, M, 3)
        current = state.points[sel].expand(b, 1, -1, -1)  # (B, 1, n, 3)
        if trajectory.shape[1] == h:  # objects as predicted at the start of each step
            obstacles = torch.cat([current, trajectory[:, :-1][:, :, sel]], dim=1)  # (B, H, n, 3)
        else:  # final states only: the objects where they are now
            obstacles = current.expand(b, h, -1, -1)
        dist = point_segment_distance(
            obstacles.unsqueeze(2), start.unsqueeze(3), tool.unsqueeze(3)
        )  # (B, H, M, n)
        depth = torch.relu(self.config.clearance - dist) / self.config.clearance
        return depth.amax(dim=-1).mean(dim=(1, 2))

    # ---- total -------------------------------------------------------------------------------
    def terms(self, state: PlanState, actions: torch.Tensor, trajectory: torch.Tensor) -> dict[str, torch.Tensor]:
        """Every cost term, each (B,), before weighting.

        Args:
            state: the current state.
            actions: (B, H, A) action sequences.
            trajectory: (B, T, N, 3) predicted particles after each step (T = H) or the final
                ones only (T = 1), or ``RemoteCosts`` from the rollout service.
        """
        c = self.config
        if isinstance(trajectory, RemoteCosts):
            task = trajectory.task.to(actions.device)
            trajectory = state.points.expand(actions.shape[0], 1, -1, -1)  # (B, 1, N, 3) objects now
        else:
            task = self.goal.task(state, trajectory[:, -1])
        tool = tool_path(state.ee_points, state.ee_arm, actions)  # (B, H, M, 3)
        workspace = self._outside(tool).mean(dim=1)
        if c.object_workspace:
            workspace = workspace + self._outside(trajectory).mean(dim=1)
        contact = self.goal.contact(state, tool, trajectory[:, -1])
        if c.contact_progress > 0 and bool(contact.any()):  # fades with the task's gain on standing still (module docstring)
            gain = self.goal.task(state, state.points[None]).to(task.device) - task  # (B,)
            contact = contact * torch.clamp(1.0 - gain / c.contact_progress, 0.0, 1.0)
        return {
            "task": task,
            "workspace": workspace,
            "penetration": self._penetration(state, tool, trajectory),
            "action": ((actions / c.action_scale) ** 2).sum(-1).mean(-1),
            "contact": contact,
        }

    def __call__(self, state: PlanState, actions: torch.Tensor, trajectory: torch.Tensor) -> torch.Tensor:
        c = self.config
        t = self.terms(state, actions, trajectory)
        return (
            t["task"]
            + c.workspace_weight * t["workspace"]
            + c.penetration_weight * t["penetration"]
            + c.action_weight * t["action"]
            + c.contact_weight * t["contact"]
        )


def goal_cost(config: CostConfig, goal, reference: PlanState) -> PlanningCost:
    """Build the cost for a decoded ``Goal`` message (an area, else a cloud, else the first object's pose)."""
    if goal.area is not None:
        return PlanningCost(config, goal_area=torch.tensor(goal.area, dtype=torch.float32), reference=reference)
    if goal.points is not None:
        return PlanningCost(config, goal_points=torch.tensor(goal.points, dtype=torch.float32), reference=reference)
    return PlanningCost(
        config,
        goal_pose=(int(goal.object_ids[0]), torch.tensor(goal.object_pose[0], dtype=torch.float32)),
        reference=reference,
    )

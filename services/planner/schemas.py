"""What the planner reports: the typed bodies of ``/status`` and ``/plan`` (and of the control
routes, which answer with the status).

The controller hands its records to the builders at the end (``plan_view``, ``plan_summary``,
``goal_summary``); the HTTP API declares them as ``response_model``, so
``/openapi.json`` names every field. A number that is not finite (no cost yet, a diverged
rollout) is reported as ``null``. The field names are what the live page
(``static/view.js``), ``pf status``/``pf goal`` and ``pf demo`` read: renaming one breaks them.

Shape legend: H horizon, A action width (3 per arm), N object particles, K goal points.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Literal

import numpy as np
from pydantic import BaseModel, Field

from services.common.messages import PlannerState as _States

if TYPE_CHECKING:
    from services.common.messages import Goal
    from services.planner.history import PlanRecord

#: the planner's states (``services.common.messages.PlannerState``); see ``controller.py``
PlannerState = Literal[tuple(s.value for s in _States)]


class GoalSummary(BaseModel):
    """The current goal, without its cloud (``/plan`` carries that)."""

    kind: Literal["cloud", "pose", "area"] = Field(description="a target cloud, a target object pose, or a target "
                                                   "area (a disc)")
    name: str
    tolerance: float = Field(description="metres (Chamfer distance or position error)")
    yaw_tolerance: float = Field(description="radians (pose goals)")
    points: int | None = Field(description="K, points in the goal cloud (null for a pose goal)")


class PlannerStatus(BaseModel):
    """Everything ``/status`` reports: state, goal, costs, progress, timing, counters."""

    state: PlannerState
    reason: str = Field(description="why the planner is in its state, for people")
    scene: str
    model: str = Field(description="the world model planned with")
    arms: list[str]
    goal: GoalSummary | None
    cost: float | None = Field(description="normalised task cost of the newest snapshot (1 where the goal was set)")
    best_cost: float | None = Field(description="lowest task cost so far for this goal")
    error_m: float | None = Field(description="goal error (Chamfer distance or position error, m)")
    plan_cost: float | None = Field(description="planning cost of the latest plan, as MPPI scored it")
    iteration: int = Field(description="control steps that sent a command")
    step_latency_s: float | None = Field(description="median latency of the recent control steps")
    control_rate_hz: float = Field(description="commands per second recently")
    plan_rate_hz: float = Field(0.0, description="plans per second recently (at most one per snapshot)")
    snapshot_age_s: float | None = Field(description="age of the newest particle snapshot")
    snapshot_seq: int | None = Field(description="its sequence number")
    elapsed_s: float = Field(description="seconds since planning started (0 before)")
    counters: dict[str, int] = Field(description="planner events by kind (see controller.py)")
    faults: dict[str, int] = Field(description="faults by kind: holds and failed steps")
    cost_history: list[tuple[float, float]] = Field(description="(unix time, cost) per step for this goal")
    drift_m: float | None = Field(None, description="Chamfer distance (m) from the last one-step prediction to the "
                                  "snapshot that followed it")
    still_m: float | None = Field(None, description="the same for 'nothing moves' (the snapshot before)")


class Candidate(BaseModel):
    """One of the MPPI samples that scored best in the plan's last refinement iteration."""

    cost: float | None = Field(description="its planning cost (null when not finite)")
    path: list[list[list[float]]] = Field(description="(arms, H+1, 3) the tool's centre per arm, now and after "
                                          "each step, metres")


class PlanView(BaseModel):
    """A plan with everything the live view draws (``/plan``, ``/plan?iteration=I``)."""

    state: PlannerState
    iteration: int = Field(description="the planner's step count when this plan was sent")
    stamp: float = Field(description="unix time the plan was sent")
    goal_name: str = Field(description="the goal it planned for")
    cost: float | None = Field(description="planning cost of the plan")
    compute_s: float = Field(description="wall time MPPI took for it")
    snapshot_seq: int = Field(description="the snapshot it was planned from")
    actions: list[list[float]] = Field(description="(H, A) end-effector steps, metres per step")
    iteration_costs: list[float] = Field(description="best sample cost per MPPI refinement iteration")
    current: list[list[float]] = Field(description="(N, 3) the snapshot's particles, metres, base frame")
    material: list[int] = Field(description="(N,) material code per particle (common.messages MATERIALS)")
    object_id: list[int] = Field(description="(N,) object id per particle")
    tool: list[list[float]] = Field(description="(M, 3) the snapshot's tool points")
    tool_arm: list[int] = Field(description="(M,) arm index per tool point")
    predicted: list[list[float]] | None = Field(description="(N, 3) the particles the model predicts at the "
                                                "end of the plan")
    predicted_next: list[list[float]] | None = Field(description="(N, 3) the particles it predicts after the first "
                                                     "step, the one sent")
    goal: list[list[float]] | None = Field(description="(K, 3) the goal cloud; for a pose goal, the goal object's "
                                           "particles moved to the goal pose")
    plan_path: list[list[list[float]]] = Field(description="(arms, H+1, 3) the tool's centre per arm along the plan")
    candidates: list[Candidate] = Field(description="the best-scoring samples, best first")
    error_m: float | None = Field(description="goal error on the snapshot (m)")
    drift_m: float | None = Field(description="Chamfer distance (m) from the previous plan's one-step prediction to "
                                  "this snapshot: how far the model was off (null for a first plan)")
    still_m: float | None = Field(description="Chamfer distance (m) from the previous plan's snapshot to this one: "
                                  "what 'nothing moves' would have been off")
    drift_flagged: bool = Field(description="drift_m is over the planner's --drift-threshold")


class PlanSummary(BaseModel):
    """One entry of ``/plan/history``: enough to draw the timeline and pick a plan."""

    iteration: int
    stamp: float
    goal_name: str
    snapshot_seq: int
    cost: float | None
    error_m: float | None
    drift_m: float | None
    drift_flagged: bool


class SnapshotView(BaseModel):
    """The newest particle snapshot, as the live view draws it (``/snapshot``)."""

    seq: int
    stamp: float = Field(description="the sender's unix time")
    age_s: float = Field(description="how old it is here")
    points: list[list[float]] = Field(description="(N, 3) object particles, metres, base frame")
    material: list[int] = Field(description="(N,) material code per particle")
    object_id: list[int] = Field(description="(N,) object id per particle")
    objects: list[dict] = Field(description="id, name, material and present of each object")
    tool: list[list[float]] = Field(description="(M, 3) tool points")
    tool_arm: list[int] = Field(description="(M,) arm index per tool point")


# ---- builders --------------------------------------------------------------------------------
def finite(x: float | None) -> float | None:
    """``x`` as a float, or None when it is missing or not finite (JSON has no nan)."""
    return float(x) if x is not None and math.isfinite(x) else None


def _rows(x: np.ndarray | None) -> list | None:
    return None if x is None else np.asarray(x, dtype=float).round(5).tolist()


def goal_summary(goal: Goal | None) -> GoalSummary | None:
    """The goal as ``/status`` names it (None: no goal)."""
    if goal is None:
        return None
    kind = "area" if goal.area is not None else "cloud" if goal.points is not None else "pose"
    return GoalSummary(kind=kind, name=goal.name, tolerance=goal.tolerance,
                       yaw_tolerance=goal.yaw_tolerance, points=None if goal.points is None else len(goal.points))


def plan_view(plan: PlanRecord, drift_threshold: float) -> PlanView:
    """A sent plan with everything the live view draws (coordinates rounded to 10 um)."""
    candidates = [] if plan.candidates is None else [
        Candidate(cost=finite(float(c)), path=_rows(path)) for path, c in zip(plan.candidates, plan.candidate_costs)]
    return PlanView(
        state=plan.state, iteration=plan.iteration, stamp=plan.stamp, goal_name=plan.goal_name,
        cost=finite(plan.cost), compute_s=plan.compute_s, snapshot_seq=plan.snapshot_seq,
        actions=plan.actions.tolist(), iteration_costs=plan.iteration_costs, current=_rows(plan.current),
        material=np.asarray(plan.material, dtype=int).tolist(), object_id=np.asarray(plan.object_id, dtype=int).tolist(),
        tool=_rows(plan.tool), tool_arm=np.asarray(plan.tool_arm, dtype=int).tolist(),
        predicted=_rows(plan.predicted), predicted_next=_rows(plan.predicted_next), goal=_rows(plan.goal),
        plan_path=_rows(plan.plan_path), candidates=candidates, error_m=finite(plan.error_m),
        drift_m=finite(plan.drift_m), still_m=finite(plan.still_m),
        drift_flagged=bool(plan.drift_m > drift_threshold))


def plan_summary(plan: PlanRecord, drift_threshold: float) -> PlanSummary:
    """One ``/plan/history`` entry."""
    return PlanSummary(iteration=plan.iteration, stamp=plan.stamp, goal_name=plan.goal_name,
                       snapshot_seq=plan.snapshot_seq, cost=finite(plan.cost), error_m=finite(plan.error_m),
                       drift_m=finite(plan.drift_m), drift_flagged=bool(plan.drift_m > drift_threshold))

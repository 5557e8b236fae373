"""What the planner reports: the typed bodies of ``/status`` and ``/plan`` (and of the control
routes, which answer with the status).

The controller builds these from its state; the HTTP API declares them as ``response_model``, so
``/openapi.json`` names every field. A number that is not finite (no cost yet, a diverged
rollout) is reported as ``null``. The field names are what the live page
(``static/index.html``), ``pf status``/``pf goal`` and ``pf demo`` read: renaming one breaks them.

Shape legend: H horizon, A action width (3 per arm), N object particles, K goal points.
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, Field

#: the planner's states (``services.common.messages.PLANNER_STATES``); see ``controller.py``
PlannerState = Literal["idle", "planning", "holding", "reached", "failed", "stopped"]


class GoalSummary(BaseModel):
    """The current goal, without its cloud (``/plan`` carries that)."""

    kind: Literal["cloud", "pose"] = Field(description="a target cloud, or a target object pose")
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
    snapshot_age_s: float | None = Field(description="age of the newest particle snapshot")
    snapshot_seq: int | None = Field(description="its sequence number")
    elapsed_s: float = Field(description="seconds since planning started (0 before)")
    counters: dict[str, int] = Field(description="planner events by kind (see controller.py)")
    faults: dict[str, int] = Field(description="faults by kind: holds and failed steps")
    cost_history: list[tuple[float, float]] = Field(description="(unix time, cost) per step for this goal")


class PlanView(BaseModel):
    """The latest plan with the current, predicted and goal clouds (``/plan``)."""

    state: PlannerState
    iteration: int
    cost: float | None = Field(description="planning cost of the plan")
    compute_s: float = Field(description="wall time MPPI took for it")
    snapshot_seq: int = Field(description="the snapshot it was planned from")
    actions: list[list[float]] = Field(description="(H, A) end-effector steps, metres per step")
    iteration_costs: list[float] = Field(description="best sample cost per MPPI refinement iteration")
    current: list[list[float]] = Field(description="(N, 3) the snapshot's particles, metres, base frame")
    predicted: list[list[float]] | None = Field(description="(N, 3) the particles the model predicts at the "
                                                "end of the plan")
    goal: list[list[float]] | None = Field(description="(K, 3) the goal cloud (null for a pose goal)")

"""The plans the controller sent: each a ``PlanRecord``, the newest ``history`` of them kept for the
live view's scrubber and ``/plan/history`` (``schemas.plan_view`` and ``plan_summary`` turn one
into what the API reports).

Shape legend: H horizon, A action width (3 per arm), N object particles, M tool points, k candidates.
"""

from __future__ import annotations

import logging
import math
from collections import Counter, deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from services.common.messages import ParticleSnapshot, Plan
from services.planner.mppi import PlanResult

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class PlanRecord:
    """A plan that was sent, with what the live view draws of it.

    Attributes:
        actions: (H, A) the plan.
        cost: its planning cost.
        iteration_costs: best sample cost per MPPI refinement iteration.
        compute_s: wall time MPPI took for it.
        snapshot_seq: the snapshot it was planned from.
        current: (N, 3) that snapshot's particles; material, object_id: (N,) theirs.
        tool, tool_arm: (M, 3) the snapshot's tool points, (M,) their arm index.
        predicted: (N, 3) the particles predicted at the end of the plan (None: the dynamics
            returned costs only); predicted_next: after its first step.
        goal: (K, 3) the goal cloud (a pose goal's object moved to the goal pose).
        plan_path: (arms, H+1, 3) the tool's centre per arm along the plan.
        candidates: (k, arms, H+1, 3) the same for the best-scoring samples; candidate_costs (k,).
        iteration, stamp, goal_name, state: the step count and time it was sent, its goal, the state.
        error_m: goal error on the snapshot; drift_m, still_m: see ``drift.DriftMonitor``.
    """

    actions: np.ndarray
    cost: float
    iteration_costs: list[float]
    compute_s: float
    snapshot_seq: int
    current: np.ndarray
    predicted: np.ndarray | None
    material: np.ndarray | None = None
    object_id: np.ndarray | None = None
    tool: np.ndarray | None = None
    tool_arm: np.ndarray | None = None
    predicted_next: np.ndarray | None = None
    goal: np.ndarray | None = None
    plan_path: np.ndarray | None = None
    candidates: np.ndarray | None = None
    candidate_costs: np.ndarray | None = None
    iteration: int = 0
    stamp: float = 0.0
    goal_name: str = ""
    state: str = "planning"
    error_m: float = math.nan
    drift_m: float = math.nan
    still_m: float = math.nan

    @classmethod
    def of(cls, result: PlanResult, snap: ParticleSnapshot, **extra: Any) -> PlanRecord:
        predicted = result.predicted[0, -1].cpu().numpy() if result.predicted is not None else None
        predicted_next = result.predicted[0, 0].cpu().numpy() if result.predicted is not None else None
        return cls(actions=result.actions.cpu().numpy(), cost=result.plan_cost,
                   iteration_costs=result.iteration_costs, compute_s=result.compute_s,
                   snapshot_seq=int(snap.seq), current=np.asarray(snap.points), predicted=predicted,
                   predicted_next=predicted_next, material=np.asarray(snap.material),
                   object_id=np.asarray(snap.object_id), tool=np.asarray(snap.ee_points),
                   tool_arm=snap.ee_arm_or_zero, **extra)

    @classmethod
    def sent(cls, result: PlanResult, snap: ParticleSnapshot, n_arms: int, candidates: int,
             **extra: Any) -> PlanRecord:
        """The record of a plan sent from ``snap``: ``of`` plus the tool paths of the plan and of
        its ``candidates`` best samples."""
        paths, costs = best_candidates(result, snap, n_arms, candidates)
        plan_path = tool_centres(np.asarray(snap.ee_points), snap.ee_arm_or_zero,
                                 result.actions.cpu().numpy()[None], n_arms)[0]
        return cls.of(result, snap, plan_path=plan_path, candidates=paths, candidate_costs=costs, **extra)


def tool_centres(ee_points: np.ndarray, ee_arm: np.ndarray, actions: np.ndarray, n_arms: int) -> np.ndarray:
    """(B, arms, H+1, 3) each arm's tool centre now and after each step of (B, H, A) action sequences
    (an arm without tool points starts at the origin)."""
    b, h, _ = actions.shape
    start = np.zeros((n_arms, 3))
    for arm in range(n_arms):
        mine = ee_points[ee_arm == arm]
        if len(mine):
            start[arm] = mine.mean(axis=0)
    steps = actions.reshape(b, h, n_arms, 3).transpose(0, 2, 1, 3).cumsum(axis=2)  # (B, arms, H, 3)
    return np.concatenate([np.broadcast_to(start[None, :, None], (b, n_arms, 1, 3)), start[None, :, None] + steps],
                          axis=2)


def best_candidates(result: PlanResult, snap: ParticleSnapshot, n_arms: int, k: int) -> tuple[np.ndarray, np.ndarray]:
    """The tool paths (k, arms, H+1, 3) and costs (k,) of the ``k`` best samples of the last iteration."""
    costs = result.costs.detach().cpu().numpy()
    k = min(k, int(np.isfinite(costs).sum()))
    best = np.argsort(np.where(np.isfinite(costs), costs, np.inf), kind="stable")[:k]
    paths = tool_centres(np.asarray(snap.ee_points), snap.ee_arm_or_zero,
                         result.samples.detach().cpu().numpy()[best], n_arms)
    return paths, costs[best]


class PlanHistory:
    """The newest ``size`` plans sent, oldest first; not locked (the controller's lock guards it)."""

    def __init__(self, size: int) -> None:
        self._plans: deque[PlanRecord] = deque(maxlen=size)
        self.last: PlanRecord | None = None

    def append(self, plan: PlanRecord) -> None:
        self.last = plan
        self._plans.append(plan)

    def at(self, iteration: int | None) -> PlanRecord | None:
        """The newest plan (``iteration`` None) or the one sent at step ``iteration`` while kept."""
        if iteration is None:
            return self.last
        return next((p for p in reversed(self._plans) if p.iteration == iteration), None)

    def __iter__(self):
        return iter(list(self._plans))

    def __getitem__(self, i: int) -> PlanRecord:
        return self._plans[i]

    def __len__(self) -> int:
        return len(self._plans)


class PlanPublisher:
    """Each plan sent (and the last one again when the goal ends) as a ``Plan`` message, numbered."""

    def __init__(self, scene: str, model: str, publish: Callable[[Plan], None], counters: Counter[str]) -> None:
        self.scene, self.model, self.put, self.counters = scene, model, publish, counters
        self._seq = 0

    def publish(self, plan: PlanRecord | None, state: str, iteration: int) -> None:
        """Publish ``plan`` as the planner in ``state`` after ``iteration`` commands (none: nothing)."""
        if plan is None:
            return
        self._seq += 1
        msg = Plan(seq=self._seq, scene=self.scene, model=self.model, state=str(state),
                   actions=plan.actions.astype(np.float32), cost=float(plan.cost), iteration=iteration,
                   snapshot_seq=plan.snapshot_seq,
                   predicted=None if plan.predicted is None else plan.predicted.astype(np.float32))
        try:
            self.put(msg)
            self.counters["plans_published"] += 1
        except Exception as exc:
            self.counters["plan_publish_failed"] += 1
            log.debug("publishing the plan failed: %r", exc)

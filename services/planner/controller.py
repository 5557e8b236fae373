"""The closed loop: each control period, newest snapshot -> MPPI plan -> first action -> Plan.

States (``messages.PlannerState``): ``idle`` (no goal or not started), ``planning``,
``holding`` (planning wanted but the world model or the robot bridge is gone, or the snapshot is
stale: nothing is sent; it resumes by itself), ``reached`` (within the goal tolerance),
``failed`` (timeout, ``max_steps`` commands without reaching it, a goal that cannot be planned
for, or a diverging goal), ``stopped`` (by request).

**Two bounds on a goal**: ``timeout`` (seconds of planning) and ``max_steps`` (commands sent towards
the goal; 0: none). Only the second is the same on a fast and a loaded machine, since the world
stands still while the planner thinks (rule 2 below): with it, how far a goal gets does not
depend on how long a planning step takes, and ``timeout`` is a safety net above it.

**Diverging goals give up**: when the goal error has been more than ``give_up_growth`` times its
best so far (for this goal; never less than the goal's tolerance) for ``give_up_steps`` planned
steps in a row, the planner finishes ``failed`` with a reason saying so (``gave_up_diverging``),
instead of pushing the object further away until the timeout.

The timing rules of the loop (each a counter in ``status().counters`` when it acts):

1. **One command per control period**: a command is an end-effector step the bridge executes
   over one ``control_period``; ``run`` calls ``step`` on that schedule and a step that overruns
   starts the next at once (``overruns``), never two commands to catch up.
2. **Settled world**: a command is only computed from a snapshot that arrived at least
   ``settle_time`` after the previous command was sent (the step's period plus the simulator's
   or camera's and perception's latency), so the world it was planned for is the world the arm
   stands in when it is sent: the arm is idle while the planner thinks, however long that takes
   on a loaded machine (``unsettled_snapshot``: a step that waited for such a snapshot).
3. **Fresh snapshot**: its age (since it arrived here) must be under ``snapshot_max_age`` both
   before planning (else ``holding``, ``hold_stale_snapshot``) and right before the command is
   sent, planning time included (else the plan is dropped, ``stale_plan_dropped``); a command is
   only ever computed from a snapshot newer than the one behind the previous command
   (``no_new_snapshot``), a plan at most once from one snapshot, also when it was not sent
   (``already_planned``: a fast step plans at the camera's rate, not the loop's), and from one
   that has tool points for every arm (a snapshot without
   them, as perception publishes while the bridge's state is missing, holds: ``hold_no_tool``).
4. **Whole steps only**: with several arms, a step some arm refused or did not acknowledge is
   not left half-applied: every arm is told to stop (``partial_command_stopped``).
5. The bridge's watchdog (``pf robot-bridge --watchdog-period``) holds an arm that got no command
   for longer than its period; an end-effector step is over within one control period, so a slow
   planning step makes the watchdog hold an arm that already stands still, never cut a step.

Logging: state changes are logged at INFO, except between ``planning`` and ``holding``; every
period spent holding, and every step that raised, is a fault counted by kind and logged once,
then at 10, 100, ... (``FaultCounter``; an exception's traceback only the first time of its type),
so a peer that stays away costs two log lines in ten periods, not one per period.

**One step is a chain of guards** (``Controller.step``): each looks at what the step knows so far
and either lets it proceed or ends it with a ``Verdict``: ``Hold`` (wait for a peer; the state
becomes ``holding``), ``Skip`` (nothing to do this period, a counter says why) or ``Finish``
(``reached`` or ``failed``). What a step learns on its way (snapshot, state, cost, plan) is a
``StepContext``. The goal's own bookkeeping lives beside it: ``GoalProgress`` (``progress.py``:
errors, costs, divergence), ``DriftMonitor`` (``drift.py``), ``PlanHistory`` (``history.py``),
and the views of them are built in ``schemas.py``. MPPI is handed the goal's cost on each call.

Everything the loop touches is injected (snapshot source, dynamics, robot link, plan publisher),
so it runs the same with Zenoh or in-memory fakes. What it reports is typed: ``status()`` is a
``PlannerStatus`` and ``plan_view()`` a ``PlanView`` (``schemas.py``), the bodies of ``/status``
and ``/plan``; the latest plan is kept as a ``PlanRecord``.

Shape legend: H horizon, A action width (3 per arm), N object particles.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import Counter
from collections.abc import Callable
from typing import Any

import numpy as np

from services.common.logs import FaultCounter
from services.common.messages import Goal, ParticleSnapshot, Plan, PlannerState
from services.planner.config import ControllerConfig, CostConfig
from services.planner.costs import PlanningCost, goal_cost
from services.planner.drift import DriftMonitor
from services.planner.dynamics import Dynamics, ModelUnavailable
from services.planner.history import PlanHistory, PlanPublisher, PlanRecord
from services.planner.mppi import MPPI, MPPIConfig
from services.planner.progress import GoalProgress
from services.planner.schemas import PlannerStatus, PlanSummary, PlanView, finite, goal_summary, plan_summary, plan_view
from services.planner.state import PlanState
from services.planner.step import (Finish, Hold, ModelHealth, Skip, SnapshotRules, StepContext, StepTiming,
                                   Verdict, run_periodically, send_whole)

log = logging.getLogger(__name__)

ACTIVE = (PlannerState.PLANNING, PlannerState.HOLDING)


class GoalCosts:
    """The cost of the current goal, built once per goal against the first state planned from."""

    def __init__(self, config: CostConfig, dynamics: Dynamics, lock: threading.RLock, mppi: MPPIConfig) -> None:
        self.config, self.dynamics, self._lock = config, dynamics, lock
        self._horizon = mppi.horizon
        self._max_step = float(max(abs(v) for v in np.atleast_1d(mppi.action_high)))
        self._cost: PlanningCost | None = None
        self._goal: Goal | None = None

    def forget(self) -> None:
        """Build the next cost afresh (a new goal, or a restart: against the next snapshot)."""
        with self._lock:
            self._cost = self._goal = None

    def cost(self, goal: Goal, state: PlanState, current: Callable[[], Goal | None]) -> PlanningCost:
        """The cost for ``goal`` (built against ``state`` the first time; ValueError: it cannot be)."""
        with self._lock:
            cost = self._cost if self._goal is goal else None
        if cost is None:
            cost = goal_cost(self.config, goal, reference=state)
            with self._lock:
                if current() is goal:  # a goal set from another thread meanwhile resets this
                    self._cost, self._goal = cost, goal
            if self.dynamics.remote_costs:  # a rollout service that computes the task cost
                self.dynamics.set_remote_task(cost.remote_task())
        return cost

    def proposals(self, cost: PlanningCost, state: PlanState):
        """The re-approach paths (E, H, A) MPPI weighs beside its samples (``reapproach``), or None."""
        if not self.config.reapproach:
            return None
        return cost.proposals(state, self._horizon, self._max_step, self.config.reapproach_clearance)


class Controller:
    """The planner's state machine and control step.

    Args:
        config: a ``ControllerConfig``.
        mppi_config: MPPI settings (action_dim = 3 per arm).
        cost_config: cost settings.
        dynamics: the world model (``Dynamics``: ``dynamics(PlanState, actions (B, H, A)) -> (B, T, N, 3)``).
        snapshots: ``() -> (ParticleSnapshot | None, age_s)``, the newest snapshot.
        robot: ``send(action (A,)) -> acks``, ``present() -> (bool, reason)``, ``stop()``.
        publish: ``publish(Plan)``.
    """

    def __init__(self, config: ControllerConfig, mppi_config: MPPIConfig, cost_config: CostConfig,
                 dynamics: Dynamics, snapshots: Callable[[], tuple[ParticleSnapshot | None, float]],
                 robot: Any, publish: Callable[[Plan], None] = lambda plan: None) -> None:
        if mppi_config.action_dim != 3 * len(config.arms):
            raise ValueError(f"MPPIConfig.action_dim {mppi_config.action_dim} != 3 x {len(config.arms)} arms")
        self.config, self.cost_config = config, cost_config
        self.dynamics, self.snapshots, self.robot, self.publish = dynamics, snapshots, robot, publish
        self._lock = threading.RLock()
        self._mppi = MPPI(dynamics, None, mppi_config)  # handed the goal's cost on each call
        self.state, self.reason = PlannerState.IDLE, "no goal"
        self.goal: Goal | None = None
        self.counters: Counter[str] = Counter()
        self.faults = FaultCounter(log)  # failed steps by kind: what the log says about them
        self.costs = GoalCosts(cost_config, dynamics, self._lock, mppi_config)
        self.progress = GoalProgress(config.give_up_growth, config.give_up_steps, config.history)
        self.drift = DriftMonitor(config.drift_threshold, self.counters, self._lock)
        self.plans, self.model = PlanHistory(config.history), ModelHealth(self._lock)
        self.timing = StepTiming(config.settle_time)
        self.snapshot_rules = SnapshotRules(lambda: self.snapshots(), config.snapshot_max_age, config.arms, self.counters, self.model)
        self.iteration, self._started = 0, 0.0
        self.publisher = PlanPublisher(config.scene, config.model, publish, self.counters)

    @property
    def last_plan(self) -> PlanRecord | None:
        return self.plans.last

    @property
    def error_m(self) -> float:
        return self.progress.error_m

    # ---- commands (any thread) --------------------------------------------------------------
    def set_goal(self, goal: Goal) -> None:
        """Take a new goal; a running plan continues towards it, otherwise the planner waits."""
        with self._lock:
            self.goal = goal
            self.costs.forget()  # built against the next snapshot
            self._mppi.reset()
            self.progress.new_goal()
            if self.state not in ACTIVE:
                self._set_state(PlannerState.IDLE, "goal set; waiting for start")
            self.counters["goals"] += 1

    def start(self) -> None:
        """Start (or restart) planning towards the goal. Raises ValueError without a goal."""
        with self._lock:
            if self.goal is None:
                raise ValueError("no goal: set one first")
            self.costs.forget()
            self._mppi.reset()
            self.progress.restart()
            self._started = time.monotonic()
            self.timing.restart()
            self._set_state(PlannerState.PLANNING, "started")

    def stop(self) -> None:
        """Stop planning and ask the bridge to stop the arm(s)."""
        with self._lock:
            was_active = self.state in ACTIVE
            self._set_state(PlannerState.STOPPED, "stop requested")
        if was_active:
            self.robot.stop()

    # ---- the state machine -----------------------------------------------------------------
    def _set_state(self, state: PlannerState, reason: str) -> None:
        state = PlannerState(state)
        if state != self.state:
            # a hold is logged by the fault counter; its flapping with planning would flood the log
            level = logging.DEBUG if {state, self.state} == set(ACTIVE) else logging.INFO
            log.log(level, "planner %s -> %s (%s)", self.state, state, reason)
            self.counters[f"entered_{state}"] += 1
        self.state, self.reason = state, reason

    def _apply(self, verdict: Hold | Skip | Finish) -> None:
        """End a step as a guard decided."""
        if isinstance(verdict, Skip):
            self.counters[verdict.counter] += 1
        elif isinstance(verdict, Hold):
            self._hold(verdict.reason, verdict.kind)
        else:
            if verdict.counter:
                self.counters[verdict.counter] += 1
            with self._lock:
                self._set_state(verdict.state, verdict.reason)
            self._publish_plan()

    def _hold(self, reason: str, kind: str) -> None:
        with self._lock:
            if self.state in ACTIVE:
                if self.state != PlannerState.HOLDING:  # count holds, not the periods spent holding
                    self.counters[f"hold_{kind}"] += 1
                self.counters["held_periods"] += 1
                self._set_state(PlannerState.HOLDING, reason)
                self._mppi.reset()  # the warm start is stale after a hold
                self.faults.count(f"hold_{kind}", reason)

    def model_fault(self, within: float) -> tuple[str, str, float] | None:
        """The newest failure of planning with the world model at most ``within`` s old, if no plan
        has come back in time since: ``(code, detail, age_s)`` (``ModelHealth.fault``) or None."""
        return self.model.fault(within)

    # ---- the control step (loop thread) ------------------------------------------------------
    def step(self) -> None:
        """One control period's work: the guards in order, until one ends the step; never raises
        for a missing peer (holds instead)."""
        with self._lock:
            if self.state not in ACTIVE:
                return
            ctx = StepContext(goal=self.goal, started=self._started, t0=time.monotonic())
        rules, timing = self.snapshot_rules, self.timing
        for guard in (self._within_timeout, rules.fresh, timing.settled, timing.new_snapshot, timing.unplanned,
                      self._robot_present, rules.tools_seen, self._goal_measured, self._goal_open, self._planned,
                      rules.plan_still_fresh, timing.kept, self._sent):
            verdict = guard(ctx)
            if verdict is not None:
                self._apply(verdict)
                return
        self._record(ctx)
        self._publish_plan()

    def _within_timeout(self, ctx: StepContext) -> Verdict:
        late = ctx.t0 - ctx.started > self.config.timeout
        return Finish(PlannerState.FAILED, f"timeout after {self.config.timeout:.0f} s") if late else None

    def _robot_present(self, ctx: StepContext) -> Verdict:
        present, why = self.robot.present()
        return None if present else Hold(f"robot bridge: {why}", "robot")

    def _goal_measured(self, ctx: StepContext) -> Verdict:
        ctx.state = state = PlanState.from_snapshot(ctx.snap)
        ctx.drift, ctx.still = self.drift.measure(self.plans.last, state)
        goal = ctx.goal
        try:
            ctx.cost = self.costs.cost(goal, state, lambda: self.goal)
            reached, ctx.error = ctx.cost.reached(state, goal.tolerance, goal.yaw_tolerance)
            current = float(ctx.cost.task(state, state.points[None])[0])
        except ValueError as exc:
            return Finish(PlannerState.FAILED, f"goal cannot be planned for: {exc}")
        with self._lock:
            self.progress.observe(ctx.error, current)
        if reached:
            return Finish(PlannerState.REACHED, f"error {ctx.error:.4f} <= tolerance {goal.tolerance:.4f}")
        return None

    def _goal_open(self, ctx: StepContext) -> Verdict:
        sent, bound, goal = self.progress.commands, self.config.max_steps, ctx.goal
        if bound and sent >= bound:
            return Finish(PlannerState.FAILED, f"not reached after {sent} commands (--max-steps {bound}; error "
                          f"{ctx.error:.4f}, tolerance {goal.tolerance:.4f})", "gave_up_steps")
        with self._lock:
            diverging = self.progress.diverging(ctx.error, goal.tolerance)
        return Finish(PlannerState.FAILED, diverging, "gave_up_diverging") if diverging else None

    def _planned(self, ctx: StepContext) -> Verdict:
        try:
            proposals = self.costs.proposals(ctx.cost, ctx.state)
            self.counters["reapproach_proposed"] += proposals is not None
            ctx.result = self._mppi.command(ctx.state, cost=ctx.cost, proposals=proposals)
            self.timing.planned(ctx)
            self.counters["plans"] += 1
        except ModelUnavailable as exc:
            self.model.outcome(exc.code, str(exc))
            return Hold(f"world model {self.config.model}: {exc}", "model")
        except ValueError as exc:  # the model refuses this scene (e.g. unknown material)
            return Finish(PlannerState.FAILED, f"world model refused the scene: {exc}")
        return None

    def _sent(self, ctx: StepContext) -> Verdict:
        return send_whole(self.robot, ctx, len(self.config.arms), self.timing, self.counters)

    def _record(self, ctx: StepContext) -> None:
        """A command went out: count it, resume from a hold, keep the plan."""
        with self._lock:
            self.timing.commanded(ctx)
            self.iteration += 1
            self.progress.commands += 1
            self.counters["commands_sent"] += 1
            if ctx.rejected:
                self.counters["commands_rejected"] += 1
                self.reason = f"bridge rejected: {ctx.rejected}"
            elif self.state == PlannerState.HOLDING:
                self._set_state(PlannerState.PLANNING, "resumed")
            else:
                self.reason = "planning"
            self.plans.append(PlanRecord.sent(
                ctx.result, ctx.snap, len(self.config.arms), self.config.candidates,
                goal=ctx.cost.goal_cloud(ctx.state).cpu().numpy(), iteration=self.iteration, stamp=time.time(),
                goal_name=ctx.goal.name, state=self.state.value, error_m=ctx.error, drift_m=ctx.drift,
                still_m=ctx.still))

    def _publish_plan(self) -> None:
        with self._lock:
            plan, state, iteration = self.plans.last, self.state, self.iteration
        self.publisher.publish(plan, state, iteration)

    def run(self, stop: threading.Event) -> None:
        """Run ``step`` every control period until ``stop`` is set (``step.run_periodically``)."""
        run_periodically(self.step, self.config.control_period, stop, self.counters, self.faults, self._step_failed)

    def _step_failed(self, exc: Exception) -> None:
        with self._lock:
            self.reason = f"control step failed: {type(exc).__name__}: {exc}"

    # ---- read side (HTTP) ----------------------------------------------------------------------
    def status(self) -> PlannerStatus:
        """Everything /status reports."""
        with self._lock:
            snap, age = self.snapshots()
            progress, last = self.progress, self.plans.last
            return PlannerStatus(
                state=self.state.value, reason=self.reason, scene=self.config.scene, model=self.config.model,
                arms=list(self.config.arms), goal=goal_summary(self.goal),
                cost=finite(progress.current_cost), best_cost=finite(progress.best_cost),
                error_m=finite(progress.error_m), plan_cost=None if last is None else finite(last.cost),
                iteration=self.iteration, step_latency_s=self.timing.latency(), control_rate_hz=self.timing.rate(),
                plan_rate_hz=self.timing.plan_rate(),
                snapshot_age_s=finite(age), snapshot_seq=None if snap is None else int(snap.seq),
                elapsed_s=time.monotonic() - self._started if self._started else 0.0,
                counters=dict(self.counters), faults=self.faults.snapshot(), cost_history=list(progress.cost_history),
                drift_m=finite(self.drift.drift_m), still_m=finite(self.drift.still_m))

    def plan_view(self, iteration: int | None = None) -> PlanView | None:
        """The latest plan (or the one sent at step ``iteration``, while it is in the history) with
        everything the live view draws; None when there is none."""
        with self._lock:
            plan = self.plans.at(iteration)
        if plan is None:
            return None
        view = plan_view(plan, self.config.drift_threshold)
        if iteration is None:
            view.state = self.state.value  # the latest plan reports the planner's state now
        return view

    def plan_history(self) -> list[PlanSummary]:
        """One summary per plan in the history, oldest first."""
        with self._lock:
            plans = list(self.plans)
        return [plan_summary(p, self.config.drift_threshold) for p in plans]

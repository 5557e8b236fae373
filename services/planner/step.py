"""The pieces one control step is made of (``Controller.step`` chains them): what a guard decides
(``Hold``, ``Skip``, ``Finish``, or None to proceed), what the step has learnt so far
(``StepContext``), the loop's timing (``StepTiming``: settled and new snapshots, latency, rate),
the world model's health as planning sees it (``ModelHealth``) and the whole-step rule of
sending (``send_whole``).
"""

from __future__ import annotations

import math
import statistics
import threading
import time
import traceback
from collections.abc import Callable
from collections import Counter, deque
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, NamedTuple

import numpy as np

from services.common.logs import FaultCounter
from services.common.messages import Goal, ParticleSnapshot, PlannerState
from services.planner.mppi import PlanResult
from services.planner.robot import RobotUnavailable
from services.planner.state import PlanState

if TYPE_CHECKING:
    from services.planner.costs import PlanningCost


class Hold(NamedTuple):
    """Wait for a peer (state ``holding``, counted as ``hold_<kind>``)."""

    reason: str
    kind: str


class Skip(NamedTuple):
    """Nothing to do this period (counted as ``counter``)."""

    counter: str


class Finish(NamedTuple):
    """The goal is over: ``reached`` or ``failed`` (counted as ``counter`` when one is given)."""

    state: PlannerState
    reason: str
    counter: str = ""


Verdict = Hold | Skip | Finish | None  # None: proceed to the next guard


@dataclass
class StepContext:
    """What one control step has learnt so far, guard by guard."""

    goal: Goal
    started: float  # monotonic time planning started
    t0: float  # monotonic time this step started
    snap: ParticleSnapshot | None = None
    age: float = math.inf  # the snapshot's age when it was read
    arrived: float = 0.0  # monotonic time it reached us: its age at any later time is now - arrived
    state: PlanState | None = None
    cost: PlanningCost | None = None
    error: float = math.nan
    drift: float = math.nan
    still: float = math.nan
    result: PlanResult | None = None
    rejected: str = ""  # the first refusal's reason when some arm refused the command


class StepTiming:
    """When commands went out and from which snapshot: the settled-world and new-snapshot rules,
    and the step latency and command rate ``/status`` reports."""

    def __init__(self, settle_time: float) -> None:
        self.settle_time = settle_time
        self.last_send: float | None = None  # monotonic time the previous command went out
        self.last_seq = -1  # the snapshot behind the previous command
        self.last_planned = -1  # the snapshot the previous plan was computed from
        self._latency: deque[float] = deque(maxlen=50)
        self._sent_at: deque[float] = deque(maxlen=50)
        self._planned_at: deque[float] = deque(maxlen=50)

    def restart(self) -> None:
        self.last_send = None
        self.last_planned = -1

    def settled(self, ctx: StepContext) -> Verdict:
        """Rule 2: only a snapshot that arrived ``settle_time`` after the last command."""
        if self.last_send is not None and ctx.t0 - ctx.age < self.last_send + self.settle_time:
            return Skip("unsettled_snapshot")  # arrived before the last step's outcome could show
        return None

    def new_snapshot(self, ctx: StepContext) -> Verdict:
        """Rule 3: never twice from the same snapshot."""
        return Skip("no_new_snapshot") if ctx.snap.seq == self.last_seq else None

    def unplanned(self, ctx: StepContext) -> Verdict:
        """The camera's rate: at most one plan per snapshot, also where the last plan was not sent
        (the bridge was away): a fast step waits for the next snapshot rather than plan again."""
        return Skip("already_planned") if ctx.snap.seq == self.last_planned else None

    def planned(self, ctx: StepContext) -> None:
        """A plan was computed from ``ctx``'s snapshot (the plan rate)."""
        self._planned_at.append(time.monotonic())

    def kept(self, ctx: StepContext) -> Verdict:
        """The plan passed the last freshness check: its snapshot is spent. (A plan dropped as too
        late leaves it plannable: where no newer one came, as in a world that waits for the
        planner, planning it again is the only way on.)"""
        self.last_planned = ctx.snap.seq
        return None

    def sent(self) -> None:
        self.last_send = time.monotonic()

    def commanded(self, ctx: StepContext) -> None:
        """A command went out for ``ctx``'s snapshot."""
        self.last_seq = ctx.snap.seq
        self._latency.append(time.monotonic() - ctx.t0)
        self._sent_at.append(time.monotonic())

    def latency(self) -> float | None:
        """Median latency (s) of the recent steps that sent a command."""
        return statistics.median(self._latency) if self._latency else None

    def rate(self) -> float:
        """Commands per second recently."""
        return _rate(self._sent_at)

    def plan_rate(self) -> float:
        """Plans per second recently (at most the snapshots' rate)."""
        return _rate(self._planned_at)


def _rate(stamps: deque[float]) -> float:
    """Events per second over the monotonic ``stamps`` (0 with fewer than three)."""
    times = list(stamps)
    return (len(times) - 1) / (times[-1] - times[0]) if len(times) > 2 and times[-1] > times[0] else 0.0


def arms_without_tool(snap: ParticleSnapshot, n_arms: int) -> list[int]:
    """Indices of the arms ``0..n_arms-1`` that have no tool point in ``snap``."""
    present = set(np.unique(snap.ee_arm_or_zero).tolist()) if len(snap.ee_points) else set()
    return [i for i in range(n_arms) if i not in present]


class SnapshotRules:
    """Rule 3: plan only from a fresh snapshot with tool points for every arm, and send only while
    it is still fresh.

    Args:
        snapshots: ``() -> (ParticleSnapshot | None, age_s)``, the newest snapshot.
        max_age: ``snapshot_max_age`` (s).
        arms: the arms' names, in action order.
        counters: the controller's event counters.
        model: where a plan that came back too late is noted (``too_slow``).
    """

    def __init__(self, snapshots: Callable[[], tuple[ParticleSnapshot | None, float]], max_age: float,
                 arms: tuple[str, ...], counters: Counter[str], model: ModelHealth) -> None:
        self.snapshots, self.max_age, self.arms, self.counters, self.model = snapshots, max_age, arms, counters, model

    def fresh(self, ctx: StepContext) -> Verdict:
        """Read the newest snapshot into ``ctx``; hold when there is none or it is too old."""
        ctx.snap, ctx.age = self.snapshots()
        ctx.arrived = time.monotonic() - ctx.age
        if ctx.snap is None or ctx.age > self.max_age:
            return Hold(f"snapshot stale ({ctx.age:.2f} s old, bound {self.max_age:g} s)" if ctx.snap
                        else "no snapshot", "stale_snapshot")
        return None

    def tools_seen(self, ctx: StepContext) -> Verdict:
        missing = arms_without_tool(ctx.snap, len(self.arms))
        if missing:  # nothing to push with: the snapshot's source has no pose for these arms
            arms = ", ".join(self.arms[i] for i in missing)
            return Hold(f"snapshot {ctx.snap.seq} has no tool points for arm {arms} (is the bridge's state "
                        "reaching perception?)", "no_tool")
        return None

    def plan_still_fresh(self, ctx: StepContext) -> Verdict:
        """Planning took time: the last check before sending (a late plan is dropped)."""
        age_now = time.monotonic() - ctx.arrived
        if age_now > self.max_age:
            why = (f"plan dropped: its snapshot {ctx.snap.seq} is {age_now:.2f} s old (bound {self.max_age:g} s) "
                   f"after {time.monotonic() - ctx.t0:.2f} s of planning")
            self.counters["stale_plan_dropped"] += 1
            self.model.outcome("too_slow", why)
            return Hold(why, "stale_plan")
        self.model.outcome()
        return None


class ModelHealth:
    """The newest failure of planning with the world model, until a plan comes back in time."""

    def __init__(self, lock: threading.RLock) -> None:
        self._lock = lock
        self._fault: tuple[float, str, str] | None = None  # (monotonic time, code, detail)

    def outcome(self, code: str = "", detail: str = "") -> None:
        """A rollout's outcome: a failure's ``code`` and ``detail``, or none (it came back in time)."""
        with self._lock:
            self._fault = (time.monotonic(), code, detail) if code else None

    def fault(self, within: float) -> tuple[str, str, float] | None:
        """The newest failure of planning with the world model, if no plan has come back in time since.

        Args:
            within: only a failure at most this many seconds old counts.

        Returns:
            ``(code, detail, age_s)``: code is the rollout's (``no_reply``, ``overloaded``,
            ``not_ready``, ...) or ``too_slow`` (a plan that came back after its snapshot passed
            ``snapshot_max_age``); None when there is none.
        """
        with self._lock:
            fault = self._fault
        if fault is None or time.monotonic() - fault[0] > within:
            return None
        return fault[1], fault[2], time.monotonic() - fault[0]


def send_whole(robot: Any, ctx: StepContext, n_arms: int, timing: StepTiming, counters: Counter[str]) -> Verdict:
    """Send the plan's first action; rule 4: a step some arm refused or did not acknowledge is not
    left half-applied, every arm is told to stop. ``ctx.rejected`` says a refusal."""
    try:
        acks = robot.send(ctx.result.action.cpu().numpy())
    except RobotUnavailable as exc:
        timing.sent()  # some arm may have taken its part before the failure
        if n_arms > 1:
            counters["partial_command_stopped"] += 1
            robot.stop()
        return Hold(f"robot bridge: {exc}", "robot")
    timing.sent()
    rejected = [a.reason for a in acks if not a.accepted]
    if rejected and len(rejected) < len(acks):  # some arms took their step, others did not
        counters["partial_command_stopped"] += 1
        robot.stop()
    ctx.rejected = rejected[0] if rejected else ""
    return None


def run_periodically(step: Callable[[], None], period: float, stop: threading.Event, counters: Counter[str],
                     faults: FaultCounter, failed: Callable[[Exception], None]) -> None:
    """Rule 1: run ``step`` every ``period`` seconds until ``stop`` is set, on a drift-free schedule;
    a step that overruns starts the next at once (``overruns``), never two to catch up. A step
    that raises is counted (``step_error``), logged by ``faults`` (its traceback the first time
    of its type) and handed to ``failed``; the loop goes on."""
    next_t = time.monotonic()
    while not stop.is_set():
        try:
            step()
        except Exception as exc:  # a bug in one step must not end the loop
            counters["step_error"] += 1
            kind = f"step_error:{type(exc).__name__}"
            first = faults[kind] == 0  # only this loop thread counts step errors
            detail = "".join(traceback.format_exception(exc)).rstrip() if first else repr(exc)
            faults.count(kind, f"control step failed: {detail}")
            failed(exc)
        next_t += period
        delay = next_t - time.monotonic()
        if delay < 0:  # overran: start the next period now, do not try to catch up
            counters["overruns"] += 1
            next_t = time.monotonic()
            delay = 0.0
        stop.wait(delay)

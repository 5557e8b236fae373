"""How the planner's current goal is going: its error and cost on each snapshot, the best so far,
the commands sent towards it, and when it diverges (``Controller`` gives up then).

**Diverging goals give up**: when the goal error has been more than ``give_up_growth`` times its
best so far (for this goal; never less than the goal's tolerance) for ``give_up_steps`` planned
steps in a row, the goal is diverging (``reason`` says why), instead of pushing the object
further away until the timeout.
"""

from __future__ import annotations

import math
import time
from collections import deque


class GoalProgress:
    """Errors, costs and commands of one goal; not locked (the controller's lock guards it).

    Args:
        give_up_growth: factor over the best error that counts as diverging (> 1).
        give_up_steps: diverging steps in a row that give up (0: never).
        history: (unix time, cost) pairs kept for ``/status``.
    """

    def __init__(self, give_up_growth: float, give_up_steps: int, history: int) -> None:
        self.growth, self.steps = give_up_growth, give_up_steps
        self.error_m = self.current_cost = math.nan
        self.cost_history: deque[tuple[float, float]] = deque(maxlen=history)
        self.new_goal()

    def new_goal(self) -> None:
        """A new goal: its costs, best error and commands start over."""
        self.best_cost = math.nan
        self.cost_history.clear()
        self.restart()

    def restart(self) -> None:
        """Planning (re)starts towards the same goal: divergence and the command count start over."""
        self.best_error_m = math.nan
        self._diverging = 0  # planned steps in a row with the error over growth x its best
        self.commands = 0

    def observe(self, error: float, cost: float) -> None:
        """The goal error (m) and task cost of the newest snapshot."""
        self.error_m, self.current_cost = error, cost
        self.best_cost = cost if math.isnan(self.best_cost) else min(self.best_cost, cost)
        self.cost_history.append((time.time(), cost))

    def diverging(self, error: float, tolerance: float) -> str:
        """Track the goal error of one planned step; the reason to give up when it diverges, else ''.

        The error diverges when it stays over ``give_up_growth`` times its best so far (at least
        the tolerance, so wobbling near the goal while the yaw still turns is not divergence) for
        ``give_up_steps`` steps in a row.
        """
        if not self.steps or not math.isfinite(error):
            return ""
        self.best_error_m = error if math.isnan(self.best_error_m) else min(self.best_error_m, error)
        floor = max(self.best_error_m, tolerance)
        self._diverging = self._diverging + 1 if error > self.growth * floor else 0
        if self._diverging < self.steps:
            return ""
        return (f"diverging: goal error {error * 100:.1f} cm has been over {self.growth:g} x its best "
                f"{self.best_error_m * 100:.1f} cm for {self.steps} steps; giving up (--give-up-growth, --give-up-steps)")

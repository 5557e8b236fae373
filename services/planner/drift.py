"""How far the world model's one-step predictions land from what is then seen (the live view's
drift indicator): each plan predicts the particles after its first step; the next snapshot says
where they went.
"""

from __future__ import annotations

import logging
import math
import threading
from collections import Counter

import numpy as np
import torch

from services.common.geometry import chamfer_hausdorff
from services.planner.history import PlanRecord
from services.planner.state import PlanState

log = logging.getLogger(__name__)

#: one-step predictions over the drift threshold in a row that make a warning
DRIFT_STREAK = 5


class DriftMonitor:
    """The drift of the last plan's one-step prediction, counted when over ``threshold`` (m).

    Args:
        threshold: Chamfer distance (m) over which a prediction is flagged (``drift_flagged``).
        counters: the controller's event counters.
        lock: the controller's lock, held while the shared numbers change.
    """

    def __init__(self, threshold: float, counters: Counter[str], lock: threading.RLock) -> None:
        self.threshold, self.counters, self._lock = threshold, counters, lock
        self.drift_m = self.still_m = math.nan
        self._streak = 0

    def flagged(self, drift_m: float) -> bool:
        return bool(drift_m > self.threshold)

    def measure(self, plan: PlanRecord | None, state: PlanState) -> tuple[float, float]:
        """How far ``plan``'s one-step prediction was from ``state`` (a newer snapshot), and how
        far 'nothing moves' was: Chamfer distances in metres (nan when there is nothing to
        compare). ``DRIFT_STREAK`` flagged ones in a row are a warning in the log."""
        if plan is None or plan.predicted_next is None or state.seq <= plan.snapshot_seq or not len(state.points):
            return math.nan, math.nan
        seen = state.points[None]
        cd, _ = chamfer_hausdorff(torch.as_tensor(np.stack([plan.predicted_next, plan.current]), dtype=seen.dtype),
                                  seen.expand(2, -1, -1))
        drift, still = float(cd[0]), float(cd[1])
        flagged = self.flagged(drift)
        with self._lock:
            self.drift_m, self.still_m = drift, still
            self._streak = self._streak + 1 if flagged else 0
            if flagged:
                self.counters["drift_flagged"] += 1
        if self._streak == DRIFT_STREAK:
            log.warning("the model's one-step predictions have been over %g cm (Chamfer) from what was then seen for %d "
                        "steps in a row (now %.2f cm; nothing moves: %.2f cm): is it trained for this scene?",
                        self.threshold * 100, DRIFT_STREAK, drift * 100, still * 100)
        return drift, still

"""The sweeping heuristic of area goals: paths for MPPI to weigh in which two grippers bend the
rope they hold into a scoop and carry it towards the target disc (``proposals``). The area goal
(``goal_kinds.AreaGoal``) owns one ``Sweeping``.

Why: a rope held straight pushes the grains into a band as long as itself, and a band of 32-42 cm
does not fit a disc of 20 cm across: scripted sweeps of the test layout with the grippers at 95 %
of the rope's length apart end with 74 % of the grains inside (median, 3 of 10 goals at 80 %), at
60 % apart with 83 % (10 of 10; ``bench/area_reach.py``). Bending the rope takes several steps of
moving the grippers towards each other, during which the grains move little, so over MPPI's
short horizon no random sample bends it far enough to show what the scoop holds. These paths do:
the model predicts where each one leaves the grains and the cost decides between them, the
straight push and the random samples.

Each path: along the line from the pile's centroid to the disc's centre (and turned by
``±TURN_DEG``; the pile is the particles the goal wants inside, which the rope pushes ahead of
it, and a bent rope's middle trails its grippers, so the grippers' own position says little about
where the pile will stop), each gripper first moves inwards along the rope's axis until the two are
``spread`` times the rope's length apart (``SPREADS``: as now, and two bends), using up to
``INWARD_SHARE`` of each step's per-axis bound on that, the rest (then all) forwards, as fast as the
samples' per-axis bound allows. The rope's length
is measured once, on the reference cloud (its particles' widest extent in the table plane).

The grippers' spread is the area goal's shaping term (``spread_cost``): a sample whose two grippers
come closer together than ``min_spread`` of the rope's length is charged the shortfall's share of that
bound, one whose grippers stay further apart than ``max_spread`` (0: no upper bound) the excess's share.
Without the lower bound the planner of seed 101 (test layout) folded the rope, its grippers 41 cm apart
at the start and 5 cm after 27 commands, while the grains' share inside fell from 43 to 31 %: the model
ranks the closing ends as gathering grains, which a folded rope does not do. The upper bound asks for
the scoop before the rope meets the grains: over a 5-step horizon the straight push moves more grains
than the bend, so the planner pushes first and bends when the band of grains is already wider than the
disc (seed 100: 68 % inside after 8 commands, then the bent rope's middle runs ahead of the band's ends);
the scripted sweeps bend first (``bench/area_reach.py``). The bound is on (0.7) since the model has seen the
rope carry grains in its bend (``pf datagen --policy scoop``): on the area sweep's choice seeds 200-213, on
perception, 10/10 goals with it against 9/10 without, 89 % of the grains inside at the end against 81 %
(median; ``bench/results_closed_loop_rope_sweeping_area.md``, sixth round). Before that fine-tune it did no better
(7/10 against 8/10), the model then ranking the bend as moving little.

Shape legend: H horizon, E paths (``len(SPREADS) * 3``), A = 3 K actions (K = 2 arms).
"""

from __future__ import annotations

import math

import torch

from services.common.messages import ROPE
from services.planner.state import PlanState

#: target gripper spreads, fractions of the rope's length (None: keep the spread it has)
SPREADS: tuple[float | None, ...] = (None, 0.75, 0.6)
#: the path's direction, turned by this much either way from the line to the disc's centre (degrees)
TURN_DEG = 15.0
#: the share of a step's length the grippers may spend closing on each other while they bend the rope
INWARD_SHARE = 0.8


def rope_length(state: PlanState) -> float | None:
    """The rope's widest extent in the table plane (m), or None without rope particles."""
    pts = state.points[state.material == ROPE][:, :2]
    if pts.shape[0] < 2:
        return None
    return float(torch.cdist(pts, pts).max())


class Sweeping:
    """Bend-and-carry paths towards the disc at ``centre`` (2,), for a rope of ``length`` metres.

    Args:
        centre: the target disc's centre in the table plane (m).
        length: the held rope's length (m), from ``rope_length`` of the reference state.
    """

    def __init__(self, centre: torch.Tensor, length: float, min_spread: float = 0.0, max_spread: float = 0.0) -> None:
        self.centre = torch.as_tensor(centre, dtype=torch.float32)
        self.length = float(length)
        self.min_spread, self.max_spread = float(min_spread), float(max_spread)

    def spread_cost(self, state: PlanState, tool: torch.Tensor) -> torch.Tensor:
        """(B,) the mean over steps of how far the grippers of ``tool`` (B, H, M, 3) come closer together than
        ``min_spread`` of the rope's length, or stay further apart than ``max_spread`` of it, each as a share of
        its bound; 0 for one arm or where both bounds are off (0)."""
        if (self.min_spread <= 0 and self.max_spread <= 0) or int(state.ee_arm.max()) != 1:
            return tool.new_zeros(tool.shape[0])
        arm = state.ee_arm.to(tool.device)
        mids = torch.stack([tool[:, :, arm == k, :2].mean(dim=2) for k in (0, 1)])  # (2, B, H, 2)
        apart = torch.linalg.norm(mids[0] - mids[1], dim=-1)  # (B, H)
        charge = torch.zeros_like(apart)
        if self.min_spread > 0:
            low = self.min_spread * self.length
            charge = charge + torch.relu(low - apart) / low
        if self.max_spread > 0:
            high = self.max_spread * self.length
            charge = charge + torch.relu(apart - high) / high
        return charge.mean(dim=1)

    def proposals(self, state: PlanState, pile: torch.Tensor, horizon: int, max_step: float) -> torch.Tensor | None:
        """(E, H, 6) action sequences for the two arms, carrying the ``pile`` (G, 3) the area goal wants
        inside, or None (not two arms, no pile, or the pile's centroid already at the centre)."""
        if int(state.ee_arm.max()) != 1 or pile.shape[0] == 0:
            return None
        tools = torch.stack([state.ee_points[state.ee_arm == k, :2].mean(0) for k in (0, 1)])
        to_centre = self.centre.to(tools.device) - pile[:, :2].mean(0)
        if float(to_centre.norm()) < max_step:
            return None
        heading = math.atan2(float(to_centre[1]), float(to_centre[0]))
        paths = [self._path(tools, heading + math.radians(turn), spread, horizon, max_step)
                 for spread in SPREADS for turn in (-TURN_DEG, 0.0, TURN_DEG)]
        return torch.stack(paths)

    def _path(self, tools: torch.Tensor, heading: float, spread: float | None, horizon: int,
              max_step: float) -> torch.Tensor:
        """(H, 6) one path: bend to ``spread`` of the rope's length (None: keep it) while moving along ``heading``."""
        forward = torch.tensor([math.cos(heading), math.sin(heading)])
        axis = tools[0] - tools[1]
        apart = float(axis.norm())
        axis = axis / max(apart, 1e-9)  # from arm 1 to arm 0
        to_close = 0.0 if spread is None else max(0.0, 0.5 * (apart - spread * self.length))  # per gripper
        # the samples are bounded per axis (max_step in x and in y), so the paths are too, and use all of it:
        # a path slower than the samples loses to them. Per axis c: |forward_c| ahead + |axis_c| inward <= max_step.
        f_abs, a_abs = forward.abs(), axis.abs()
        out = torch.zeros(horizon, 6)
        for h in range(horizon):
            inward = min(to_close, INWARD_SHARE * max_step / float(a_abs.max().clamp(min=1e-9)))
            to_close -= inward
            room = max_step - a_abs * inward
            ahead = float(min(room[c] / f_abs[c] for c in range(2) if float(f_abs[c]) > 1e-9))
            step = forward * ahead
            out[h, 0:2] = step - axis * inward
            out[h, 3:5] = step + axis * inward
        return out

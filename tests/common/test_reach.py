"""The rig's reach (services/common/reach.py): one box for the bridge's fence, the simulator's arm limit and
the planner's workspace, so a plan is never charged for going where the arm may go."""

from __future__ import annotations

import numpy as np
import torch

from services.common.messages import GRANULAR, ROPE
from services.common.reach import FENCE_HI, FENCE_LO
from services.planner.config import CostConfig
from services.planner.costs import PlanningCost
from services.planner.state import PlanState
from services.robot_bridge.safety import SafetyConfig
from services.sim.simulator import ARM_LIMIT_HI, ARM_LIMIT_LO


def test_the_fence_the_arm_limit_and_the_planners_box_are_one_box():
    assert SafetyConfig().fence_min == FENCE_LO and SafetyConfig().fence_max == FENCE_HI
    assert np.array_equal(ARM_LIMIT_LO, FENCE_LO) and np.array_equal(ARM_LIMIT_HI, FENCE_HI)
    c = CostConfig()
    assert c.workspace_low[:2] == FENCE_LO[:2] and c.workspace_high == FENCE_HI


def workspace_term(x: float) -> float:
    """The workspace term of one step that takes a tool at x = 0.5 m to ``x`` (m)."""
    state = PlanState(points=torch.tensor([[0.4, 0.0, 0.01], [0.45, 0.0, 0.01]]),
                      material=torch.tensor([ROPE, GRANULAR], dtype=torch.uint8),
                      object_id=torch.zeros(2, dtype=torch.long), ee_points=torch.tensor([[0.5, 0.0, 0.01]]),
                      ee_arm=torch.tensor([0]))
    cost = PlanningCost(CostConfig(), goal_points=state.points.clone(), reference=state)
    actions = torch.tensor([[[x - 0.5, 0.0, 0.0]]])
    return float(cost.terms(state, actions, state.points.expand(1, 1, -1, -1))["workspace"][0])


def test_a_tool_path_inside_the_arms_reach_is_not_charged_and_one_past_it_is():
    assert workspace_term(0.70) == 0.0  # beyond 0.6 m, where the planner's box used to end
    assert workspace_term(0.80) > 1.0  # 5 cm past the fence: 2.5 margins

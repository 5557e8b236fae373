"""The area goals' sweeping paths (services/planner/sweeping.py): a held rope bent and carried to the disc."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch

from services.common.messages import GRANULAR, ROPE
from services.planner.config import CostConfig
from services.planner.goal_kinds import AreaGoal
from services.planner.state import PlanState, tool_path
from services.planner.sweeping import SPREADS, TURN_DEG, Sweeping, rope_length
from services.sim.area import area_goal, grains_of
from services.sim.simulator import Simulator

LENGTH = 0.36


def held_rope(apart: float = 0.34, grains: bool = True) -> PlanState:
    """A straight rope along x held at both ends ``apart`` metres apart, and a few grains ahead of it."""
    rope = torch.stack([torch.linspace(-LENGTH / 2, LENGTH / 2, 30), torch.zeros(30), torch.full((30,), 0.01)], 1)
    pile = torch.tensor([[0.0, 0.05, 0.01], [0.02, 0.06, 0.01]]) if grains else torch.zeros(0, 3)
    material = torch.tensor([ROPE] * 30 + [GRANULAR] * len(pile), dtype=torch.uint8)
    ee = torch.tensor([[apart / 2, 0.0, 0.01], [-apart / 2, 0.0, 0.01]])
    return PlanState(points=torch.cat([rope, pile]), material=material, object_id=torch.zeros(len(material),
                     dtype=torch.long), ee_points=ee, ee_arm=torch.tensor([0, 1]))


def pile(state: PlanState) -> torch.Tensor:
    return state.points[state.material == GRANULAR]


def test_the_rope_length_is_its_widest_extent_and_none_without_a_rope():
    assert rope_length(held_rope()) == pytest.approx(LENGTH, abs=1e-6)
    state = held_rope()
    assert rope_length(dataclasses.replace(state, material=torch.full_like(state.material, GRANULAR))) is None


def test_each_path_bends_the_rope_to_its_spread_while_it_carries_it_to_the_disc():
    state, max_step, horizon = held_rope(), 0.01, 12
    paths = Sweeping(torch.tensor([0.0, 0.3]), LENGTH).proposals(state, pile(state), horizon, max_step)
    assert paths.shape == (3 * len(SPREADS), horizon, 6)
    assert float(paths.abs().max()) <= max_step + 1e-7 and torch.all(paths[..., [2, 5]] == 0)
    # as fast as the samples allow: every step reaches the per-axis bound on one axis of one gripper
    assert torch.allclose(paths.abs().amax(-1), torch.tensor(max_step))
    start = state.ee_points[:, :2]
    for i, spread in enumerate(SPREADS):
        for j, turn in enumerate((-TURN_DEG, 0.0, TURN_DEG)):
            path = paths[3 * i + j]
            end = start + torch.stack([path[:, 0:2].sum(0), path[:, 3:5].sum(0)])
            want = 0.34 if spread is None else spread * LENGTH
            assert float((end[0] - end[1]).norm()) == pytest.approx(want, abs=1e-4)
            moved = end.mean(0) - start.mean(0)
            heading = math.atan2(0.3 - float(pile(state)[:, 1].mean()), -float(pile(state)[:, 0].mean()))
            assert math.atan2(float(moved[1]), float(moved[0])) == pytest.approx(heading + math.radians(turn), abs=1e-4)


def test_no_paths_for_one_arm_or_a_pile_already_at_the_centre():
    one_arm = dataclasses.replace(held_rope(), ee_arm=torch.tensor([0, 0]))
    sweep = Sweeping(torch.tensor([0.0, 0.3]), LENGTH)
    assert sweep.proposals(one_arm, pile(one_arm), 5, 0.01) is None
    at_centre = Sweeping(pile(held_rope())[:, :2].mean(0) + 0.001, LENGTH)
    assert at_centre.proposals(held_rope(), pile(held_rope()), 5, 0.01) is None


def test_the_area_goal_offers_them_only_where_there_is_a_rope():
    config = CostConfig(task_materials=(GRANULAR,))
    area = torch.tensor([0.0, 0.3, 0.1, 0.8])
    goal = AreaGoal(config, area, held_rope())
    assert goal.proposals(held_rope(), 5, 0.01, 0.02).shape == (9, 5, 6)
    rope = held_rope()
    no_rope = dataclasses.replace(rope, material=torch.full_like(rope.material, GRANULAR))
    assert AreaGoal(config, area, no_rope).proposals(no_rope, 5, 0.01, 0.02) is None


def drive(seed: int, path_index: int, steps: int = 26) -> float:
    """Share of the grains inside world ``seed``'s disc after following one of the paths, re-proposed each step."""
    _, area = area_goal(seed, 0.005)
    sim = Simulator("rope_sweeping", seed, layout="test")
    sweep = Sweeping(torch.from_numpy(area.centre).float(),
                     rope_length(PlanState.from_snapshot(sim.snapshot("test"))))
    for _ in range(steps):
        state = PlanState.from_snapshot(sim.snapshot("test"))
        paths = sweep.proposals(state, pile(state), 1, 0.015)
        if paths is None:
            break
        step = paths[path_index, 0].numpy()
        for k, arm in enumerate(sim.arms):
            sim.command(arm, "ee_delta", step[3 * k:3 * k + 3])
        sim.step()
        sim.step()
    return area.share_inside(grains_of(sim))


@pytest.mark.timeout(240)
def test_in_the_simulator_the_scoop_holds_more_grains_in_the_disc_than_the_straight_rope():
    """The premise, on the real simulator (seed 100 of the area bench): carried straight to the disc's
    centre, the rope bent to 60 % of its length brings more of the grains inside than the rope held as it is."""
    straight, scoop = SPREADS.index(None) * 3 + 1, SPREADS.index(0.6) * 3 + 1
    kept, bent = drive(100, straight), drive(100, scoop)
    assert bent > kept + 0.05, (kept, bent)
    assert bent >= 0.75, bent
    assert np.isfinite([kept, bent]).all()


def test_samples_whose_grippers_close_past_the_floor_are_charged_the_shortfall():
    """``Sweeping.spread_cost``: 0 while the grippers stay ``min_spread`` of the rope's length apart, the
    shortfall's share of that bound (mean over steps) once they come closer, 0 for one arm."""
    state = held_rope(apart=0.34)
    sweep = Sweeping(torch.tensor([0.0, 0.3]), LENGTH, min_spread=0.5)  # bound 0.18 m
    still = torch.zeros(1, 4, 6)
    inward = torch.zeros(1, 4, 6)
    inward[0, :, 0], inward[0, :, 3] = -0.02, 0.02  # each gripper 2 cm a step towards the other
    tool = lambda actions: tool_path(state.ee_points, state.ee_arm, actions)  # noqa: E731
    assert float(sweep.spread_cost(state, tool(still))[0]) == 0.0
    # apart 0.30, 0.26, 0.22, 0.18 m: never below the bound
    assert float(sweep.spread_cost(state, tool(inward))[0]) == pytest.approx(0.0, abs=1e-6)
    deeper = inward * 2  # 0.26, 0.18, 0.10, 0.02
    want = (torch.relu(0.18 - (0.34 - 0.08 * torch.arange(1, 5))) / 0.18).mean()
    assert float(sweep.spread_cost(state, tool(deeper))[0]) == pytest.approx(float(want), abs=1e-5)
    one_arm = dataclasses.replace(state, ee_arm=torch.tensor([0, 0]))
    assert float(sweep.spread_cost(one_arm, tool_path(one_arm.ee_points, one_arm.ee_arm, deeper[..., :3]))[0]) == 0.0
    off = Sweeping(torch.tensor([0.0, 0.3]), LENGTH, min_spread=0.0)
    assert float(off.spread_cost(state, tool(deeper))[0]) == 0.0


def test_the_area_goal_charges_a_folding_rope_through_its_contact_term():
    config = CostConfig(task_materials=(GRANULAR,), area_min_spread=0.5, area_max_spread=0.0)  # the lower bound alone
    state = held_rope(apart=0.34)
    goal = AreaGoal(config, torch.tensor([0.0, 0.3, 0.1, 0.8]), state)
    fold = torch.zeros(2, 4, 6)
    fold[1, :, 0], fold[1, :, 3] = -0.04, 0.04
    tool = tool_path(state.ee_points, state.ee_arm, fold)
    charged = goal.contact(state, tool, state.points.expand(2, -1, -1))
    assert float(charged[0]) == 0.0 and float(charged[1]) > 0.3


def test_grippers_kept_further_apart_than_the_upper_bound_are_charged_the_excess():
    state = held_rope(apart=0.34)
    sweep = Sweeping(torch.tensor([0.0, 0.3]), LENGTH, min_spread=0.5, max_spread=0.75)  # 0.18 .. 0.27 m
    still = torch.zeros(1, 2, 6)
    bend = torch.zeros(1, 2, 6)
    bend[0, :, 0], bend[0, :, 3] = -0.02, 0.02  # apart 0.30 then 0.26
    tool = lambda actions: tool_path(state.ee_points, state.ee_arm, actions)  # noqa: E731
    high = 0.75 * LENGTH
    assert float(sweep.spread_cost(state, tool(still))[0]) == pytest.approx((0.34 - high) / high, abs=1e-5)
    assert float(sweep.spread_cost(state, tool(bend))[0]) == pytest.approx((0.30 - high) / high / 2, abs=1e-5)
    assert float(Sweeping(torch.tensor([0.0, 0.3]), LENGTH).spread_cost(state, tool(still))[0]) == 0.0

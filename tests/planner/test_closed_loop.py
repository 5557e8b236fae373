"""The in-process closed loop on the real MuJoCo box_pushing world, planning with the simulator.

The oracle (``services/sim/oracle.py``) takes the learned model's place so the test checks the
planner and the loop, not a model's training. The horizon is deliberately too short to reach the
box from where the pusher starts (3 steps x 2 cm < the 6.5 cm gap), so only the contact shaping
can bring the pusher into play: with it the box reaches a 3 cm goal; without it, it does not move.
"""

import numpy as np
import pytest
import torch

from services.planner.closed_loop import SimLink, run_box_episode
from services.planner.dynamics import LocalDynamics
from services.planner.settings import PlannerSettings
from services.sim.oracle import SimOracle
from services.sim.simulator import Simulator

torch.set_num_threads(1)
GOAL = (0.03, 0.0, 0.0)  # 3 cm straight ahead, no turn


def oracle(sim):
    return LocalDynamics(SimOracle(sim.world, max_step=sim.max_step))


def settings(**kw) -> PlannerSettings:
    return PlannerSettings(samples=16, iterations=1, horizon=3, http_port=0, snapshot_max_age=5.0, **kw)


def test_oracle_planner_pushes_the_box_to_a_short_goal() -> None:
    r = run_box_episode(settings(), oracle, seed=0, goal=GOAL, max_steps=15, tolerance=0.01)
    assert r.reached and r.planner_state == "reached", r
    assert r.position_error_m <= 0.01 and r.yaw_error_deg <= 10.0
    assert 4 <= r.steps <= 15  # the pusher had to travel 6.5 cm before the box could move


def test_without_contact_shaping_nothing_in_reach_and_the_box_stays() -> None:
    r = run_box_episode(settings(contact_weight=0.0), oracle, seed=0, goal=GOAL, max_steps=10, tolerance=0.01)
    assert not r.reached and r.planner_state == "planning", r
    assert r.position_error_m > r.start_error_m - 0.005  # the box did not get closer


def test_sim_link_steps_the_world_by_the_command() -> None:
    sim = Simulator("box_pushing", seed=0)
    sim.reset(state="demo")
    link = SimLink(sim, settle_periods=2)
    first = link.snapshot()
    link.send(np.float32([-0.01, 0.005, 0.0]))
    second, age = link.snapshots()
    assert age == 0.0 and second.seq == first.seq + 3 and link.commands == 1
    np.testing.assert_allclose(second.ee_points - first.ee_points, np.tile([-0.01, 0.005, 0.0], (16, 1)), atol=1e-6)


@pytest.mark.parametrize("field", ["contact_weight", "contact_lateral_gain"])
def test_negative_contact_weight_is_refused(field: str) -> None:
    with pytest.raises(ValueError, match=field):
        settings(**{field: -1.0})

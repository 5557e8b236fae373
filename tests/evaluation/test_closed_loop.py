"""The in-process closed loop on the real MuJoCo box_pushing world, planning with the simulator.

The oracle (``services/sim/oracle.py``) takes the learned model's place so the test checks the
planner and the loop, not a model's training. The horizon is deliberately too short to reach the
box from where the pusher starts (3 steps x 2 cm < the 6.5 cm gap), so only the contact shaping
can bring the pusher into play: with it the box reaches a 3 cm goal; without it, it does not move.
"""

import numpy as np
import pytest
import torch

from services.common.tasks import get_task_spec
from services.evaluation.closed_loop import SimLink, run_box_episode
from services.planner.dynamics import Dynamics, LocalDynamics
from services.planner.settings import PlannerSettings
from services.sim.oracle import SimOracle
from services.sim.simulator import Simulator

torch.set_num_threads(1)
GOAL = (0.03, 0.0, 0.0)  # 3 cm straight ahead, no turn


def oracle(sim):
    return LocalDynamics(SimOracle(sim.world, max_step=sim.max_step))


#: box_pushing's own planner settings (its workspace box; services/common/tasks.py), as the launcher gives them
BOX = dict(get_task_spec("box_pushing").planner)


def settings(**kw) -> PlannerSettings:
    """box_pushing's planner at a small budget."""
    return PlannerSettings(samples=16, iterations=1, horizon=3, http_port=0, snapshot_max_age=5.0, **{**BOX, **kw})


def test_oracle_planner_pushes_the_box_to_a_short_goal() -> None:
    r = run_box_episode(settings(), oracle, seed=0, goal=GOAL, max_steps=15, tolerance=0.01)
    assert r.reached and r.planner_state == "reached", r
    assert r.position_error_m <= 0.01 and r.yaw_error_deg <= 10.0
    assert 4 <= r.steps <= 15  # the pusher had to travel 6.5 cm before the box could move


def test_without_contact_shaping_nothing_in_reach_and_the_box_stays() -> None:
    r = run_box_episode(settings(contact_weight=0.0, reapproach=False), oracle, seed=0, goal=GOAL, max_steps=10,
                        tolerance=0.01)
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


class StayPut(Dynamics):
    """A model that predicts nothing moves (the planner then has no reason to prefer any action)."""

    name = "stay-put"

    def __call__(self, state, actions):
        return state.points[None, None].expand(actions.shape[0], actions.shape[1], -1, -1).clone()


def test_sweep_goal_is_where_a_scripted_sweep_leaves_the_grains() -> None:
    from services.sim.goals import SWEEP_MIN_SHIFT, sweep_goal
    from services.sim.dataset import GRANULAR

    targets = []
    for seed in (0, 2):
        w = Simulator("rope_sweeping", seed=seed).world
        grains = w.particles()[w.material == GRANULAR]
        goal, target = sweep_goal(seed, tolerance=0.005)
        assert goal.points.shape == grains.shape and goal.tolerance == 0.005
        np.testing.assert_allclose(target, goal.points[:, :2].mean(0), atol=1e-6)
        assert np.linalg.norm(target - grains[:, :2].mean(0)) >= SWEEP_MIN_SHIFT  # the pile moved
        moved = np.linalg.norm(goal.points - grains, axis=1)
        assert moved.std() > 0.005  # swept, not carried: grains moved by different amounts
        again, _ = sweep_goal(seed, tolerance=0.005)
        np.testing.assert_array_equal(again.points, goal.points)  # the same seed, the same goal
        targets.append(target)
    assert not np.allclose(targets[0], targets[1])
    with pytest.raises(RuntimeError, match="no sweep"):  # this world's rope cannot move its pile 3 cm
        sweep_goal(1, tolerance=0.005)


def test_sweep_episode_with_a_model_that_predicts_nothing_does_not_reach() -> None:
    from services.evaluation.closed_loop import run_sweep_episode

    r = run_sweep_episode(settings(), lambda sim: StayPut(), seed=3, max_steps=3)
    assert r.steps == 3 and r.planner_state == "planning" and not r.reached
    assert r.start_centroid_error_m >= 0.03  # the goal's pile is at least 3 cm away
    assert r.centroid_error_m > r.start_centroid_error_m - 0.01 and r.chamfer_m > 0.02


def test_goal_materials_reach_the_cost() -> None:
    assert settings().cost.task_materials is None
    assert settings(goal_materials=[2]).cost.task_materials == (2,)


def test_gather_goal_is_where_a_scripted_lift_leaves_the_grains() -> None:
    from services.sim.goals import GATHER_MIN_SHIFT, gather_goal
    from services.sim.dataset import GRANULAR

    w = Simulator("cloth_gathering", seed=0).world
    grains = w.particles()[w.material == GRANULAR]
    goal, target = gather_goal(0, tolerance=0.005)
    assert goal.points.shape == grains.shape and "lift" in goal.name
    np.testing.assert_allclose(target, goal.points[:, :2].mean(0), atol=1e-6)
    assert np.linalg.norm(target - grains[:, :2].mean(0)) >= GATHER_MIN_SHIFT  # the grains slid
    assert goal.points[:, :2].std(0).mean() < grains[:, :2].std(0).mean()  # and gathered: less spread
    again, _ = gather_goal(0, tolerance=0.005)
    np.testing.assert_array_equal(again.points, goal.points)


def test_oracle_planner_gathers_the_grains_by_lifting_the_cloth() -> None:
    from services.evaluation.closed_loop import run_grains_episode

    lift = PlannerSettings(samples=16, iterations=1, horizon=4, http_port=0, snapshot_max_age=5.0)
    r = run_grains_episode("cloth_gathering", lift, oracle, seed=0, max_steps=14)
    assert r.start_centroid_error_m >= 0.025
    assert r.reached and r.centroid_error_m <= 0.02, r
    still = run_grains_episode("cloth_gathering", settings(), lambda sim: StayPut(), seed=0, max_steps=3)
    assert not still.reached  # a model that predicts nothing does not get there


def test_reapproach_brings_a_pusher_that_overshot_back_behind_the_box() -> None:
    # The pusher starts *past* the box (between it and the goal): the push point is on the box's
    # other side. Without the ways around, 2-cm random steps over a 3-step horizon do not find it.
    def overshot(sim: Simulator) -> None:
        w = sim.world
        box = w.particles()[w.object_id == 1][:, :2].mean(0)
        tool = w.tool_points()[:, :2].mean(0)
        z = float(w.tool_pos()[0][2])
        far = box + (box - tool) / np.linalg.norm(box - tool) * 0.09  # 9 cm beyond the box's centre
        for target in ([*tool, z + 0.1], [*far, z + 0.1], [*far, z]):  # lift, carry over, set down
            for _ in range(25):  # the simulated arm moves at most a few cm per period
                sim.command(sim.arms[0], "ee_target", np.array(target))
                sim.step()

    goal = (0.03, 0.0, 0.0)
    # The way around (lift, carry over, set down behind the box) takes a dozen commands before the box
    # can move, and the closed loop after it is chaotic: one seed's outcome changes with the CPU's
    # floating point (seed 0 reached its goal in 30 commands on an Intel machine, in 39 on an AMD one).
    # So three seeds, 60 commands each, and the claim is the contrast between the two planners.
    common = dict(goal=goal, max_steps=60, tolerance=0.02, prepare=overshot)
    # only the re-approach differs (the push point stays on the centroid line in both)
    def episodes(reapproach: bool) -> list:
        return [run_box_episode(settings(reapproach=reapproach, contact_turn=0.0), oracle, seed=s, **common)
                for s in range(3)]

    without, with_ways = episodes(False), episodes(True)
    assert not any(r.reached for r in without), without
    assert all(abs(r.position_error_m - 0.03) < 0.002 for r in without), without  # the box never moved
    assert sum(r.reached for r in with_ways) >= 2, with_ways


@pytest.mark.parametrize("weight, turns", [(0.3, True), (1.0, False)])
def test_a_box_on_its_goal_position_turned_20_degrees_is_turned_there(weight: float, turns: bool) -> None:
    """A single pusher cannot turn a box in place: the push that turns it also moves it, and over a
    short horizon the move costs more than the turn gains. With the position error weighing
    ``turn_position_weight`` once a turn is what is left, the planner pushes a long side near its end
    and gets the box within 10 deg; at full weight it stands beside the box."""
    s = PlannerSettings(samples=32, iterations=1, horizon=5, http_port=0, snapshot_max_age=5.0,
                        turn_position_weight=weight, **BOX)
    r = run_box_episode(s, oracle, seed=300, goal=(0.0, 0.0, 20.0), max_steps=20)
    if turns:
        assert r.reached and r.yaw_error_deg <= 10.0, r
    else:
        assert not r.reached and r.yaw_error_deg > 15.0, r


def test_the_step_budget_grows_with_the_push_and_never_below_the_floor() -> None:
    from services.evaluation.closed_loop import step_budget

    assert step_budget(0.05, 60) == 60  # 0: the floor for every goal
    assert step_budget(0.05, 60, steps_per_cm=4.0) == 60  # a short push keeps the floor
    assert step_budget(0.173, 60, steps_per_cm=4.0) == 70  # 17.3 cm x 4 = 69.2, rounded up
    assert step_budget(0.20, 60, steps_per_cm=4.0) == 80  # exact products are not rounded past
    with pytest.raises(ValueError, match="steps_per_cm"):
        step_budget(0.1, 60, steps_per_cm=-1.0)


def test_far_box_goals_plan_with_the_turning_fixes_and_default_goals_without() -> None:
    from services.common.settings import settings_from_flags
    from services.launcher.system import task_planner_flags

    def planner(goal: str) -> PlannerSettings:
        return settings_from_flags(PlannerSettings, task_planner_flags("box_pushing", goal), http_port=0)

    far, default = planner("far"), planner("default")
    assert far.cost.contact_lane and far.cost.push_through and far.cost.contact_progress > 0
    assert not default.cost.contact_lane and not default.cost.push_through and default.cost.contact_progress == 0
    assert far.mppi.samples == 2 * default.mppi.samples  # twice the samples for the end game's turn


@pytest.mark.slow
def test_far_goal_turning_fixes_keep_the_oracle_pushing_where_it_stalled() -> None:
    """Far goal seed 201 (14.8 cm away, turned 58 deg; a tuning seed of bench/results_closed_loop_perceived.md):
    with the launcher's far-goal turning fixes (``FAR_BOX_TURNING``, at the default goals' budget) the oracle brings the box within 6 cm and
    15 deg in 30 commands; with the same budget without it, the pushes stop with the box over 10 cm
    away (the tool standing short of the turned box, its turning pushes charged as contact lost)."""
    from services.launcher.system import FAR_BOX_TURNING

    def episode(**fixes) -> object:
        s = PlannerSettings(samples=32, iterations=1, horizon=5, http_port=0, snapshot_max_age=5.0, **BOX, **fixes)
        return run_box_episode(s, oracle, seed=201, goal="far", max_steps=30, settle_periods=2)

    fixed, before = episode(**FAR_BOX_TURNING), episode()
    assert fixed.position_error_m < 0.06 and fixed.yaw_error_deg < 15.0, fixed
    assert before.position_error_m > 0.10, before

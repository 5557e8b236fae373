"""`pf demo` without starting the system: task dispatch and the goals it draws."""

import math

import numpy as np
import pytest

from services.common.messages import ObjectInfo, ParticleSnapshot
from services.launcher.demo import DEMO_TASKS, DemoOptions, box_demo_goal, grains_demo_goal, run_demo
from services.launcher.system import SystemOptions


def test_a_task_without_a_demo_is_refused_before_anything_starts(tmp_path, capsys):
    assert "granular" not in DEMO_TASKS
    assert run_demo(DemoOptions(system=SystemOptions(task="granular"), out=tmp_path / "r")) == 2
    assert "no demo for task 'granular'" in capsys.readouterr().out
    assert not (tmp_path / "r").exists()


def _snapshot(world) -> ParticleSnapshot:
    return ParticleSnapshot(seq=0, scene="t", points=world.particles(), material=world.material,
                            object_id=world.object_id, objects=[ObjectInfo(**o) for o in world.spec.objects],
                            ee_points=world.tool_points(), ee_arm=world.tool_arm, source="sim-truth")


def test_box_goal_errors_are_zero_at_the_goal_and_the_offset_at_the_start():
    from services.sim.simulator import Simulator

    sim = Simulator("box_pushing", 0)
    sim.reset(state="demo")
    first = _snapshot(sim.world)
    goal = box_demo_goal(DemoOptions(system=SystemOptions(), goal="straight"), first)
    e = goal.errors(first)
    assert e["pos_err"] == pytest.approx(0.07, abs=1e-4) and e["yaw_err_deg"] == pytest.approx(0.0, abs=1e-3)
    assert not goal.reached(e) and goal.body["object_id"] == 1 and len(goal.body["pose"]) == 3
    moved = first.points.copy()
    moved[first.object_id == 1, :2] += [goal.extra["goal_offset"]["dx"], goal.extra["goal_offset"]["dy"]]
    at_goal = ParticleSnapshot(**{**{f: getattr(first, f) for f in ("seq", "scene", "material", "object_id", "objects",
                                                                    "ee_points", "ee_arm", "source")}, "points": moved})
    assert goal.reached(goal.errors(at_goal))


def test_sweep_goal_is_the_benchmark_goal_and_is_judged_on_the_grains_centroid():
    from services.planner.closed_loop import sweep_goal
    from services.sim.dataset import GRANULAR
    from services.sim.simulator import Simulator

    world = Simulator("rope_sweeping", 0).world
    first = _snapshot(world)
    goal = grains_demo_goal(DemoOptions(system=SystemOptions(task="rope_sweeping", seed=0)), first)
    bench, target = sweep_goal(0, 0.005)
    np.testing.assert_array_equal(np.asarray(goal.body["points"], np.float32), bench.points)
    e = goal.errors(first)
    start = first.points[first.material == GRANULAR][:, :2].mean(0)
    assert e["centroid_err"] == pytest.approx(float(np.linalg.norm(start - target)), abs=1e-6)
    assert not goal.reached(e) and math.isfinite(e["chamfer"]) and e["chamfer"] > 0.01


def test_gather_goal_is_the_benchmark_goal_and_the_planner_plans_in_3d():
    from services.launcher.system import SystemOptions as Opts
    from services.launcher.system import service_commands as commands
    from services.planner.closed_loop import gather_goal
    from services.sim.simulator import Simulator

    first = _snapshot(Simulator("cloth_gathering", 0).world)
    goal = grains_demo_goal(DemoOptions(system=SystemOptions(task="cloth_gathering", seed=0)), first)
    bench, target = gather_goal(0, 0.005)
    np.testing.assert_array_equal(np.asarray(goal.body["points"], np.float32), bench.points)
    assert not goal.reached(goal.errors(first)) and "lift" in goal.describe
    planner = commands(Opts(task="cloth_gathering"))["planner"]
    assert "--no-planar" in planner and planner[planner.index("--goal-materials") + 1] == "2"

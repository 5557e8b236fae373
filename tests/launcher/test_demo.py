"""`pf demo` without starting the system: task dispatch, the goals it draws, its closing lines and report."""

import math
import re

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
    # the planner judges a perceived box, so it is asked for the verdict less perception's error; on truth, the verdict
    opts = DemoOptions(system=SystemOptions(), goal="straight")
    assert goal.body["tolerance"] == pytest.approx(opts.tolerance - opts.perception_margin)
    assert math.degrees(goal.body["yaw_tolerance"]) == pytest.approx(opts.yaw_tolerance_deg - opts.perception_margin_deg)
    truth = box_demo_goal(DemoOptions(system=SystemOptions(truth_particles=True), goal="straight"), first)
    assert truth.body["tolerance"] == pytest.approx(opts.tolerance)


def test_sweep_goal_is_the_benchmark_goal_and_is_judged_on_the_grains_centroid():
    from services.sim.goals import sweep_goal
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
    from services.sim.goals import gather_goal
    from services.sim.simulator import Simulator

    first = _snapshot(Simulator("cloth_gathering", 0).world)
    goal = grains_demo_goal(DemoOptions(system=SystemOptions(task="cloth_gathering", seed=0)), first)
    bench, target = gather_goal(0, 0.005)
    np.testing.assert_array_equal(np.asarray(goal.body["points"], np.float32), bench.points)
    assert not goal.reached(goal.errors(first)) and "lift" in goal.describe
    planner = commands(Opts(task="cloth_gathering"))["planner"]
    assert "--no-planar" in planner and planner[planner.index("--goal-materials") + 1] == "2"


def test_area_goal_is_the_benchmark_area_and_is_judged_on_the_share_inside(tmp_path, capsys):
    from services.launcher.demo import area_demo_goal, demo_goal_maker
    from services.sim.area import AREA_SHARE, area_goal
    from services.sim.dataset import GRANULAR
    from services.sim.goals import PERCEIVED_MARGIN_SHARE
    from services.sim.simulator import Simulator

    assert demo_goal_maker("rope_sweeping", "area") is area_demo_goal
    with pytest.raises(ValueError, match="rope_sweeping"):
        demo_goal_maker("box_pushing", "area")
    assert run_demo(DemoOptions(system=SystemOptions(task="cloth_gathering"), goal="area", out=tmp_path / "r")) == 2
    assert "--goal area is rope_sweeping's" in capsys.readouterr().out
    world = Simulator("rope_sweeping", 100, layout="test").world
    first = _snapshot(world)
    goal = area_demo_goal(DemoOptions(system=SystemOptions(task="rope_sweeping", seed=100), goal="area"), first)
    bench, area = area_goal(100, 0.005, PERCEIVED_MARGIN_SHARE)
    # the bench's area goal; on perception the planner is asked for more of the grains than the verdict's share
    assert goal.body["area"] == bench.area.tolist() == [*area.centre, area.radius, AREA_SHARE + PERCEIVED_MARGIN_SHARE]
    truth = area_demo_goal(DemoOptions(system=SystemOptions(task="rope_sweeping", seed=100, truth_particles=True),
                                       goal="area"), first)
    assert truth.body["area"] == [*area.centre, area.radius, AREA_SHARE]
    e = goal.errors(first)
    assert e["inside"] == pytest.approx(area.share_inside(world.particles()[world.material == GRANULAR]))
    assert not goal.reached(e)
    # the grains moved onto the disc's centre: all inside, reached
    moved = np.array(first.points)
    grains = first.material == GRANULAR
    moved[grains, :2] += area.centre - moved[grains, :2].mean(0)
    moved[grains, :2] = area.centre + 0.5 * (moved[grains, :2] - area.centre)
    at_goal = ParticleSnapshot(**{**{f: getattr(first, f) for f in ("seq", "scene", "material", "object_id", "objects",
                                                                    "ee_points", "ee_arm", "source")}, "points": moved})
    assert goal.errors(at_goal)["inside"] >= AREA_SHARE and goal.reached(goal.errors(at_goal))


class _Truth:
    """The simulator's ground truth as `run_demo` reads it: every read finds the box turned 2 degrees further
    (it keeps moving between the demo's polls)."""

    def __init__(self, first: ParticleSnapshot):
        import threading

        self.first, self.reads, self.updated = first, 0, threading.Event()
        self.updated.set()

    def wait(self, timeout: float) -> ParticleSnapshot:
        return self.first

    def get(self) -> ParticleSnapshot:
        self.reads += 1
        box = self.first.object_id == 1
        pts = np.array(self.first.points)
        c, s = math.cos(math.radians(2 * self.reads)), math.sin(math.radians(2 * self.reads))
        centre = pts[box, :2].mean(0)
        pts[box, :2] = (pts[box, :2] - centre) @ np.array([[c, s], [-s, c]]) + centre
        fields = ("seq", "scene", "material", "object_id", "objects", "ee_points", "ee_arm", "source")
        return ParticleSnapshot(**{f: getattr(self.first, f) for f in fields}, points=pts)


def test_the_summary_repeats_the_numbers_of_the_last_line_it_follows(tmp_path, monkeypatch, capsys):
    import contextlib
    import threading
    from types import SimpleNamespace

    import httpx

    from services.launcher import demo
    from services.sim.simulator import Simulator

    sim = Simulator("box_pushing", 0)
    sim.reset(state="demo")
    truth = _Truth(_snapshot(sim.world))
    bus = SimpleNamespace(subscribe_latest=lambda key, kind: truth, query=lambda *a, **k: None)
    polls = iter([{"state": "planning", "iteration": i, "cost": 1.0 / i} for i in (1, 2, 3)]
                 + [{"state": "reached", "iteration": 3, "cost": 0.3}])  # no new step when it stops

    def planner(request: httpx.Request) -> httpx.Response:
        return httpx.Response(200, json=next(polls) if request.url.path == "/status" else {})

    real_client = httpx.Client
    monkeypatch.setattr(httpx, "Client", lambda **kw: real_client(transport=httpx.MockTransport(planner), **kw))
    monkeypatch.setattr(demo, "install_stop_signals", threading.Event)
    started = []
    monkeypatch.setattr(demo, "running_system", lambda opts, *a, **k: started.append(opts) or contextlib.nullcontext(
        (SimpleNamespace(restarts=dict), bus, True)))
    demo.run_demo(DemoOptions(system=SystemOptions(real_time_factor=100.0), goal="straight", out=tmp_path,
                              max_steps=77, budget_s=500.0))
    lines = capsys.readouterr().out.splitlines()
    # the episode is bounded in the planner's commands; the wall clock is the guard above it
    from services.launcher.system import service_commands
    from services.planner.settings import PlannerSettings

    planner = service_commands(started[0])["planner"]
    assert planner[-4:] == ["--max-steps", "77", "--timeout", "500"], planner
    assert PlannerSettings(max_steps=int(planner[-3]), timeout=float(planner[-1]), http_port=0).loop.max_steps == 77
    summary = lines[-1]
    assert summary.startswith("demo: ") and "after the last step (3)" in summary, lines
    shown = re.search(r"distance to goal .* deg", lines[-2])  # the errors the line before it shows
    assert shown and shown.group(0) in summary, lines
    assert any(x.startswith("step    3") for x in lines)


def test_the_report_s_dashed_cost_line_has_a_legend_entry(tmp_path, monkeypatch):
    import matplotlib.pyplot as plt

    from services.launcher.demo import _plot

    figures = []
    monkeypatch.setattr(plt, "close", figures.append)
    pts = np.zeros((4, 3))
    last = ParticleSnapshot(seq=0, scene="t", points=pts.astype(np.float32), material=np.ones(4, np.uint8),
                            object_id=np.ones(4, np.uint16), objects=[ObjectInfo(id=1, name="box", material=1)],
                            ee_points=np.zeros((0, 3), np.float32), source="sim-truth")
    history = [{"step": i, "cost": 1.0 / i, "pos_err": 0.01 * i, "yaw_err_deg": 1.0} for i in (1, 2, 3)]
    _plot(tmp_path / "r.png", pts, pts, pts, last, history, "straight",
          (("pos_err", "position error (cm)", 100.0), ("yaw_err_deg", "yaw error (deg)", 1.0)))
    (fig,) = figures
    labels = [t.get_text() for a in fig.axes if a.get_legend() for t in a.get_legend().get_texts()]
    assert "position error (cm)" in labels and any("cost" in x for x in labels), labels


def test_rope_sweeping_plans_without_the_action_penalty_and_the_bench_plans_as_the_launcher():
    """The launcher's planner for rope_sweeping has no action penalty (its ``TaskSpec.planner`` in services/common/tasks.py),
    the settings carry it into the cost, and the closed-loop bench's default flags are the launcher's."""
    import importlib.util
    from pathlib import Path

    from services.launcher.system import SystemOptions as Opts
    from services.launcher.system import service_commands as commands
    from services.launcher.system import task_planner_flags
    from services.planner.settings import PlannerSettings

    planner = commands(Opts(task="rope_sweeping"))["planner"]
    assert float(planner[planner.index("--action-weight") + 1]) == 0.0
    assert "--action-weight" not in commands(Opts(task="box_pushing"))["planner"]
    assert PlannerSettings(action_weight=0.0, http_port=0).cost.action_weight == 0.0
    assert PlannerSettings(http_port=0).cost.action_weight == 0.01
    with pytest.raises(ValueError, match="action_weight"):
        PlannerSettings(action_weight=-1.0, http_port=0)
    spec = importlib.util.spec_from_file_location("closed_loop_bench", Path(__file__).parents[2] / "bench" / "closed_loop.py")
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    flags = task_planner_flags("rope_sweeping")
    settings = bench.planner_settings(flags, "particleformer")
    assert settings.cost.action_weight == 0.0 and (settings.mppi.samples, settings.mppi.iterations) == (64, 2)
    assert settings.loop.snapshot_max_age == 4.0 and settings.mppi.horizon == 5


def test_a_tasks_planner_flags_replace_the_budgets_and_keep_the_rest():
    """A task's setting in ``TaskSpec.planner`` replaces the CPU budget's value (one occurrence of
    each flag on the command line, whatever order a parser resolves repeats in); the others are kept."""
    from services.launcher.system import PLANNER_CPU_FLAGS, SystemOptions, service_commands, task_planner_flags

    assert task_planner_flags("granular") == list(PLANNER_CPU_FLAGS)
    box = task_planner_flags("box_pushing")  # its workspace box, a tuple written as three values
    assert box[:len(PLANNER_CPU_FLAGS)] == list(PLANNER_CPU_FLAGS) and box[len(PLANNER_CPU_FLAGS):] == [
        "--workspace-high", "0.6", "0.4", "0.45"]
    from services.common.settings import settings_from_flags
    from services.planner.settings import PlannerSettings

    assert settings_from_flags(PlannerSettings, box, http_port=0).cost.workspace_high == (0.6, 0.4, 0.45)
    flags = task_planner_flags("rope_sweeping")
    names = flags[::2]
    assert len(names) == len(set(names)), flags
    pairs = dict(zip(flags[::2], flags[1::2]))
    assert pairs["--samples"] == "64" and pairs["--iterations"] == "2" and float(pairs["--action-weight"]) == 0.0
    assert pairs["--horizon"] == "5" and pairs["--rollout-timeout"] == "10.0"
    planner = service_commands(SystemOptions(task="rope_sweeping"))["planner"]
    assert planner.count("--samples") == 1 and planner[planner.index("--samples") + 1] == "64"


@pytest.mark.parametrize("goal, far", [("far", True), ("random", False)])
def test_far_box_goals_start_the_planner_with_the_far_goal_flags(tmp_path, monkeypatch, goal, far):
    from services.launcher import demo
    from services.cli import build_parser
    from services.common.settings import settings_from_args
    from services.launcher.system import service_commands
    from services.planner.settings import PlannerSettings

    class Started(Exception):
        pass

    def running_system(opts, *args, **kwargs):
        raise Started(opts)

    monkeypatch.setattr(demo, "running_system", running_system)
    monkeypatch.setattr(demo, "install_stop_signals", lambda: None)
    with pytest.raises(Started) as started:
        demo.run_demo(DemoOptions(system=SystemOptions(), goal=goal, out=tmp_path, max_steps=60, budget_s=500.0))
    flags = service_commands(started.value.args[0])["planner"]
    argv = flags[flags.index("planner"):]  # the command line after the interpreter and `-m services.cli`
    parsed = build_parser().parse_args(argv)  # as `pf planner` reads it: refused flags fail here
    settings = settings_from_args(PlannerSettings, parsed)
    cost = settings.cost
    assert (cost.contact_lane, cost.push_through, cost.contact_progress > 0) == (far, far, far)
    assert settings.mppi.samples == (64 if far else 32)  # a flag given twice: the later one

"""The closed loop as the robot sees it: the real simulator's stereo pair through the real perception
pipeline (``services.evaluation.perceived``), and the harder ``far`` goals of the benchmark and the demo."""

import dataclasses
import importlib.util
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from services.evaluation.closed_loop import SimLink, run_box_episode
from services.evaluation.perceived import PerceivedView, TruthView, describe_errors
from services.planner.dynamics import Dynamics
from services.planner.settings import PlannerSettings
from services.sim.goals import DRAWN_GOALS, PERCEIVED_MARGIN_M, draw_goal
from services.sim.simulator import Simulator

torch.set_num_threads(1)
#: perception's box, the median Chamfer to the truth of one demo frame: 13 mm measured (two perfect
#: 150-point draws on one box are 8-18 mm apart); the cloud moved 5 cm along x is 44 mm off
BOX_CHAMFER_BOUND = 0.025


@pytest.fixture(scope="module")
def box_view():
    view = PerceivedView("box_pushing")
    yield view
    view.close()


def _demo_world(seed: int = 100) -> Simulator:
    sim = Simulator("box_pushing", seed)
    sim.reset(state="demo")
    return sim


class Shifted:
    """A broken perception: the real pipeline's clouds moved by ``offset`` (3,) m."""

    def __init__(self, pipeline, offset) -> None:
        self.pipeline, self.offset = pipeline, np.asarray(offset, np.float32)

    def __call__(self, *args):
        result = self.pipeline(*args)
        result.objects = [dataclasses.replace(o, points=o.points + self.offset) if o.present else o
                          for o in result.objects]
        return result


def test_a_perceived_step_is_the_box_seen_by_the_rig_and_its_error_is_measured(box_view):
    sim = _demo_world()
    snap = box_view(sim)
    w = sim.world
    assert snap.source == "perception" and snap.seq == sim.frame
    box = snap.points[snap.object_id == 1]
    assert box.shape == (150, 3) and snap.objects[0].present  # the config's budget, not the truth's particles
    truth = w.particles()[w.object_id == 1]
    assert np.linalg.norm(box[:, :2].mean(0) - truth[:, :2].mean(0)) < 0.01  # completed from one side, centred
    assert snap.ee_points.shape == (16, 3) and (snap.ee_arm == 0).all()  # the pusher, placed from its pose
    np.testing.assert_allclose(snap.ee_points[:, :2].mean(0), w.tool_pos()[0][:2], atol=1e-4)
    errors = box_view.take_errors()
    assert 0.0 < errors["box"] <= BOX_CHAMFER_BOUND, errors
    assert errors["centre:box"] < 0.01 and errors["yaw:box"] < 5.0, errors  # the pose the planner reads
    assert box_view.take_errors() == {}  # taken: cleared
    assert describe_errors(errors).startswith("box ")


def test_a_perception_that_is_5_cm_off_fails_the_bound(box_view):
    sim = _demo_world()
    real = box_view.pipeline
    box_view.pipeline = Shifted(real, [0.05, 0.0, 0.0])
    try:
        box_view(sim)
    finally:
        box_view.pipeline = real
    errors = box_view.take_errors()
    assert errors["box"] > BOX_CHAMFER_BOUND and errors["centre:box"] == pytest.approx(0.05, abs=0.01)  # 44 mm


class StayPut(Dynamics):
    """Predicts nothing moves: the episode's loop is under test, not a model."""

    name = "stay-put"

    def __call__(self, state, actions):
        return state.points[None, None].expand(actions.shape[0], actions.shape[1], -1, -1).clone()


def test_a_perceived_episode_plans_on_perception_and_reports_its_error(box_view):
    settings = PlannerSettings(samples=8, iterations=1, horizon=2, http_port=0, snapshot_max_age=5.0)
    r = run_box_episode(settings, lambda sim: StayPut(), seed=100, max_steps=2, observe=box_view)
    assert r.steps == 2 and not r.reached
    assert 0.0 < r.perception["box"] <= BOX_CHAMFER_BOUND and "absent:box" not in r.perception
    truth = run_box_episode(settings, lambda sim: StayPut(), seed=100, max_steps=1)
    assert truth.perception == {} and truth.start_error_m == pytest.approx(r.start_error_m)


def test_the_link_observes_once_per_world_state():
    calls = []

    class Counting(TruthView):
        def __call__(self, sim):
            calls.append(sim.frame)
            return super().__call__(sim)

    sim = _demo_world(0)
    link = SimLink(sim, settle_periods=1, observe=Counting())
    assert link.snapshot() is link.snapshots()[0]
    link.send(np.zeros(3, np.float32))
    link.snapshot(), link.snapshot()
    assert calls == [0, 2]


def test_far_goals_are_10_to_20_cm_away_and_turned_up_to_60_degrees():
    draws = [draw_goal("far", seed)[1] for seed in range(100, 160)]
    dist = np.array([math.hypot(dx, dy) for dx, dy, _ in draws])
    turn = np.degrees([abs(dyaw) for _, _, dyaw in draws])
    assert dist.min() >= 0.10 and dist.max() <= 0.20 and turn.max() <= 60.0
    assert turn.max() > 45.0 and dist.max() > 0.18  # the whole range is drawn, not its easy end
    direction = np.degrees([abs(math.atan2(dy, dx)) for dx, dy, _ in draws])
    assert direction.max() <= 30.0  # ahead of the pusher (heading 0)
    label, near = draw_goal("random", 100)
    assert label == "random-100" and 0.04 <= math.hypot(*near[:2]) <= 0.08  # the default goals are unchanged
    assert draw_goal("far", 100)[0] == "far-100" and DRAWN_GOALS["far"][2] == (-60.0, 60.0)
    with pytest.raises(ValueError, match="far"):
        draw_goal("farther", 0)


def test_a_far_box_episode_starts_its_box_10_to_20_cm_from_the_goal_and_asks_the_perceived_margin(box_view):
    from services.evaluation.closed_loop import _box_setup

    _, _, goal, _, _, errors = _box_setup(101, "far", 0, 0.02, 10.0, "demo", box_view)
    assert 0.10 <= errors()[0] <= 0.20 and goal.name == "far-101"
    assert goal.tolerance == pytest.approx(0.02 - PERCEIVED_MARGIN_M)


def test_the_demo_takes_far_goals():
    from services.cli import build_parser
    from services.launcher.demo import DemoOptions, box_demo_goal, demo_goal_maker, grains_demo_goal
    from services.launcher.system import SystemOptions

    args = build_parser().parse_args(["demo", "--task", "box_pushing", "--goal", "far"])
    assert args.goal == "far"
    first = _demo_world(3).snapshot("t")
    goal = box_demo_goal(DemoOptions(system=SystemOptions(seed=3), goal="far"), first)
    assert goal.label == "far-3" and 0.10 <= goal.errors(first)["pos_err"] <= 0.20
    assert demo_goal_maker("cloth_gathering", "far") is grains_demo_goal
    with pytest.raises(ValueError, match="far"):
        demo_goal_maker("rope_sweeping", "far")


def test_cloth_far_goal_needs_several_lifts_and_moves_the_grains_6_to_10_cm():
    from services.common.messages import GRANULAR
    from services.sim.goals import gather_far_goal, gather_goal

    w = Simulator("cloth_gathering", seed=0).world
    start = w.particles()[w.material == GRANULAR][:, :2].mean(0)
    goal, target = gather_far_goal(0, tolerance=0.005)
    assert 0.06 <= np.linalg.norm(target - start) <= 0.10 and "lifts" in goal.name, goal.name
    _, near = gather_goal(0, tolerance=0.005)
    assert np.linalg.norm(target - start) > np.linalg.norm(near - start)  # farther than the default goal


def _bench():
    spec = importlib.util.spec_from_file_location("closed_loop_bench",
                                                  Path(__file__).parents[2] / "bench" / "closed_loop.py")
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    return bench


def test_the_benchs_default_rows_are_the_shipped_cpu_models_where_a_task_has_them(tmp_path):
    """`pf demo` plans with ``particleformer-cpu``; the bench's default rows must be that model, not the
    results table's cpu-small ``particleformer`` beside it (README's closed-loop command runs them)."""
    bench = _bench()
    for kind in ("particleformer-cpu", "particleformer", "gbnd"):
        (tmp_path / kind).mkdir()
        (tmp_path / kind / "model.pt").write_bytes(b"")
    assert bench.default_rows(tmp_path) == ["particleformer-cpu", "gbnd", "particleformer-cd", "oracle"]
    args = bench.parse_args(["--task", "rope_sweeping", "--checkpoint-dir", str(tmp_path)])
    assert args.models == "particleformer-cpu,gbnd,particleformer-cd,oracle"
    assert "dinowm" in bench.parse_args(["--checkpoint-dir", str(tmp_path)]).models  # box_pushing's latent row
    shipped = bench.parse_args(["--task", "rope_sweeping"]).models.split(",")
    assert shipped[0] == "particleformer-cpu" and all(m.endswith("-cpu") for m in shipped[:3])


def test_the_bench_plans_on_perception_unless_told_truth_and_far_goals_get_more_steps():
    bench = _bench()
    args = bench.parse_args(["--goal", "far"])
    assert not args.truth and args.max_steps == 60 and "10-20 cm" in bench.success_rule(args)
    assert "60 deg" in bench.success_rule(args) or "+60 deg" in bench.success_rule(args)
    assert bench.parse_args(["--truth"]).truth and bench.parse_args([]).max_steps == 30
    assert "6-10 cm" in bench.success_rule(bench.parse_args(["--task", "cloth_gathering", "--goal", "far"]))
    with pytest.raises(SystemExit):
        bench.parse_args(["--task", "rope_sweeping", "--goal", "far"])

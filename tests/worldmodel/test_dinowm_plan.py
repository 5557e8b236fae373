"""Planning with DINO-WM in its latent space on box_pushing: the goal image, the CEM planner's limits
and determinism, the latent cost, one real closed-loop episode, and the refusals.

A tiny DINO-WM is really trained (both stages) on a few generated box_pushing episodes; nothing
here asserts that such a model reaches a goal, only what holds for any model.
"""

import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from services.evaluation.closed_loop import EpisodeResult, latent_plan_config, run_latent_box_episode
from services.common.geometry import rigid_pose
from services.planner.settings import PlannerSettings
from services.sim.datagen import DatagenConfig, generate
from services.sim.simulator import Simulator
from services.worldmodel.checkpoint import load_world_model, make_checkpoint, save_checkpoint
from services.worldmodel.dinowm.frames import FrameRenderer, FrameSpec
from services.worldmodel.dinowm.plan import LatentPlanConfig, LatentPlanner, box_body, load_dinowm, render_goal
from services.worldmodel.dinowm.train import train
from services.worldmodel.model import ParticleFormer, ParticleFormerConfig
from services.worldmodel.train import TrainConfig

os.environ.setdefault("MUJOCO_GL", "egl")
REPO = Path(__file__).resolve().parents[2]
TINY = {"width": 64, "height": 32, "patch": 8, "enc_dim": 32, "enc_heads": 2, "enc_layers": 2, "dec_layers": 1,
        "pred_dim": 32, "pred_heads": 2, "pred_layers": 1, "history": 1, "action_emb": 8, "proprio_emb": 8,
        "ae_share": 0.5}


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """A tiny DINO-WM trained on 8 generated box_pushing episodes of 10 frames (2 + 2 epochs of 30 steps)."""
    torch.set_num_threads(1)
    root = tmp_path_factory.mktemp("dinowm-plan")
    generate(DatagenConfig(task="box_pushing", episodes=8, frames=10, out=str(root / "box")), progress=False)
    cfg = TrainConfig(kind="dinowm", k=2, epochs=4, steps_per_epoch=30, batch_size=16, lr=3e-3, warmup_steps=3,
                      val_windows=8, net=TINY, threads=1)
    result = train(root / "box", root / "run", cfg, task="box_pushing", progress=False)
    return load_dinowm(result.model_path), result.model_path


def demo_sim(seed: int = 0) -> Simulator:
    sim = Simulator("box_pushing", seed)
    sim.reset(state="demo")
    return sim


def test_the_goal_image_shows_the_box_at_the_goal_pose_and_the_pusher_behind_it():
    sim = demo_sim(3)
    w = sim.world
    _, mask = box_body(w)
    ref = w.particles()[mask]
    before = w.get_state()
    spec = FrameSpec(width=64, height=32)
    start_left, _ = FrameRenderer(spec)(w)
    target = ref[:, :2].mean(0) + np.array([-0.06, 0.025])
    goal = render_goal(w, spec, ref, target, math.radians(-8.0))
    # the goal world's own particles are at the goal pose (the judge's convention)
    xy, yaw = rigid_pose(ref, goal.box_points)
    assert np.linalg.norm(xy - target) < 1e-3 and abs(math.degrees(yaw) + 8.0) < 1.0, (xy, target, yaw)
    assert abs(goal.box_points[:, 2].mean() - ref[:, 2].mean()) < 1e-3  # resting at its height, not lifted
    # the pusher: behind the box along the start-to-goal direction, clear of it
    u = (target - ref[:, :2].mean(0)) / np.linalg.norm(target - ref[:, :2].mean(0))
    tool = goal.proprio.reshape(-1, 3)[0]
    assert (tool[:2] - target) @ u < 0 and abs(u[0] * (tool[1] - target[1]) - u[1] * (tool[0] - target[0])) < 1e-6
    radius = sim.world.spec.meta["tool_radius"]
    assert np.linalg.norm(goal.box_points[:, :2] - tool[:2], axis=1).min() > radius
    assert tool[2] == pytest.approx(w.tool_pos()[0, 2])
    # rendered at the spec, different from the start; the episode's world untouched
    assert goal.left.shape == goal.right.shape == (32, 64, 3) and goal.left.dtype == np.uint8
    assert np.abs(goal.left.astype(int) - start_left).mean() > 1.0
    np.testing.assert_array_equal(w.get_state(), before)
    with pytest.raises(ValueError, match="reference"):
        render_goal(w, spec, ref[:10], target, 0.0)


def test_the_planner_stays_within_the_limits_and_is_deterministic(tiny):
    wm, _ = tiny
    sim = demo_sim()
    w = sim.world
    # the pusher 1 cm inside the workspace's low-y edge: sampled paths would leave it without the projection
    w.place_tool(0, np.array([0.46, -0.31, 0.004]))
    cfg = LatentPlanConfig(samples=12, horizon=4, iterations=2, elites=3, noise_sigma=0.02, max_step=0.015)
    left, right = FrameRenderer(FrameSpec(width=64, height=32))(w)
    p0 = w.tool_pos().reshape(-1)
    plans = []
    for seed in (0, 0, 1):
        planner = LatentPlanner(wm.net, LatentPlanConfig(**{**cfg.__dict__, "seed": seed}))
        planner.set_goal(left, right, p0 + np.array([-0.05, 0.0, 0.0], np.float32))
        first = planner.command(left, right, p0)
        plans.append(first.actions)
        for result in (first, planner.command(left, right, p0)):
            a = torch.cat([result.samples, result.actions[None]])  # (B + 1, H, A)
            assert float(a[..., :2].abs().max()) <= 0.015 + 1e-7 and float(a[..., 2].abs().max()) == 0.0
            path = torch.from_numpy(p0) + a.cumsum(1)
            assert float(path[..., 1].min()) >= cfg.workspace_low[1] - 1e-6
            assert result.costs.shape == (12,) and torch.isfinite(result.costs).all()
            assert result.action.shape == (3,) and len(result.iteration_costs) == 2 and result.compute_s > 0
    assert torch.equal(plans[0], plans[1]) and not torch.equal(plans[0], plans[2])
    # the projection really engaged: unclipped, some sampled step would have taken y past the edge
    raw = torch.full((1, 4, 3), -0.015)
    assert float((torch.from_numpy(p0) + planner.feasible(raw, torch.from_numpy(p0)).cumsum(1))[0, -1, 1]) == \
        pytest.approx(cfg.workspace_low[1], abs=1e-6)


def test_frames_of_the_wrong_size_and_other_checkpoints_are_refused(tiny, tmp_path):
    wm, _ = tiny
    planner = LatentPlanner(wm.net, LatentPlanConfig())
    good = np.zeros((32, 64, 3), np.uint8)
    with pytest.raises(ValueError, match=r"left frame must be \(32, 64, 3\) uint8"):
        planner.set_goal(np.zeros((128, 256, 3), np.uint8), good, np.zeros(3))
    with pytest.raises(ValueError, match="right frame"):
        planner.set_goal(good, good.astype(np.float32), np.zeros(3))
    with pytest.raises(ValueError, match="proprio"):
        planner.set_goal(good, good, np.zeros(6))
    with pytest.raises(RuntimeError, match="set_goal"):
        planner.command(good, good, np.zeros(3))
    net = ParticleFormer(ParticleFormerConfig(materials=(1,), action_dim=3, d_model=32, n_heads=2))
    path = save_checkpoint(tmp_path / "pf.pt", make_checkpoint(net, name="pf", kind="particleformer",
                                                               arch="particleformer"))
    with pytest.raises(ValueError, match="needs a dinowm checkpoint.*particleformer"):
        load_dinowm(path)
    with pytest.raises(ValueError, match="needs a dinowm checkpoint"):
        run_latent_box_episode(load_world_model(path), LatentPlanConfig(), seed=0, max_steps=1)
    with pytest.raises(ValueError, match="elites"):
        LatentPlanConfig(samples=4, elites=5)
    with pytest.raises(ValueError, match="objective"):
        LatentPlanConfig(objective="mean")


def test_the_latent_cost_of_a_world_pushed_to_the_goal_is_below_the_start(tiny):
    """A scripted push moves the box; the goal image rendered for the pose it reached (from the
    start state) is closer in feature space to the pushed world's frames than the start's are."""
    wm, _ = tiny
    sim = demo_sim()
    w = sim.world
    spec = FrameSpec(width=64, height=32)
    camera = FrameRenderer(spec)
    _, mask = box_body(w)
    ref = w.particles()[mask]
    start_state = w.get_state()
    start_frames, start_p = camera(w), w.tool_pos().reshape(-1)
    for _ in range(9):  # the pusher is 8 cm beyond the box: 13.5 cm towards it pushes the box about 6 cm
        sim.command("left", "ee_delta", np.array([-0.015, 0.0, 0.0]))
        sim.step()
    xy, yaw = rigid_pose(ref, w.particles()[mask])
    assert np.linalg.norm(xy - ref[:, :2].mean(0)) > 0.03  # the box really moved
    pushed_frames, pushed_p = camera(w), w.tool_pos().reshape(-1)
    w.set_state(start_state)
    goal = render_goal(w, spec, ref, xy, yaw)
    planner = LatentPlanner(wm.net, LatentPlanConfig())
    planner.set_goal(goal.left, goal.right, goal.proprio)
    assert planner.frame_cost(goal.left, goal.right, goal.proprio) == pytest.approx(0.0, abs=1e-9)
    at_goal = planner.frame_cost(*pushed_frames, pushed_p)
    at_start = planner.frame_cost(*start_frames, start_p)
    assert at_goal < 0.3 * at_start, (at_goal, at_start)


def test_one_closed_loop_episode_runs_on_the_real_simulator(tiny):
    wm, _ = tiny
    settings = PlannerSettings(samples=8, iterations=1, horizon=3, http_port=0)
    config = latent_plan_config(settings)
    assert (config.samples, config.horizon, config.iterations, config.max_step) == (8, 3, 1, 0.02)
    assert config.workspace_low[0] >= 0.15 and config.workspace_high[1] <= 0.32  # the table's, inside the planner's
    r = run_latent_box_episode(wm, config, seed=0, goal=(0.05, 0.0, 0.0), max_steps=3, settle_periods=1)
    assert isinstance(r, EpisodeResult)
    assert r.steps == 3 and not r.reached and r.planner_state == "planning"
    assert r.start_error_m == pytest.approx(0.05, abs=2e-3)  # the drawn goal, judged on the ground truth
    assert math.isfinite(r.position_error_m) and math.isfinite(r.yaw_error_deg) and r.plan_s > 0
    again = run_latent_box_episode(wm, config, seed=0, goal=(0.05, 0.0, 0.0), max_steps=3, settle_periods=1)
    assert (again.position_error_m, again.yaw_error_deg) == (r.position_error_m, r.yaw_error_deg)  # seeded


def test_the_bench_skips_a_missing_dinowm_checkpoint_with_a_note(tmp_path):
    out = subprocess.run([sys.executable, str(REPO / "bench/closed_loop.py"), "--models", "dinowm", "--goals", "1",
                          "--checkpoint-dir", str(tmp_path)], capture_output=True, text=True, timeout=120, cwd=REPO)
    assert out.returncode == 0, out.stderr
    assert f"dinowm: skipped (no checkpoint at {tmp_path}/dinowm/model.pt)" in out.stdout

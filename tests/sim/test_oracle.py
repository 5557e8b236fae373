"""The simulator as a planning model: its rollout is what stepping the live world then does."""

import numpy as np
import pytest
import torch

from services.sim.oracle import SimOracle
from services.sim.simulator import Simulator


def demo_sim() -> Simulator:
    sim = Simulator("box_pushing", seed=3)
    sim.reset(state="demo")
    return sim


def push_actions(b: int, h: int, seed: int = 0) -> np.ndarray:
    """(B, H, 3) float32 pushes towards the box (-x) with random sideways components."""
    rng = np.random.default_rng(seed)
    u = np.zeros((b, h, 3), np.float32)
    u[..., 0] = -0.02
    u[..., 1] = rng.uniform(-0.01, 0.01, (b, h))
    return u


def test_rollout_equals_stepping_the_world_and_leaves_it_untouched() -> None:
    sim = demo_sim()
    w = sim.world
    oracle = SimOracle(w, max_step=sim.max_step)
    u = push_actions(3, 6)
    before, state = w.particles(), w.get_state()
    pred = oracle.rollout(w.particles()[None], w.material, w.tool_points()[None], w.tool_arm, u)
    assert pred.shape == (3, 6, len(w.material), 3) and pred.dtype == torch.float32
    np.testing.assert_array_equal(w.particles(), before)  # the live world was not stepped
    np.testing.assert_array_equal(w.get_state(), state)
    assert float((pred[:, -1, :, 0].mean(1) - before[:, 0].mean()).min()) < -0.02  # the box was pushed
    for i in (2, 0):  # each sample from the same (deterministic) start
        sim.reset(state="demo")
        for t in range(6):
            sim.command("left", "ee_delta", u[i, t])
            sim.step()
            np.testing.assert_array_equal(sim.world.particles(), pred[i, t].numpy())


def test_rollout_clips_like_the_simulator() -> None:
    sim = demo_sim()
    oracle = SimOracle(sim.world, max_step=0.01)
    sim.max_step = 0.01
    u = np.zeros((1, 3, 3), np.float32)
    u[..., 0] = -0.04  # four times the step limit
    w = sim.world
    pred = oracle.rollout(w.particles(), w.material, w.tool_points(), w.tool_arm, u)
    for t in range(3):
        sim.command("left", "ee_delta", u[0, t])
        sim.step()
    np.testing.assert_array_equal(sim.world.particles(), pred[0, -1].numpy())


def test_rollout_refuses_points_that_are_not_the_live_state() -> None:
    sim = demo_sim()
    w = sim.world
    oracle = SimOracle(w)
    shifted = w.particles() + np.float32([0.01, 0.0, 0.0])
    with pytest.raises(ValueError, match="live world"):
        oracle.rollout(shifted[None], w.material, w.tool_points()[None], w.tool_arm, push_actions(1, 2))
    with pytest.raises(ValueError, match="actions"):
        oracle.rollout(w.particles()[None], w.material, w.tool_points()[None], w.tool_arm, np.zeros((1, 2, 6)))
    with pytest.raises(ValueError, match="max_step"):
        SimOracle(w, max_step=0.0)

"""The simulated arm keeps its own boundary and speed whatever it is sent (not only the bridge's fence)."""

from __future__ import annotations

import numpy as np

from services.sim.simulator import ARM_LIMIT_HI, Simulator


def test_a_target_past_the_boundary_stops_at_it():
    sim = Simulator("box_pushing", seed=0)
    arm = sim.arms[0]
    for _ in range(30):
        sim.command(arm, "ee_target", np.array([0.95, 0.0, 0.1]), speed=0.5)
        sim.step()
    x = sim.world.tool_pos()[0]
    assert x[0] <= ARM_LIMIT_HI[0] + 1e-6 and x[0] > ARM_LIMIT_HI[0] - 0.01  # went there, not past


def test_deltas_neither_cross_the_boundary_nor_exceed_the_step_limit():
    sim = Simulator("box_pushing", seed=0, max_step=0.05)
    arm = sim.arms[0]
    before = sim.world.tool_pos()[0].copy()
    sim.command(arm, "ee_delta", np.array([0.0, 0.3, 0.0]))  # 30 cm in one period
    sim.step()
    moved = sim.world.tool_pos()[0] - before
    assert np.linalg.norm(moved) <= 0.05 + 1e-6
    for _ in range(40):
        sim.command(arm, "ee_delta", np.array([0.05, 0.0, 0.0]))
        sim.step()
    assert sim.world.tool_pos()[0][0] <= ARM_LIMIT_HI[0] + 1e-6

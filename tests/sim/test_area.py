"""The paper's sweeping test (services/sim/area.py): a disc beyond the pile, judged by the share inside."""

import math

import numpy as np
import pytest

from services.sim.area import (AREA_MAX_START_SHARE, AREA_OFFSET, AREA_RADIUS, AREA_SPREAD_DEG, Area, area_goal,
                               grains_of)
from services.sim.simulator import Simulator


def test_share_inside_counts_the_grains_within_the_radius_in_xy():
    area = Area(np.array([0.1, -0.2]), 0.05)
    pts = np.array([[0.1, -0.2, 0.3], [0.149, -0.2, 0.0], [0.151, -0.2, 0.0], [0.1, -0.1, 0.0]])
    assert area.share_inside(pts) == pytest.approx(0.5)
    assert area.share_inside(pts[:, :2]) == pytest.approx(0.5)


def test_fill_covers_the_disc_evenly():
    area = Area(np.array([0.0, 0.3]), AREA_RADIUS)
    pts = area.fill(100, 0.005)
    assert pts.shape == (100, 3) and pts.dtype == np.float32
    assert area.share_inside(pts) == 1.0
    np.testing.assert_allclose(pts[:, 2], 0.005)
    np.testing.assert_allclose(pts[:, :2].mean(0), area.centre, atol=0.01)
    # even: each quadrant holds about a quarter; no two points closer than a fifth of the mean spacing
    q = np.arctan2(pts[:, 1] - 0.3, pts[:, 0]) // (math.pi / 2)
    assert np.bincount((q + 2).astype(int), minlength=4).min() >= 20
    d = np.linalg.norm(pts[:, None, :2] - pts[None, :, :2], axis=2) + np.eye(100)
    spacing = math.sqrt(math.pi * AREA_RADIUS ** 2 / 100)
    assert d.min() > 0.2 * spacing


@pytest.mark.parametrize("seed", (100, 104, 109))
def test_the_area_lies_beyond_the_pile_away_from_the_rope(seed):
    goal, area = area_goal(seed, 0.005)
    sim = Simulator("rope_sweeping", seed, layout="test")
    grains = grains_of(sim)
    mid, centroid = sim.world.tool_points()[:, :2].mean(0), grains[:, :2].mean(0)
    assert np.linalg.norm(area.centre - centroid) == pytest.approx(AREA_OFFSET, abs=1e-6)
    away, to_area = centroid - mid, area.centre - centroid
    angle = math.degrees(math.acos(np.dot(away, to_area) / np.linalg.norm(away) / np.linalg.norm(to_area)))
    assert angle <= AREA_SPREAD_DEG + 1e-6
    assert area.share_inside(grains) < AREA_MAX_START_SHARE
    assert len(goal.points) == len(grains) and area.share_inside(goal.points) == 1.0
    again, same = area_goal(seed, 0.005)
    np.testing.assert_array_equal(again.points, goal.points)
    np.testing.assert_array_equal(same.centre, area.centre)
    # a share margin asks the planner for more of the grains in the same disc; the judge's area is unchanged
    wider, judged = area_goal(seed, 0.005, 0.1)
    assert wider.area.tolist() == [*goal.area[:3], pytest.approx(goal.area[3] + 0.1)]
    np.testing.assert_array_equal(judged.centre, area.centre)
    assert area_goal(seed, 0.005, 0.5)[0].area[3] == 1.0


def test_a_straight_sweep_of_the_rope_brings_grains_into_the_area():
    """Reachable by construction: both grippers moved 21 cm towards the area raise the share inside."""
    _, area = area_goal(102, 0.005)
    sim = Simulator("rope_sweeping", 102, layout="test")
    start = area.share_inside(grains_of(sim))
    mid = sim.world.tool_points()[:, :2].mean(0)
    d = (area.centre - mid) / np.linalg.norm(area.centre - mid)
    for _ in range(14):
        for arm in sim.arms:
            sim.command(arm, "ee_delta", 0.015 * np.array([d[0], d[1], 0.0]))
        sim.step()
    assert area.share_inside(grains_of(sim)) > start + 0.3

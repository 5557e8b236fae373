"""Planning on a particle subset (services/planner/subset.py): the model sees at most K particles
per object, the cost sees every particle moved with them."""

from __future__ import annotations

import math

import pytest
import torch

from services.planner.dynamics import ContactGate, Dynamics
from services.planner.state import PlanState
from services.planner.subset import ParticleSubset, Reduction, planning_dynamics
from tests.planner.helpers import grid_snapshot


def two_objects(material: int) -> PlanState:
    """Two 6 x 6 patches of ``material``, objects 0 and 1, 10 cm apart in x, jittered by up to 1 mm
    (no two kept particles equally near any other)."""
    state = PlanState.from_snapshot(grid_snapshot(6, material=material))
    jitter = (torch.rand(72, 3, generator=torch.Generator().manual_seed(0)) - 0.5) * 0.002
    other = state.points + torch.tensor([0.1, 0.0, 0.0])
    return PlanState(torch.cat([state.points, other]) + jitter, torch.cat([state.material, state.material]),
                     torch.cat([state.object_id, state.object_id + 1]), state.ee_points, state.ee_arm)


def turned(points: torch.Tensor, yaw: float, shift: tuple[float, float, float]) -> torch.Tensor:
    c, s = math.cos(yaw), math.sin(yaw)
    rot = torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return points @ rot.T + torch.tensor(shift)


class Recorder(Dynamics):
    """Turns object 0 by 0.2 rad and shifts object 1 by +2 cm in y per step; records what it was given."""

    name = "recorder"

    def __init__(self) -> None:
        self.seen: list[PlanState] = []

    def __call__(self, state, actions):
        self.seen.append(state)
        b, h, _ = actions.shape
        steps = []
        for t in range(1, h + 1):
            x = state.points.clone()
            first = state.object_id == state.object_id.min()
            x[first] = turned(x[first], 0.2 * t, (0.0, 0.0, 0.0))
            x[~first] += torch.tensor([0.0, 0.02 * t, 0.0])
            steps.append(x)
        return torch.stack(steps)[None].expand(b, -1, -1, -1)  # (B, H, N, 3)


def test_a_rigid_body_follows_the_rigid_motion_of_its_kept_particles() -> None:
    state = two_objects(material=1)
    subset = ParticleSubset(Recorder(), k=8)
    out = subset(state, torch.zeros(3, 2, 3))
    seen = subset.dynamics.seen[0]
    assert len(seen.points) == 16 and torch.bincount(seen.object_id).tolist() == [8, 8]
    assert out.shape == (3, 2, 72, 3)
    first = state.object_id == 0
    for t in range(2):  # every particle, kept or not, moved exactly as the body
        torch.testing.assert_close(out[0, t, first], turned(state.points[first], 0.2 * (t + 1), (0, 0, 0)),
                                   atol=1e-5, rtol=0)
        torch.testing.assert_close(out[0, t, ~first], state.points[~first] + torch.tensor([0.0, 0.02 * (t + 1), 0.0]),
                                   atol=1e-5, rtol=0)


def test_a_deformable_particle_follows_its_nearest_kept_particle_of_the_same_object() -> None:
    state = two_objects(material=2)
    red = Reduction(state, 5)
    kept = red.state.points
    motion = torch.arange(len(kept), dtype=torch.float32)[:, None] * torch.tensor([0.0, 0.0, 0.001])  # one per slot
    out = red.expand((kept + motion)[None, None])[0, 0]  # (N, 3)
    for i in range(len(state.points)):
        same = red.state.object_id == state.object_id[i]
        dist = torch.linalg.norm(kept - state.points[i], dim=1).masked_fill(~same, math.inf)
        torch.testing.assert_close(out[i], state.points[i] + motion[int(dist.argmin())])
    torch.testing.assert_close(out[red.index], kept + motion)  # the kept ones as predicted
    # nearest across the gap would be the other patch's for none of them: both objects moved by their own
    assert set(red.state.object_id[red.nearest].tolist()) == {0, 1}
    assert bool((red.state.object_id[red.nearest] == state.object_id).all())


def test_the_subset_is_chosen_once_per_state_and_spread_over_the_object() -> None:
    state = two_objects(material=2)
    subset = ParticleSubset(Recorder(), k=6)
    subset(state, torch.zeros(2, 1, 3))
    first = subset.last
    subset(state, torch.zeros(2, 1, 3))
    assert subset.last is first  # the same reduction for every iteration of a step
    patch = first.state.points[first.state.object_id == 0]
    full = state.points[state.object_id == 0]
    # farthest-point sampling reaches the patch's corners: the subset spans (nearly) the whole extent
    span, full_span = patch.amax(0) - patch.amin(0), full.amax(0) - full.amin(0)
    assert bool((span[:2] >= 0.8 * full_span[:2]).all())
    subset(PlanState.from_snapshot(grid_snapshot(6, material=2)), torch.zeros(2, 1, 3))
    assert subset.last is not first


def test_objects_within_the_budget_go_to_the_model_whole() -> None:
    state = two_objects(material=2)
    inner = Recorder()
    subset = ParticleSubset(inner, k=36)
    subset(state, torch.zeros(1, 1, 3))
    assert inner.seen[0] is state and subset.last is None
    assert planning_dynamics(inner, 0.0, 0) is inner  # both off: the model itself
    gated = planning_dynamics(inner, 0.01, 8)
    assert isinstance(gated, ContactGate) and isinstance(gated.dynamics, ParticleSubset)
    for bad in (0, 3, 2.5, True):
        with pytest.raises(ValueError, match="ParticleSubset.k"):
            ParticleSubset(inner, bad)

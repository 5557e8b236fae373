"""MPPI: quality on seeded toy problems with known optima, plus its mechanics."""

from __future__ import annotations

import math

import pytest
import torch

from services.planner.mppi import MPPI, MPPIConfig
from services.planner.toys import PointMass, PushedDisc


def closed_loop(problem, config: MPPIConfig, steps: int) -> tuple[torch.Tensor, MPPI]:
    planner = MPPI(problem.rollout, problem.cost, config)
    state = problem.initial_state()
    for _ in range(steps):
        result = planner.command(state)
        state = problem.step(state[None], result.action[None])[0]
    return state, planner


@pytest.mark.parametrize("seed", [0, 1])
def test_point_mass_arrives_and_stops(seed: int) -> None:
    problem = PointMass()
    config = MPPIConfig(
        horizon=10, num_samples=64, action_dim=2, noise_sigma=0.05, action_low=-0.05,
        action_high=0.05, iterations=2, seed=seed,
    )
    state, _ = closed_loop(problem, config, steps=60)
    assert problem.distance(state) < 0.1  # started 1.12 away
    assert float(torch.linalg.norm(state[2:])) < 0.05  # and braked


@pytest.mark.parametrize("seed", [0, 1])
def test_pushed_disc_goes_round_and_pushes_to_goal(seed: int) -> None:
    problem = PushedDisc()
    config = MPPIConfig(
        horizon=10, num_samples=64, action_dim=2, noise_sigma=0.03, action_low=-0.03,
        action_high=0.03, iterations=3, seed=seed,
    )
    start = problem.distance(problem.initial_state())
    state, _ = closed_loop(problem, config, steps=60)
    assert problem.distance(state) < 0.1 * start


def test_more_iterations_do_not_plan_worse() -> None:
    problem = PushedDisc()
    state = problem.initial_state()
    costs = {}
    for iterations in (1, 4):
        config = MPPIConfig(horizon=10, num_samples=32, action_dim=2, noise_sigma=0.03,
                            action_low=-0.03, action_high=0.03, iterations=iterations, seed=3)
        costs[iterations] = MPPI(problem.rollout, problem.cost, config).command(state).best_cost
    assert costs[4] <= costs[1]


def test_samples_are_bounded_and_include_zero_and_warm_start() -> None:
    problem = PointMass()
    config = MPPIConfig(horizon=6, num_samples=16, action_dim=2, noise_sigma=1.0,
                        action_low=(-0.1, -0.2), action_high=(0.3, 0.2), iterations=1)
    planner = MPPI(problem.rollout, problem.cost, config)
    state = problem.initial_state()
    first = planner.command(state)
    warm = planner.plan  # shifted by one step, zero at the end
    assert torch.allclose(warm[:-1], first.actions[1:])
    assert torch.all(warm[-1] == 0)
    second = planner.command(state)
    samples = second.samples
    assert samples.shape == (16, 6, 2)
    assert torch.all(samples[..., 0] >= -0.1) and torch.all(samples[..., 0] <= 0.3)
    assert torch.all(samples[..., 1].abs() <= 0.2 + 1e-7)
    assert torch.all(samples[0] == 0)
    assert torch.allclose(samples[1], warm)
    assert math.isclose(float(second.weights.sum()), 1.0, rel_tol=1e-5)
    assert second.action.shape == (2,) and second.actions.shape == (6, 2)
    assert second.predicted.shape == (1, 6, 4)  # the plan's own rollout


def test_shift_fill_last_repeats_the_final_step() -> None:
    problem = PointMass()
    config = MPPIConfig(horizon=4, num_samples=8, action_dim=2, noise_sigma=0.05,
                        action_low=-0.05, action_high=0.05, iterations=1, shift_fill="last")
    planner = MPPI(problem.rollout, problem.cost, config)
    result = planner.command(problem.initial_state())
    assert torch.allclose(planner.plan[-1], result.actions[-1])
    planner.reset()
    assert torch.all(planner.plan == 0)


def test_smoothing_correlates_consecutive_steps() -> None:
    def correlation(smoothing: float) -> float:
        config = MPPIConfig(horizon=20, num_samples=512, action_dim=1, noise_sigma=1.0,
                            smoothing=smoothing, action_low=-10, action_high=10)
        noise = MPPI(lambda s, a: a, lambda s, a, p: a.sum((1, 2)), config)._noise(torch.ones(1))
        a, b = noise[:, :-1].flatten(), noise[:, 1:].flatten()
        return float(torch.corrcoef(torch.stack([a, b]))[0, 1])

    assert abs(correlation(0.0)) < 0.1
    assert 0.7 < correlation(0.8) < 0.9


def test_nonfinite_costs_get_zero_weight() -> None:
    def cost(state, actions, prediction):
        c = (actions**2).sum((1, 2))
        c[2::2] = math.nan  # half the samples blow up
        return c

    config = MPPIConfig(horizon=3, num_samples=10, action_dim=3, iterations=2)
    result = MPPI(lambda s, a: a, cost, config).command(None)
    assert result.nonfinite == 2 * 4
    assert torch.all(result.weights[2::2] == 0)
    assert torch.isfinite(result.actions).all()


def test_seed_makes_plans_reproducible() -> None:
    problem = PushedDisc()
    config = MPPIConfig(horizon=5, num_samples=16, action_dim=2, noise_sigma=0.03,
                        action_low=-0.03, action_high=0.03, seed=7)
    a = MPPI(problem.rollout, problem.cost, config).command(problem.initial_state()).actions
    b = MPPI(problem.rollout, problem.cost, config).command(problem.initial_state()).actions
    assert torch.equal(a, b)


@pytest.mark.parametrize(
    "field, value",
    [("horizon", 0), ("num_samples", 2), ("smoothing", 1.0), ("temperature", 0.0),
     ("sigma_decay", 0.0), ("shift_fill", "wrap"), ("noise_sigma", (0.1, 0.1)),
     ("action_low", 0.1), ("iterations", 0)],
)
def test_config_rejects_bad_values_naming_the_field(field: str, value) -> None:
    with pytest.raises(ValueError, match=field):
        MPPIConfig(**{field: value})

"""Model Predictive Path Integral control over end-effector action sequences.

Paper section 3.4: at each control step sample action sequences over a horizon H, roll them out
with the learned world model and take the exponentially weighted average (Williams et al. 2017,
"Information theoretic MPC for model-based reinforcement learning", Algorithm 2).

The planner never owns the world: it is given a ``dynamics`` callable that rolls a batch of
action sequences out from a state and a ``cost`` callable that scores the rollouts. What the
dynamics returns (a toy state trajectory, or predicted particle clouds) is opaque to this module;
it is only handed to the cost and returned for the chosen plan.

Shape legend: B samples, H horizon, A action width (3 per arm).
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import torch

log = logging.getLogger(__name__)

# dynamics(state, actions (B, H, A)) -> prediction (B, ...), opaque to MPPI (the planner's are
# ``services.planner.dynamics.Dynamics``; the toys' are plain functions)
Rollout = Callable[[Any, torch.Tensor], Any]
# cost(state, actions (B, H, A), prediction) -> (B,)
Cost = Callable[[Any, torch.Tensor, Any], torch.Tensor]

#: the stages of a ``command`` call that ``PlanResult.stages`` times
STAGES = ("sample", "rollout", "cost", "update")


def _as_tuple(value: float | Sequence[float], width: int, name: str) -> tuple[float, ...]:
    if isinstance(value, (int, float)):
        return (float(value),) * width
    out = tuple(float(v) for v in value)
    if len(out) != width:
        raise ValueError(f"MPPIConfig.{name} has {len(out)} entries, expected action_dim={width}")
    return out


@dataclass
class MPPIConfig:
    """MPPI settings.

    Attributes:
        horizon: H, steps per action sequence (one step = one control period).
        num_samples: B, sequences sampled per refinement iteration (two of them are the zero
            sequence and the current plan, so B >= 3).
        action_dim: A, 3 per arm (end-effector displacement in metres per step).
        noise_sigma: standard deviation of the sampling noise per action dimension (m/step).
        smoothing: temporal correlation of the noise in [0, 1): the noise is an AR(1) process
            ``e_h = smoothing * e_{h-1} + sqrt(1 - smoothing^2) * n_h`` so each step keeps the
            marginal std ``noise_sigma`` while consecutive steps are correlated.
        temperature: lambda in the path-integral weights ``exp(-(c - min c) / (lambda * s))``
            where ``s`` is the std of the finite costs of the batch, which makes lambda unitless.
        iterations: refinement iterations per ``command`` call; each re-centres the samples on
            the plan of the previous one.
        sigma_decay: factor on the noise std after each refinement iteration.
        action_low, action_high: box bounds per action dimension (the robot's step limits).
        shift_fill: what enters the end of the plan on warm start: "zero" or "last" (repeat the
            last step).
        seed: seed of the sampling generator (None: nondeterministic).
        device: torch device of the samples.
    """

    horizon: int = 5
    num_samples: int = 64
    action_dim: int = 3
    noise_sigma: float | Sequence[float] = 0.01
    smoothing: float = 0.5
    temperature: float = 0.1
    iterations: int = 3
    sigma_decay: float = 0.7
    action_low: float | Sequence[float] = -0.02
    action_high: float | Sequence[float] = 0.02
    shift_fill: str = "zero"
    seed: int | None = 0
    device: str = "cpu"

    def __post_init__(self) -> None:
        for name in ("horizon", "action_dim", "iterations"):
            value = getattr(self, name)
            if not isinstance(value, int) or value < 1:
                raise ValueError(f"MPPIConfig.{name} must be an int >= 1, got {value!r}")
        if not isinstance(self.num_samples, int) or self.num_samples < 3:
            raise ValueError(f"MPPIConfig.num_samples must be an int >= 3, got {self.num_samples!r}")
        if not 0.0 <= self.smoothing < 1.0:
            raise ValueError(f"MPPIConfig.smoothing must be in [0, 1), got {self.smoothing!r}")
        if not self.temperature > 0.0:
            raise ValueError(f"MPPIConfig.temperature must be > 0, got {self.temperature!r}")
        if not 0.0 < self.sigma_decay <= 1.0:
            raise ValueError(f"MPPIConfig.sigma_decay must be in (0, 1], got {self.sigma_decay!r}")
        if self.shift_fill not in ("zero", "last"):
            raise ValueError(f"MPPIConfig.shift_fill must be 'zero' or 'last', got {self.shift_fill!r}")
        sigma = _as_tuple(self.noise_sigma, self.action_dim, "noise_sigma")
        low = _as_tuple(self.action_low, self.action_dim, "action_low")
        high = _as_tuple(self.action_high, self.action_dim, "action_high")
        if any(not s > 0.0 for s in sigma):
            raise ValueError(f"MPPIConfig.noise_sigma must be > 0, got {self.noise_sigma!r}")
        if any(not lo <= 0.0 <= hi for lo, hi in zip(low, high)):
            raise ValueError(
                f"MPPIConfig.action_low/action_high must bracket 0, got {self.action_low!r}, {self.action_high!r}"
            )


@dataclass
class PlanResult:
    """One ``command`` call's outcome.

    Attributes:
        action: (A,) first action of the plan, the one to send now.
        actions: (H, A) the whole plan.
        costs: (B,) costs of the last iteration's samples (inf where the cost was not finite).
        weights: (B,) their path-integral weights (sum 1).
        samples: (B, H, A) the last iteration's samples (index 0 zero, index 1 previous plan,
            then the proposals, if any).
        predicted: the dynamics' prediction for the plan (batch of one), e.g. (1, H, N, 3).
        plan_cost: cost of the plan itself.
        best_cost: lowest sample cost seen over all iterations.
        iteration_costs: best sample cost per iteration.
        compute_s: wall time of the call.
        nonfinite: samples whose cost was not finite, over all iterations.
        stages: wall time (s) of the call by stage, over all iterations and the plan's evaluation:
            ``sample`` (noise, proposals, clipping), ``rollout`` (the dynamics call), ``cost``
            (the cost call) and ``update`` (weights and the new plan); ``compute_s`` minus their
            sum is the rest of the call (Python between the stages).
    """

    action: torch.Tensor
    actions: torch.Tensor
    costs: torch.Tensor
    weights: torch.Tensor
    samples: torch.Tensor
    predicted: Any
    plan_cost: float
    best_cost: float
    iteration_costs: list[float] = field(default_factory=list)
    compute_s: float = 0.0
    nonfinite: int = 0
    stages: dict[str, float] = field(default_factory=dict)


class MPPI:
    """Sampling-based MPC (MPPI) with smoothed noise, warm start and refinement iterations.

    Args:
        dynamics: ``dynamics(state, actions (B, H, A)) -> prediction``.
        cost: ``cost(state, actions (B, H, A), prediction) -> (B,)`` tensor; None when every
            ``command`` call is handed its own (a planner whose cost changes with its goal).
        config: an ``MPPIConfig``.
        proposals: ``proposals(state) -> (E, H, A) | None``, action sequences evaluated beside the
            samples in every iteration (in place of samples 2..E+1), e.g. planned ways around an
            obstacle that random samples over a short horizon do not find.
    """

    def __init__(self, dynamics: Rollout, cost: Cost | None, config: MPPIConfig,
                 proposals: Callable[[Any], torch.Tensor | None] | None = None) -> None:
        self.dynamics = dynamics
        self.cost = cost
        self.config = config
        self.proposals = proposals
        c = config
        self._device = torch.device(c.device)
        kw = {"device": self._device, "dtype": torch.float32}
        self._sigma = torch.tensor(_as_tuple(c.noise_sigma, c.action_dim, "noise_sigma"), **kw)  # (A,)
        self._low = torch.tensor(_as_tuple(c.action_low, c.action_dim, "action_low"), **kw)  # (A,)
        self._high = torch.tensor(_as_tuple(c.action_high, c.action_dim, "action_high"), **kw)  # (A,)
        self._innovation = math.sqrt(1.0 - c.smoothing**2)
        self._generator = torch.Generator(device=self._device)
        if c.seed is not None:
            self._generator.manual_seed(c.seed)
        else:
            self._generator.seed()
        self._plan = torch.zeros(c.horizon, c.action_dim, **kw)  # (H, A)

    @property
    def plan(self) -> torch.Tensor:
        """(H, A) the current (warm-start) plan."""
        return self._plan.clone()

    def reset(self) -> None:
        """Forget the warm start (new goal or new episode); the sampling stream continues."""
        self._plan.zero_()

    def _noise(self, sigma: torch.Tensor) -> torch.Tensor:
        """(B, H, A) temporally smoothed Gaussian noise with marginal std ``sigma`` (A,)."""
        c = self.config
        white = torch.randn(
            c.num_samples, c.horizon, c.action_dim, generator=self._generator, device=self._device
        )  # (B, H, A)
        steps = [white[:, 0]]
        for h in range(1, c.horizon):
            steps.append(c.smoothing * steps[-1] + self._innovation * white[:, h])
        return torch.stack(steps, dim=1) * sigma  # (B, H, A)

    def _weights(self, costs: torch.Tensor) -> torch.Tensor:
        """(B,) path-integral weights of (B,) costs; non-finite costs get weight 0."""
        finite = torch.isfinite(costs)
        if not bool(finite.any()):
            raise RuntimeError("MPPI: every sample cost is non-finite")
        safe = torch.where(finite, costs, torch.zeros_like(costs))
        spread = safe[finite].std(unbiased=False) if int(finite.sum()) > 1 else safe.new_tensor(0.0)
        scale = self.config.temperature * torch.clamp(spread, min=1e-9)
        shifted = (safe - safe[finite].min()) / scale
        logits = torch.where(finite, -shifted, torch.full_like(costs, -math.inf))
        return torch.softmax(logits, dim=0)

    def _evaluate(self, state: Any, actions: torch.Tensor, cost: Cost,
                  stages: dict[str, float]) -> tuple[torch.Tensor, Any]:
        t0 = time.perf_counter()
        prediction = self.dynamics(state, actions)
        t1 = time.perf_counter()
        costs = torch.as_tensor(cost(state, actions, prediction), dtype=torch.float32)
        stages["rollout"] += t1 - t0
        stages["cost"] += time.perf_counter() - t1
        costs = costs.to(self._device).reshape(-1)
        if costs.shape[0] != actions.shape[0]:
            raise ValueError(f"cost returned {tuple(costs.shape)}, expected ({actions.shape[0]},)")
        return torch.where(torch.isfinite(costs), costs, torch.full_like(costs, math.inf)), prediction

    def _sample(self, sigma: torch.Tensor, extra: torch.Tensor | None) -> torch.Tensor:
        """(B, H, A) one iteration's samples about the plan, clipped to the action bounds."""
        samples = self._plan.unsqueeze(0) + self._noise(sigma)
        samples[0] = 0.0  # doing nothing is always a candidate
        samples[1] = self._plan  # so is the current plan (warm start)
        if extra is not None:  # and the caller's proposals (e.g. ways back to the object)
            e = min(int(extra.shape[0]), self.config.num_samples - 2)
            samples[2:2 + e] = extra[:e].to(samples)
        return torch.maximum(torch.minimum(samples, self._high), self._low)

    def command(self, state: Any, shift: bool = True, *, cost: Cost | None = None,
                proposals: torch.Tensor | None = None) -> PlanResult:
        """Plan from ``state`` and return the plan; the warm start is then shifted by one step.

        Args:
            state: whatever ``dynamics`` and ``cost`` take as the current state.
            shift: shift the plan after this call (False to re-plan from the same time step).
            cost: the cost for this call (default: the one given at construction).
            proposals: (E, H, A) sequences for this call (default: the constructor's ``proposals(state)``).

        Returns:
            A ``PlanResult`` whose ``action`` (A,) is to be applied now.
        """
        c = self.config
        t0 = time.perf_counter()
        sigma = self._sigma
        iteration_costs: list[float] = []
        nonfinite = 0
        stages = dict.fromkeys(STAGES, 0.0)
        cost = self.cost if cost is None else cost
        if cost is None:
            raise ValueError("MPPI.command needs a cost: none was given at construction")
        extra = proposals
        if extra is None and self.proposals is not None:
            extra = self.proposals(state)
        for _ in range(c.iterations):
            t_sample = time.perf_counter()
            samples = self._sample(sigma, extra)  # (B, H, A)
            stages["sample"] += time.perf_counter() - t_sample
            costs, _ = self._evaluate(state, samples, cost, stages)  # (B,)
            t_update = time.perf_counter()
            nonfinite += int((~torch.isfinite(costs)).sum())
            weights = self._weights(costs)  # (B,)
            self._plan = (weights[:, None, None] * samples).sum(dim=0)  # (H, A)
            iteration_costs.append(float(costs.min()))
            sigma = sigma * c.sigma_decay
            stages["update"] += time.perf_counter() - t_update
        plan_costs, predicted = self._evaluate(state, self._plan.unsqueeze(0), cost, stages)
        plan = self._plan.clone()
        if shift:
            fill = self._plan[-1:] if c.shift_fill == "last" else torch.zeros_like(self._plan[-1:])
            self._plan = torch.cat([self._plan[1:], fill], dim=0)
        if nonfinite:
            log.debug("MPPI: %d samples with non-finite cost", nonfinite)
        return PlanResult(
            action=plan[0].clone(),
            actions=plan,
            costs=costs,
            weights=weights,
            samples=samples,
            predicted=predicted,
            plan_cost=float(plan_costs[0]),
            best_cost=min(iteration_costs + [float(plan_costs[0])]),
            iteration_costs=iteration_costs,
            compute_s=time.perf_counter() - t0,
            nonfinite=nonfinite,
            stages=stages,
        )

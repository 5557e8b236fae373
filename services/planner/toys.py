"""Seeded toy control problems with known optima, for planner tests and the benchmark.

Both problems are batched torch dynamics with an explicit one-step function (what pytorch-mppi
takes) and a whole-sequence rollout (what ``MPPI`` takes), so two planners can be compared on
exactly the same problem.

Shape legend: B samples, H horizon, A action width, S state width.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch


@dataclass(frozen=True)
class PointMass:
    """A 2-D double integrator: state (x, y, vx, vy), action = velocity change per step.

    The optimum is to arrive at ``goal`` and stop there; the cost of a state is the squared
    distance to the goal plus a velocity term (so the planner must brake).
    """

    goal: tuple[float, float] = (1.0, 0.5)
    start: tuple[float, float] = (0.0, 0.0)
    velocity_weight: float = 0.1

    state_dim = 4
    action_dim = 2

    def initial_state(self) -> torch.Tensor:
        """(S,) the start state, at rest."""
        return torch.tensor([*self.start, 0.0, 0.0])

    def step(self, state: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """(B, S), (B, A) -> (B, S)."""
        velocity = state[:, 2:] + action
        return torch.cat([state[:, :2] + velocity, velocity], dim=1)

    def state_cost(self, state: torch.Tensor) -> torch.Tensor:
        """(B, S) -> (B,)."""
        goal = state.new_tensor(self.goal)
        return ((state[:, :2] - goal) ** 2).sum(1) + self.velocity_weight * (state[:, 2:] ** 2).sum(1)

    def rollout(self, state: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """(S,) or (B, S), (B, H, A) -> (B, H, S) states after each step."""
        x = state.expand(actions.shape[0], -1) if state.dim() == 1 else state
        out = []
        for h in range(actions.shape[1]):
            x = self.step(x, actions[:, h])
            out.append(x)
        return torch.stack(out, dim=1)

    def cost(self, state: torch.Tensor, actions: torch.Tensor, trajectory: torch.Tensor) -> torch.Tensor:
        """Summed state cost along (B, H, S) -> (B,)."""
        b, h, s = trajectory.shape
        return self.state_cost(trajectory.reshape(b * h, s)).reshape(b, h).sum(1)

    def distance(self, state: torch.Tensor) -> float:
        """Distance of a (S,) state's position to the goal."""
        return float(torch.linalg.norm(state[:2] - state.new_tensor(self.goal)))


@dataclass(frozen=True)
class PushedDisc:
    """A point pusher moves in the plane and pushes a disc of radius ``radius`` by contact.

    State (px, py, cx, cy): pusher and disc centre; action = pusher displacement per step. When
    the pusher ends a step inside the disc, the disc is pushed along the contact normal until
    they just touch (quasi-static pushing). The disc can only move when pushed, so the pusher
    must first go round behind it; the cost is the disc's squared distance to the goal plus a
    small shaping term drawing the pusher to the disc's rim.
    """

    goal: tuple[float, float] = (0.5, 0.3)
    start_pusher: tuple[float, float] = (0.25, -0.05)
    start_disc: tuple[float, float] = (0.0, 0.0)
    radius: float = 0.1
    approach_weight: float = 0.05

    state_dim = 4
    action_dim = 2

    def initial_state(self) -> torch.Tensor:
        """(S,) the start state."""
        return torch.tensor([*self.start_pusher, *self.start_disc])

    def step(self, state: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """(B, S), (B, A) -> (B, S)."""
        pusher = state[:, :2] + action
        disc = state[:, 2:]
        offset = disc - pusher  # (B, 2)
        dist = torch.linalg.norm(offset, dim=1, keepdim=True).clamp(min=1e-9)
        push = torch.clamp(self.radius - dist, min=0.0) * offset / dist
        return torch.cat([pusher, disc + push], dim=1)

    def state_cost(self, state: torch.Tensor) -> torch.Tensor:
        """(B, S) -> (B,)."""
        goal = state.new_tensor(self.goal)
        disc_err = ((state[:, 2:] - goal) ** 2).sum(1)
        gap = torch.linalg.norm(state[:, 2:] - state[:, :2], dim=1) - self.radius
        return disc_err + self.approach_weight * gap.clamp(min=0.0) ** 2

    rollout = PointMass.rollout
    cost = PointMass.cost

    def distance(self, state: torch.Tensor) -> float:
        """Distance of a (S,) state's disc to the goal."""
        return float(torch.linalg.norm(state[2:] - state.new_tensor(self.goal)))


class PushModel:
    """An analytic particle world model with the WorldModel rollout API (for tests and benches).

    Every object particle within ``radius`` of a tool point after a step is pushed out along the
    line from that tool point until it is ``radius`` away (quasi-static pushing of loose
    particles); tool points move by their arm's action. Known materials: rigid, granular, rope.

    Shape legend as in the WorldModel API: B samples, H horizon, N particles, M tool points.
    """

    kind = "analytic-push"
    materials = [1, 2, 3]

    def __init__(self, name: str = "push", radius: float = 0.03, n_arms: int = 1) -> None:
        self.name = name
        self.radius = radius
        self.action_dim = 3 * n_arms
        self.n_arms = n_arms

    @torch.no_grad()
    def rollout(self, points, material, ee_points, ee_arm, actions) -> torch.Tensor:
        """(B, N, 3), (N,), (B, M, 3), (M,), (B, H, A) -> (B, H, N, 3) particles after each step."""
        x = torch.as_tensor(points, dtype=torch.float32)
        tool = torch.as_tensor(ee_points, dtype=torch.float32)
        arm = torch.as_tensor(ee_arm).long()
        u = torch.as_tensor(actions, dtype=torch.float32)
        b, h, a = u.shape
        u = u.reshape(b, h, a // 3, 3)
        out = []
        for step in range(h):
            tool = tool + u[:, step][:, arm]  # (B, M, 3)
            for j in range(tool.shape[1]):  # M is small; one tool point at a time keeps memory O(BN)
                offset = x - tool[:, j : j + 1]  # (B, N, 3)
                offset = torch.cat([offset[..., :2], torch.zeros_like(offset[..., 2:])], dim=-1)
                dist = torch.linalg.norm(offset, dim=-1, keepdim=True).clamp(min=1e-9)
                x = x + torch.clamp(self.radius - dist, min=0.0) * offset / dist
            out.append(x)
        return torch.stack(out, dim=1)

"""Planning on fewer particles: the world model rolls out a farthest-point subset of each object,
and the rest of the object follows, so the cost still sees every particle.

A world-model step costs in proportion to its tokens (MLPs) and their square (attention), and the
planner's rollouts are nearly all of a planning step (``bench/planner.py``'s per-stage table). A
farthest-point subset of K particles per object keeps the object's extent and shape at a coarser
spacing; after the rollout every other particle of the object is moved with it:

- a rigid object (material ``RIGID``) by the least-squares rigid motion of its kept particles
  from the start to each predicted step (``services.worldmodel.rigid.rigid_fit``), as a model
  trained with ``rigid_points`` moves it;
- any other object by the displacement of its nearest kept particle of the same object
  (piecewise constant over the subset's cells).

So the clouds handed to the cost have the state's N particles and the cost is the one the full
rollout would be scored with; what changes is what the network was shown. The subset is chosen
once per planning state (``ParticleSubset.reduction`` keeps the last one) and is the same in every
iteration of a step. With ``return="cost"`` the rollout service scores the subset against the goal
cloud (``RemoteCosts``): MPPI's weights depend on cost differences over their spread, which a
sparser cloud's common offset does not move.

Legend: B samples, T returned steps, N particles, K kept per object, N' kept in all.
"""

from __future__ import annotations

import torch

from services.common.messages import RIGID
from services.planner.costs import RemoteCosts
from services.planner.dynamics import ContactGate, Dynamics, DynamicsWrapper, snapshot_of
from services.planner.state import PlanState
from services.worldmodel.rigid import farthest_points, rigid_fit


class Reduction:
    """One state's subset and the way back from the subset's predictions to every particle.

    Args:
        state: the full state.
        k: most particles kept per object (objects with fewer keep all).

    Attributes:
        index: (N',) the kept particles' indices in ``state``.
        state: the reduced PlanState (its snapshot built once, for the rollout service).
        nearest: (N,) for each particle, the reduced slot whose motion it follows.
        rigid: per rigid object, ((N,) bool of its particles, (N',) bool of its kept ones).
    """

    def __init__(self, state: PlanState, k: int) -> None:
        points, oid = state.points, state.object_id
        keep = torch.zeros(len(points), dtype=torch.bool, device=points.device)
        self.rigid: list[tuple[torch.Tensor, torch.Tensor]] = []
        for obj in torch.unique(oid).tolist():
            member = oid == obj  # (N,)
            keep |= farthest_points(points[None], member[None], k)[0] if int(member.sum()) > k else member
        self.index = keep.nonzero().squeeze(1)  # (N',)
        kept_oid = oid[self.index]
        for obj in torch.unique(oid).tolist():
            member = oid == obj
            if int(state.material[member][0]) == RIGID:
                self.rigid.append((member, kept_oid == obj))
        bare = PlanState(points[self.index], state.material[self.index], oid[self.index], state.ee_points,
                         state.ee_arm, seq=state.seq)
        snapshot = None if state.snapshot is None else snapshot_of(bare, state.snapshot.scene)
        self.state = PlanState(bare.points, bare.material, bare.object_id, bare.ee_points, bare.ee_arm,
                               seq=state.seq, snapshot=snapshot)
        far = torch.cdist(points, self.state.points)  # (N, N')
        far = far.masked_fill(oid[:, None] != kept_oid[None, :], float("inf"))
        self.nearest = far.argmin(1)  # (N,)
        self.full = points

    @property
    def size(self) -> int:
        """N', the particles rolled out."""
        return len(self.index)

    def expand(self, clouds: torch.Tensor) -> torch.Tensor:
        """(B, T, N', 3) predicted subset -> (B, T, N, 3) every particle (see the module doc)."""
        start = self.state.points.to(clouds.device)  # (N', 3)
        full = self.full.to(clouds.device)
        out = full + (clouds - start)[:, :, self.nearest.to(clouds.device)]  # (B, T, N, 3)
        b, t = clouds.shape[:2]
        for member, kept in self.rigid:
            p = start[kept].expand(b * t, -1, -1)  # (BT, k, 3)
            q = clouds[:, :, kept].reshape(b * t, -1, 3)
            rot, shift = rigid_fit(p, q, torch.ones(p.shape[:2], device=p.device))  # (BT, 3, 3), (BT, 3)
            body = full[member] @ rot.transpose(1, 2) + shift[:, None]  # (BT, n, 3)
            out[:, :, member] = body.view(b, t, -1, 3)
        return out


class ParticleSubset(DynamicsWrapper):
    """``dynamics`` run on at most ``k`` particles per object (``pf planner --plan-particles K``).

    Args:
        dynamics: the wrapped dynamics; the rest of the ``Dynamics`` protocol is its.
        k: most particles per object the model is given (at least 4, for the rigid fit).

    Attributes:
        last: the last state's ``Reduction`` (None before the first call, or when nothing was cut).
    """

    @classmethod
    def around(cls, dynamics: Dynamics, k: int) -> Dynamics:
        """``dynamics`` on a subset of ``k`` per object, unchanged when ``k`` is 0."""
        return cls(dynamics, k) if k else dynamics

    def __init__(self, dynamics: Dynamics, k: int) -> None:
        if isinstance(k, bool) or not isinstance(k, int) or k < 4:
            raise ValueError(f"ParticleSubset.k must be an integer >= 4 (0 turns it off), got {k!r}")
        self.dynamics = dynamics
        self.k = k
        self._for: PlanState | None = None
        self.last: Reduction | None = None

    def reduction(self, state: PlanState) -> Reduction | None:
        """The subset of ``state`` (the same object for every call with this state); None when no
        object has more than ``k`` particles."""
        if state is not self._for:
            counts = torch.unique(state.object_id, return_counts=True)[1]
            self.last = Reduction(state, self.k) if int(counts.max()) > self.k else None
            self._for = state
        return self.last

    def __call__(self, state: PlanState, actions: torch.Tensor) -> torch.Tensor | RemoteCosts:
        reduction = self.reduction(state)
        if reduction is None:
            return self.dynamics(state, actions)
        out = self.dynamics(reduction.state, actions)
        return out if isinstance(out, RemoteCosts) else reduction.expand(out)


def planning_dynamics(dynamics: Dynamics, contact_gate: float, plan_particles: int) -> Dynamics:
    """The dynamics the controller plans with: behind the contact gate of ``contact_gate`` (m, 0:
    none), on a subset of ``plan_particles`` per object (0: every particle)."""
    return ContactGate.around(ParticleSubset.around(dynamics, plan_particles), contact_gate)

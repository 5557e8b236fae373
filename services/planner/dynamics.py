"""The planner's dynamics callables: the world model in process, or the rollout service over Zenoh.

``ContactGate`` wraps either with the one piece of physics every task here shares: objects move
only when something touches them (quasi-static manipulation). A sample whose tool paths never
come within ``radius`` of any object particle *as the objects are now* cannot start a contact
during the horizon (the first contact has to be with the objects where they are, since nothing
else moves them), so the gate replaces the model's prediction for that sample by "nothing moves".
A learned model that has objects follow a tool passing several centimetres away (an undertrained
one does) then cannot make such a pass look like a push, and all the no-contact samples get the
same task cost, which leaves the planning cost's contact shaping to order them. Grasped objects
(the gripper sits on a particle) and everything a tool comes near are left to the model.

The gate decides before the rollout: only the samples it lets through are rolled out (in the
box approach, often none), which gives the same clouds as overruling the model afterwards.

What the controller and MPPI need of a dynamics object is the ``Dynamics`` protocol:
``dynamics(state: PlanState, actions (B, H, A)) -> (B, T, N, 3)`` predicted particles, T = H
(trajectory) or 1 (final states only; ``steps`` says which), or ``RemoteCosts`` when the service
computes the task cost (``remote_costs``, against the goal given to ``set_remote_task``); a
``name``, ``ping`` and ``counters``.
Failures of the remote model surface as ``ModelUnavailable`` so the controller can hold and retry.

Legend: B samples, H horizon, A action width, N particles, M tool points.
"""

from __future__ import annotations

import dataclasses
import time
from collections import Counter
from typing import Any, Protocol, runtime_checkable

import numpy as np
import torch

from services.common import keys
from services.common.bus import Bus, NoReply, PendingReply, RemoteError
from services.common.codec import WireError
from services.common.geometry import point_segment_distance
from services.common.messages import (RETURN_KINDS, ModelCard, ObjectInfo, ParticleSnapshot, RolloutReply,
                                      RolloutRequest, RolloutReturn)
from services.planner.costs import RemoteCosts
from services.planner.replicas import ReplicaSet
from services.planner.state import PlanState, tool_path

#: the shortest time a rollout query is (re)sent with (s): less is not worth a retry
MIN_ATTEMPT_S = 0.05

#: what a rollout service needs to compute the task cost itself: goal cloud (K, 3) and cost
#: weights (``PlanningCost.remote_task()``)
RemoteTask = tuple[np.ndarray, dict[str, float]]


@runtime_checkable
class Dynamics(Protocol):
    """What the controller and MPPI need of a world model.

    Subclass it to inherit the defaults (``ping`` answers True, no remote costs); any object with
    these members satisfies it.

    Attributes:
        name: the model's name, for logs and readiness reasons.
        remote_costs: whether a call may return ``RemoteCosts`` (the task cost computed by the
            rollout service against the goal given to ``set_remote_task``) instead of clouds.
    """

    name: str
    remote_costs: bool = False

    def __call__(self, state: PlanState, actions: torch.Tensor) -> torch.Tensor | RemoteCosts:
        """(B, T, N, 3) predicted particles for actions (B, H, A), T = H or 1; or ``RemoteCosts``."""
        ...

    def ping(self) -> bool:
        """Whether the model answers now."""
        return True

    def steps(self, horizon: int) -> int:
        """T, the steps a call with actions of ``horizon`` steps returns clouds for (H, or 1 for
        final states only)."""
        return horizon

    def set_remote_task(self, task: RemoteTask | None) -> None:
        """The goal and weights for remote costs (None: none); only called when ``remote_costs``."""

    def counters(self) -> dict[str, int]:
        """What it counts (queries, replicas that served), for the planner's Stats."""
        return {}


class ModelUnavailable(RuntimeError):
    """The world model did not answer (gone, overloaded, not ready); ``code`` says which."""

    def __init__(self, code: str, message: str) -> None:
        super().__init__(f"{code}: {message}")
        self.code = code


class LocalDynamics(Dynamics):
    """A WorldModel (``services.worldmodel.registry.WorldModel.rollout``) called in this process.

    Args:
        model: the WorldModel.
        device: where inputs are put (the model's device).
    """

    def __init__(self, model: Any, device: str = "cpu") -> None:
        self.model = model
        self.device = torch.device(device)
        self.name = str(getattr(model, "name", "local"))

    def __call__(self, state: PlanState, actions: torch.Tensor) -> torch.Tensor:
        dev = self.device
        out = self.model.rollout(
            state.points.to(dev)[None], state.material.to(dev), state.ee_points.to(dev)[None],
            state.ee_arm.to(dev), actions.to(dev),
        )  # (B, H, N, 3)
        return out.to(actions.device)


def snapshot_of(state: PlanState, scene: str = "planner") -> ParticleSnapshot:
    """The state as a ParticleSnapshot to put in a RolloutRequest (reuses the original if any)."""
    if state.snapshot is not None:
        return state.snapshot
    ids = sorted(set(state.object_id.tolist()))
    material = state.material.cpu().numpy()
    oid = state.object_id.cpu().numpy()
    objects = [ObjectInfo(id=int(i), name=f"object{i}", material=int(material[oid == i][0])) for i in ids]
    return ParticleSnapshot(
        seq=state.seq, scene=scene, points=state.points.cpu().numpy().astype(np.float32),
        material=material.astype(np.uint8), object_id=oid.astype(np.uint16), objects=objects,
        ee_points=state.ee_points.cpu().numpy().astype(np.float32),
        ee_arm=state.ee_arm.cpu().numpy().astype(np.uint8), source="replay",
    )


class DynamicsWrapper(Dynamics):
    """A ``Dynamics`` around another one (``self.dynamics``): ``name``, ``remote_costs``, ``ping``,
    ``set_remote_task``, ``counters`` and ``steps`` are the wrapped one's; a subclass changes the call."""

    dynamics: Dynamics

    @property
    def name(self) -> str:
        return self.dynamics.name

    @property
    def remote_costs(self) -> bool:
        return self.dynamics.remote_costs

    def ping(self) -> bool:
        return self.dynamics.ping()

    def set_remote_task(self, task: RemoteTask | None) -> None:
        self.dynamics.set_remote_task(task)

    def counters(self) -> dict[str, int]:
        return self.dynamics.counters()

    def steps(self, horizon: int) -> int:
        return self.dynamics.steps(horizon)


class ContactGate(DynamicsWrapper):
    """Objects stay put in samples whose tools never come within ``radius`` of them (see above).

    Args:
        dynamics: the wrapped dynamics; the rest of the ``Dynamics`` protocol (``name``,
            ``remote_costs``, ``ping``, ``set_remote_task``, ``counters``) is its.
        radius: tool-point-path to particle distance (m) below which contact is possible; at
            least the particle spacing (particles sample the object's surface).

    Attributes:
        gated: samples whose prediction was replaced, over all calls.
    """

    @classmethod
    def around(cls, dynamics: Dynamics, radius: float) -> Dynamics:
        """``dynamics`` behind a gate of ``radius`` (``pf planner --contact-gate``), unchanged when 0."""
        return cls(dynamics, radius) if radius > 0 else dynamics

    def __init__(self, dynamics: Dynamics, radius: float) -> None:
        if not radius > 0:
            raise ValueError(f"ContactGate.radius must be > 0, got {radius!r}")
        self.dynamics = dynamics
        self.radius = float(radius)
        self.gated = 0

    def reachable(self, state: PlanState, actions: torch.Tensor) -> torch.Tensor:
        """(B,) bool: a tool path of the sample comes within ``radius`` of a particle now."""
        tool = tool_path(state.ee_points, state.ee_arm, actions)  # (B, H, M, 3)
        b = tool.shape[0]
        start = torch.cat([state.ee_points.expand(b, 1, -1, -1), tool[:, :-1]], dim=1)  # (B, H, M, 3)
        dist = point_segment_distance(state.points[None, None, None], start.unsqueeze(3),
                                      tool.unsqueeze(3))  # (B, H, M, N)
        return dist.flatten(1).amin(1) < self.radius

    def __call__(self, state: PlanState, actions: torch.Tensor) -> torch.Tensor | RemoteCosts:
        """Only the samples a tool path can bring into contact are rolled out: the others' objects
        stand still, as the model would have been overruled to say (the same result, less work)."""
        if self.remote_costs and actions.shape[0] > 1:  # the service answers costs: nothing to gate
            return self.dynamics(state, actions)
        reach = self.reachable(state, actions)  # (B,)
        if bool(reach.all()):
            return self.dynamics(state, actions)
        b = actions.shape[0]
        self.gated += b - int(reach.sum())
        out = state.points.expand(b, self.steps(actions.shape[1]), -1, -1).clone()  # (B, T, N, 3) nothing moves
        if bool(reach.any()):
            out[reach] = self.dynamics(state, actions[reach]).to(out.device)
        return out


class ZenohDynamics(Dynamics):
    """A client of ``pf/worldmodel/<model>/rollout``, served by one world-model process or several
    replicas (``services.planner.replicas``).

    **Failover**: a query that fails (no reply in time, a replica that died mid-query, an error
    reply other than ``bad_request``) is sent again to another replica while the call's budget
    (``timeout`` from its start) lasts: each retry is a fault ``rollout_retry`` on the bus's
    counter (``faults.rollout_retry`` in the planner's Stats), and the replica that failed sits
    out a cooldown. A call fails (``ModelUnavailable``) only when no replica answered within the
    budget; ``bad_request`` is never retried (every replica would refuse it): ``ValueError``.

    **Spreading** (``chunks`` > 1): a batch of B samples is split into up to ``chunks`` parts sent
    at once, each to a different healthy replica, so their forward passes run in parallel; with
    one replica up it is one query. ``chunks`` = 1 sends one query and lets Zenoh route it (to
    another replica than one that failed, while that one sits out).

    Args:
        bus: an open Bus.
        model: the served model's name.
        return_: "trajectory" (B, H, N, 3) or "final" (B, 1, N, 3) states from the service, or
            "cost": ``RemoteCosts`` (B,) computed by the service against the goal given to
            ``set_remote_task`` (until one is given, and for a batch of one, the plan's own
            evaluation, it asks for final states so the Plan still carries a predicted cloud).
        timeout: seconds one call may take, retries included.
        chunks: most parts a batch is split into, one query per replica (1: no split).
        rediscover: seconds the list of replicas is trusted (``ReplicaSet``).
    """

    #: most queries one part of a batch is sent in (the first and its retries)
    ATTEMPTS = 3

    def __init__(self, bus: Bus, model: str, return_: str = RolloutReturn.TRAJECTORY, timeout: float = 2.0,
                 chunks: int = 1, rediscover: float = 5.0) -> None:
        if return_ not in RETURN_KINDS:
            raise ValueError(f"return_ must be 'trajectory', 'final' or 'cost', got {return_!r}")
        if not (isinstance(chunks, int) and chunks >= 1):
            raise ValueError(f"chunks must be an integer >= 1, got {chunks!r}")
        if not timeout > 0:
            raise ValueError(f"timeout must be > 0, got {timeout!r}")
        self.bus = bus
        self.name = model
        self.key = keys.worldmodel_rollout(model)
        self.info_key = keys.worldmodel_info(model)
        self.return_ = RolloutReturn(return_)
        self.remote_costs = self.return_ is RolloutReturn.COST
        self.timeout = timeout
        self.chunks = chunks
        self.replicas = ReplicaSet(bus, self.info_key, rediscover=rediscover, cooldown=rediscover)
        self.faults = bus.faults
        # every key from the start: the stats thread reads it while the loop counts
        self._counts: Counter[str] = Counter(rollout_queries=0, rollout_spread=0)
        self._task: RemoteTask | None = None
        # the service's own compute time for the last call (the slowest part's, as they run at once)
        self.last_compute_s = 0.0

    def set_remote_task(self, task: RemoteTask | None) -> None:
        """Goal cloud (K, 3) and cost weights for ``return_="cost"`` (None: final states)."""
        self._task = task

    def steps(self, horizon: int) -> int:
        return horizon if self.return_ is RolloutReturn.TRAJECTORY else 1  # "cost" answers clouds as "final"

    def __call__(self, state: PlanState, actions: torch.Tensor) -> torch.Tensor | RemoteCosts:
        deadline = time.monotonic() + self.timeout
        kind = RolloutReturn.FINAL if self.return_ is RolloutReturn.FINAL else RolloutReturn.TRAJECTORY
        goal = weights = None
        if self.remote_costs:
            kind = RolloutReturn.FINAL
            if self._task is not None and actions.shape[0] > 1:
                kind, (goal, weights) = RolloutReturn.COST, self._task
        snapshot = snapshot_of(state)
        acts = actions.detach().cpu().numpy().astype(np.float32)  # (B, H, A)
        if self.chunks == 1 and not self.replicas.benched():
            targets = [""]  # one query, routed by Zenoh to the replica it picks
        else:  # spread, or keep away from a replica that failed while it sits out
            targets = self.replicas.pick(min(self.chunks, len(acts))) or [""]
        parts = np.array_split(acts, len(targets))
        requests = [RolloutRequest(state=snapshot, actions=part, return_=kind.value, goal=goal, cost_weights=weights,
                                   timeout=self.timeout) for part in parts]
        in_flight = [self.bus.ask(self.key, req, RolloutReply, self.timeout, replica) for req, replica
                     in zip(requests, targets)]  # all sent before any is waited on
        self._counts["rollout_queries"] += len(in_flight)
        if len(in_flight) > 1:
            self._counts["rollout_spread"] += 1
        replies = [self._settle(pending, req, replica, deadline)
                   for pending, req, replica in zip(in_flight, requests, targets)]
        self.last_compute_s = max(float(r.compute_s) for r in replies)
        if kind is RolloutReturn.COST:
            costs = np.concatenate([np.asarray(r.costs, dtype=np.float32) for r in replies])
            return RemoteCosts(torch.from_numpy(costs).to(actions.device))
        states = torch.from_numpy(np.concatenate([np.asarray(r.states, dtype=np.float32) for r in replies]))
        states = states.to(actions.device)
        return states if states.dim() == 4 else states[:, None]  # (B, T, N, 3)

    def _settle(self, pending: PendingReply[RolloutReply], req: RolloutRequest, replica: str,
                deadline: float) -> RolloutReply:
        """The reply to one part, retried on other replicas while the budget lasts."""
        tried: list[str] = []
        attempt = 1
        while True:
            try:
                reply = pending.result()
                self.replicas.record(pending.replier)
                return reply
            except RemoteError as exc:
                if exc.code == "bad_request":
                    raise ValueError(f"world model refused the request: {exc.message}") from None
                failure = ModelUnavailable(exc.code, exc.message)
            except NoReply as exc:
                failure = ModelUnavailable("no_reply", str(exc))
            except WireError as exc:
                failure = ModelUnavailable("bad_reply", exc.message)
            failed = replica or pending.replier  # '': a plain query nobody answered (Zenoh's pick)
            tried.append(failed)
            self.replicas.failed(failed)
            left = deadline - time.monotonic()
            if attempt == self.ATTEMPTS or left < MIN_ATTEMPT_S:
                raise failure
            others = self.replicas.pick(1, avoid=tuple(tried), timeout=min(0.5, left / 4))
            replica = others[0] if others else ""  # none known besides: let Zenoh route it
            left = max(deadline - time.monotonic(), MIN_ATTEMPT_S)
            self.faults.count("rollout_retry", f"rollout on {self.name} via {failed[:8] or 'zenoh'} failed "
                              f"({failure.code}); retrying via {replica[:8] or 'zenoh'} with {left:.2f} s left")
            pending = self.bus.ask(self.key, dataclasses.replace(req, timeout=left), RolloutReply, left, replica)
            attempt += 1

    def counters(self) -> dict[str, int]:
        """Queries sent, spread calls, and the replicas that served (``ReplicaSet.counters``)."""
        return {**self._counts, **self.replicas.counters()}

    def ping(self) -> bool:
        """Whether the model answers its info query now."""
        try:
            self.bus.query(self.info_key, None, ModelCard, timeout=min(self.timeout, 1.0))
            return True
        except (NoReply, RemoteError, WireError):
            return False

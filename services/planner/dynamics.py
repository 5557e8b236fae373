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

What the controller and MPPI need of a dynamics object is the ``Dynamics`` protocol:
``dynamics(state: PlanState, actions (B, H, A)) -> (B, T, N, 3)`` predicted particles, T = H
(trajectory) or 1 (final states only), or ``RemoteCosts`` when the service computes the task
cost (``remote_costs``, against the goal given to ``set_remote_task``); a ``name`` and ``ping``.
Failures of the remote model surface as ``ModelUnavailable`` so the controller can hold and retry.

Legend: B samples, H horizon, A action width, N particles, M tool points.
"""

from __future__ import annotations

from typing import Any, Protocol, runtime_checkable

import numpy as np
import torch

from services.common import keys
from services.common.bus import Bus, NoReply, RemoteError
from services.common.codec import WireError
from services.common.messages import ModelCard, ObjectInfo, ParticleSnapshot, RolloutReply, RolloutRequest
from services.planner.costs import RemoteCosts, point_segment_distance
from services.planner.state import PlanState, tool_path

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

    def set_remote_task(self, task: RemoteTask | None) -> None:
        """The goal and weights for remote costs (None: none); only called when ``remote_costs``."""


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


class ContactGate(Dynamics):
    """Objects stay put in samples whose tools never come within ``radius`` of them (see above).

    Args:
        dynamics: the wrapped dynamics; the rest of the ``Dynamics`` protocol (``name``,
            ``remote_costs``, ``ping``, ``set_remote_task``) is its.
        radius: tool-point-path to particle distance (m) below which contact is possible; at
            least the particle spacing (particles sample the object's surface).

    Attributes:
        gated: samples whose prediction was replaced, over all calls.
    """

    def __init__(self, dynamics: Dynamics, radius: float) -> None:
        if not radius > 0:
            raise ValueError(f"ContactGate.radius must be > 0, got {radius!r}")
        self.dynamics = dynamics
        self.radius = float(radius)
        self.gated = 0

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

    def reachable(self, state: PlanState, actions: torch.Tensor) -> torch.Tensor:
        """(B,) bool: a tool path of the sample comes within ``radius`` of a particle now."""
        tool = tool_path(state.ee_points, state.ee_arm, actions)  # (B, H, M, 3)
        b = tool.shape[0]
        start = torch.cat([state.ee_points.expand(b, 1, -1, -1), tool[:, :-1]], dim=1)  # (B, H, M, 3)
        dist = point_segment_distance(state.points[None, None, None], start.unsqueeze(3),
                                      tool.unsqueeze(3))  # (B, H, M, N)
        return dist.flatten(1).amin(1) < self.radius

    def __call__(self, state: PlanState, actions: torch.Tensor) -> torch.Tensor | RemoteCosts:
        out = self.dynamics(state, actions)
        if isinstance(out, RemoteCosts):  # only costs came back: nothing to gate
            return out
        still = ~self.reachable(state, actions.to(out.device))  # (B,)
        if bool(still.any()):
            out = torch.where(still[:, None, None, None], state.points.to(out.device).expand_as(out), out)
            self.gated += int(still.sum())
        return out


class ZenohDynamics(Dynamics):
    """A client of ``pf/worldmodel/<model>/rollout``.

    Args:
        bus: an open Bus.
        model: the served model's name.
        return_: "trajectory" (B, H, N, 3) or "final" (B, 1, N, 3) states from the service, or
            "cost": ``RemoteCosts`` (B,) computed by the service against the goal given to
            ``set_remote_task`` (until one is given, and for a batch of one, the plan's own
            evaluation, it asks for final states so the Plan still carries a predicted cloud).
        timeout: seconds to wait for one reply.
    """

    def __init__(self, bus: Bus, model: str, return_: str = "trajectory", timeout: float = 2.0) -> None:
        if return_ not in ("trajectory", "final", "cost"):
            raise ValueError(f"return_ must be 'trajectory', 'final' or 'cost', got {return_!r}")
        self.bus = bus
        self.name = model
        self.key = keys.worldmodel_rollout(model)
        self.info_key = keys.worldmodel_info(model)
        self.return_ = return_
        self.remote_costs = return_ == "cost"
        self.timeout = timeout
        self._task: RemoteTask | None = None

    def set_remote_task(self, task: RemoteTask | None) -> None:
        """Goal cloud (K, 3) and cost weights for ``return_="cost"`` (None: final states)."""
        self._task = task

    def __call__(self, state: PlanState, actions: torch.Tensor) -> torch.Tensor | RemoteCosts:
        kind = "final" if self.return_ == "final" else "trajectory"
        goal = weights = None
        if self.remote_costs:
            kind = "final"
            if self._task is not None and actions.shape[0] > 1:
                kind, (goal, weights) = "cost", self._task
        req = RolloutRequest(state=snapshot_of(state), actions=actions.detach().cpu().numpy().astype(np.float32),
                             return_=kind, goal=goal, cost_weights=weights, timeout=self.timeout)
        try:
            reply = self.bus.query(self.key, req, RolloutReply, timeout=self.timeout)
        except NoReply as exc:
            raise ModelUnavailable("no_reply", str(exc)) from None
        except RemoteError as exc:
            if exc.code == "bad_request":
                raise ValueError(f"world model refused the request: {exc.message}") from None
            raise ModelUnavailable(exc.code, exc.message) from None
        except WireError as exc:
            raise ModelUnavailable("bad_reply", exc.message) from None
        if kind == "cost":
            return RemoteCosts(torch.from_numpy(np.array(reply.costs, dtype=np.float32)).to(actions.device))
        states = torch.from_numpy(np.array(reply.states, dtype=np.float32)).to(actions.device)
        return states if states.dim() == 4 else states[:, None]  # (B, T, N, 3)

    def ping(self) -> bool:
        """Whether the model answers its info query now."""
        try:
            self.bus.query(self.info_key, None, ModelCard, timeout=min(self.timeout, 1.0))
            return True
        except (NoReply, RemoteError, WireError):
            return False

"""The rollout service: `pf worldmodel --model NAME=CHECKPOINT ...`.

Serves, for each loaded model, ``pf/worldmodel/<model>/rollout`` (RolloutRequest ->
RolloutReply) and ``pf/worldmodel/<model>/info`` (ModelCard), plus the service's Stats on
``pf/stats/worldmodel/<instance>`` (queryable, and published every ``stats_period``).

Replicas: several processes may serve the same models (`pf up --worldmodel-replicas N`, compose's
``deploy.replicas``). Each is its own instance (its Stats key and liveliness token), and all declare
the same rollout and info keys as *replicated* queryables (``services.common.bus``): a plain query
is answered by exactly one replica, the one Zenoh routes it to, and a query that names a replica
by its session's Zenoh id (``?replica=<zid>``) only by that one, which is how the planner spreads
a batch over replicas and retries elsewhere (``services.planner.dynamics.ZenohDynamics``). The
Zenoh id is in the Stats info (``zid``) and the start-up log line.

The Zenoh callback only validates and enqueues (``queryable_deferred``); rollouts run on one
worker thread per model (``batcher.RolloutBatcher``), which coalesces concurrent requests into one
forward pass and serves a large request in slices (``--slice-work``) with the others between them.
A request can ask for the final states (B, N, 3), the whole trajectories
(B, H, N, 3), or costs (B,) against a goal cloud, ``w_cd * CD + w_hd * HD`` of the final states
(``cost_weights`` {"chamfer", "hausdorff"}, default 1 and 1, so the planner can pass its
normalisation as weights and pull B floats instead of B x N x 3).

Errors (SPEC): ``bad_request`` for a wrong particle count (none, or more than
``max_particles``), unknown material codes, tool arm indices beyond the model's arms, a wrong
action width, a horizon over ``max_horizon``, a batch over ``max_batch``, non-finite numbers;
``overloaded`` when ``max_queue`` requests are already waiting; ``internal`` if a forward pass
fails.

Health: a model whose rollout worker has died, or has computed one forward pass (at most one
slice) for more than ``--worker-stall-s``, makes the process withdraw its liveliness token and exit with
``EXIT_UNHEALTHY`` (``RolloutService.problems``), so `pf bus alive worldmodel` fails, the
planner's ``/readyz`` says ``model_unreachable`` and the supervisor (or compose) restarts it.

Legend: B samples, H horizon, N particles, M tool points, A action width, K goal points.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from services.common import keys
from services.common.bus import Bus, PendingQuery
from services.common.codec import WireError
from services.common.geometry import chamfer_hausdorff
from services.common.messages import ModelCard, RolloutReply, RolloutRequest, RolloutReturn
from services.common.service import Service, serve
from services.worldmodel.settings import WorldModelSettings  # torch-free, for `pf --help`
from services.worldmodel.batcher import BatchInfo, BatcherConfig, Job, RolloutBatcher

log = logging.getLogger(__name__)


def parse_model_specs(specs: list[str]) -> dict[str, str]:
    """``["a=x.pt", "b=y.pt"]`` -> ``{"a": "x.pt", "b": "y.pt"}`` (names must be distinct)."""
    out: dict[str, str] = {}
    for spec in specs:
        name, _, path = spec.partition("=")
        if name in out:
            raise ValueError(f"model name {name!r} given twice")
        out[name] = path
    return out


@dataclass
class Limits:
    """What one served model accepts."""

    max_batch: int
    max_horizon: int
    max_particles: int
    max_work: int = 0  # most B x H x N (sample-steps x particles) one request may ask for; 0: no bound


class ModelServer:
    """One model's rollout and info handlers with its batcher.

    Args:
        name: the key chunk it is served under.
        model: a WorldModel (``rollout``, ``name``, ``kind``, ``materials``, ``action_dim``).
        limits: request limits.
        batcher: batching settings.
        device: where the model runs (inputs are moved there).
        checkpoint: path it was loaded from (for the card).
    """

    def __init__(self, name: str, model: Any, limits: Limits, batcher: BatcherConfig,
                 device: str = "cpu", checkpoint: str = "") -> None:
        self.name = name
        self.model = model
        self.limits = limits
        self.device = torch.device(device)
        self.checkpoint = checkpoint
        self.n_arms = int(getattr(model, "n_arms", model.action_dim // 3))
        self._known = {0, *(int(m) for m in model.materials)}
        self.batcher = RolloutBatcher(model.rollout, batcher, name)
        self._lock = threading.Lock()
        self.rejected: dict[str, int] = {}

    def card(self) -> ModelCard:
        extra = model_card_extra(self.model)
        return ModelCard(
            name=self.name, kind=str(self.model.kind), materials=sorted(int(m) for m in self.model.materials),
            action_dim=int(self.model.action_dim), n_arms=self.n_arms, max_batch=self.limits.max_batch,
            max_horizon=self.limits.max_horizon, max_particles=self.limits.max_particles,
            device=str(self.device), checkpoint=self.checkpoint, config=extra.get("config", {}),
            metrics=extra.get("metrics", {}),
        )

    def _reject(self, kind: str, message: str) -> WireError:
        with self._lock:
            self.rejected[kind] = self.rejected.get(kind, 0) + 1
        return WireError("bad_request", message)

    def validate(self, req: RolloutRequest) -> None:
        """Raise ``WireError('bad_request')`` for anything this model cannot roll out."""
        s = req.state
        n, b, h, a = len(s.points), *np.shape(req.actions)
        lim = self.limits
        if n == 0 or n > lim.max_particles:
            raise self._reject("particle_count", f"{n} particles; model {self.name} takes 1..{lim.max_particles}")
        unknown = sorted(set(np.unique(np.asarray(s.material)).tolist()) - self._known)
        if unknown:
            raise self._reject("unknown_material", f"material codes {unknown} unknown to model {self.name} "
                               f"(knows {sorted(self._known)})")
        arms = s.ee_arm_or_zero
        if len(arms) and int(arms.max()) >= self.n_arms:
            raise self._reject("arm", f"tool arm index {int(arms.max())}; model {self.name} has {self.n_arms} arm(s)")
        if a != self.model.action_dim:
            raise self._reject("action_dim", f"action width {a}; model {self.name} takes {self.model.action_dim}")
        if h > lim.max_horizon:
            raise self._reject("horizon", f"horizon {h} exceeds max_horizon {lim.max_horizon}")
        if b > lim.max_batch:
            raise self._reject("batch_too_large", f"batch of {b} samples exceeds max_batch {lim.max_batch}")
        if lim.max_work and b * h * n > lim.max_work:
            raise self._reject("too_much_work", f"B x H x N = {b} x {h} x {n} = {b * h * n:,} exceeds this model's "
                               f"budget of {lim.max_work:,} per request (it could not answer in time); split it")
        for field_name, arr in (("points", s.points), ("ee_points", s.ee_points), ("actions", req.actions),
                                ("goal", req.goal)):
            if arr is not None and not np.isfinite(np.asarray(arr)).all():
                raise self._reject("nonfinite", f"{field_name} holds NaN or inf")

    def handle(self, pending: PendingQuery[RolloutRequest]) -> None:
        """Zenoh callback: validate and enqueue, never compute here."""
        req = pending.request
        self.validate(req)
        dev = self.device
        s = req.state
        job = Job(
            points=torch.tensor(np.asarray(s.points), device=dev),  # copies: decoded arrays are read-only
            material=torch.tensor(np.asarray(s.material), dtype=torch.uint8, device=dev),
            ee_points=torch.tensor(np.asarray(s.ee_points), device=dev),
            ee_arm=torch.tensor(s.ee_arm_or_zero, dtype=torch.uint8, device=dev),
            actions=torch.tensor(np.asarray(req.actions), device=dev),
            done=lambda traj, err, info: self._finish(pending, req, traj, err, info),
        )
        if req.timeout is not None:
            job.expires = job.enqueued + float(req.timeout)
        self.batcher.submit(job)

    def _finish(self, pending: PendingQuery, req: RolloutRequest, trajectory: torch.Tensor | None,
                error: Exception | None, info: BatchInfo) -> None:
        """Worker thread: turn a (B, H, N, 3) trajectory into the reply the request asked for."""
        if error is not None:
            code = error.code if isinstance(error, WireError) else ("bad_request" if isinstance(error, ValueError) else "internal")
            pending.reply_error(code, f"{type(error).__name__}: {error}")
            return
        try:
            started = time.monotonic()
            states = costs = None
            if req.return_ == RolloutReturn.TRAJECTORY:
                states = trajectory.cpu().numpy()
            elif req.return_ == RolloutReturn.FINAL:
                states = trajectory[:, -1].cpu().numpy()
            else:
                costs = goal_costs(trajectory[:, -1], req.goal, req.cost_weights).cpu().numpy()
            if states is not None and not np.isfinite(states).all():
                raise WireError("internal", "the model predicted non-finite particles")
            # compute_s: the shared forward pass plus this request's own cost evaluation
            compute_s = info.compute_s + (time.monotonic() - started)
            pending.reply(RolloutReply(model=self.name, states=states, costs=costs,
                                       compute_s=compute_s, batch_requests=info.requests))
        except WireError as exc:
            pending.reply_error(exc.code, exc.message)
        except Exception as exc:
            log.debug("building the rollout reply failed", exc_info=True)
            pending.reply_error("internal", f"{type(exc).__name__}: {exc}")

    def stats(self) -> tuple[dict[str, int], dict[str, float]]:
        counts, timings = self.batcher.stats()
        with self._lock:
            counts.update({f"rejected_{k}": v for k, v in self.rejected.items()})
        return counts, timings


def model_card_extra(model: Any) -> dict:
    card = getattr(model, "card", None)
    return card() if callable(card) else {}


def goal_costs(final: torch.Tensor, goal: np.ndarray, weights: dict | None) -> torch.Tensor:
    """``w_cd * CD + w_hd * HD`` of (B, N, 3) final states to a (K, 3) goal. Returns (B,)."""
    w = {"chamfer": 1.0, "hausdorff": 1.0, **(weights or {})}
    unknown = set(w) - {"chamfer", "hausdorff"}
    if unknown:
        raise WireError("bad_request", f"unknown cost_weights {sorted(unknown)}; use chamfer, hausdorff")
    goal_t = torch.tensor(np.asarray(goal), dtype=final.dtype, device=final.device)[None]  # (1, K, 3)
    cd, hd = chamfer_hausdorff(final, goal_t)
    return float(w["chamfer"]) * cd + float(w["hausdorff"]) * hd


class RolloutService(Service):
    """Declares every model's queryables on a bus (the skeleton: `services.common.service`)."""

    NAME = "worldmodel"

    def __init__(self, bus: Bus, servers: dict[str, ModelServer], stats_period: float = 1.0,
                 stall_s: float = 30.0) -> None:
        super().__init__(bus, stats_period)
        self.servers = servers
        self.stall_s = float(stall_s)
        self.started = time.time()
        for name, server in servers.items():
            bus.queryable_deferred(keys.worldmodel_rollout(name), RolloutRequest, server.handle, replicated=True)
            bus.queryable(keys.worldmodel_info(name), None, lambda _req, _key, s=server: s.card(), replicated=True)
        log.info("instance %s serves %s as replica %s (zid)", bus.instance, ", ".join(sorted(servers)), bus.zid)

    def _per_model(self) -> tuple[dict[str, int], dict[str, float]]:
        counters: dict[str, int] = {}
        timings: dict[str, float] = {}
        for name, server in self.servers.items():
            c, t = server.stats()
            counters.update({f"{name}.{k}": v for k, v in c.items()})
            timings.update({f"{name}.{k}": v for k, v in t.items()})
        return counters, timings

    def counters(self) -> dict[str, int]:
        return self._per_model()[0]

    def timings(self) -> dict[str, float]:
        return self._per_model()[1]

    def info(self) -> dict:
        return {"models": sorted(self.servers), "uptime_s": time.time() - self.started, "zid": self.bus.zid}

    def problems(self) -> list[str]:
        """A model's rollout worker that died or is stuck in one batch over ``stall_s``: the service
        then withdraws its token and exits, to be restarted (``services.common.service``)."""
        found = super().problems()
        for server in self.servers.values():
            problem = server.batcher.problem(self.stall_s)
            if problem:
                found.append(problem)
        return found

    def close(self) -> None:
        for server in self.servers.values():
            server.batcher.close()


def build_servers(settings: WorldModelSettings, loader=None) -> dict[str, ModelServer]:
    """Load every ``--model NAME=CHECKPOINT`` on ``settings.device``."""
    if loader is None:
        from services.worldmodel.checkpoint import load_world_model as loader
    limits = Limits(settings.max_batch, settings.max_horizon, settings.max_particles, settings.max_work)
    batcher = BatcherConfig(max_batch=settings.max_batch, max_wait_s=settings.max_wait_ms / 1000.0,
                            max_queue=settings.max_queue, slice_work=settings.slice_work)
    servers = {}
    for name, path in parse_model_specs(settings.model).items():
        model = loader(path, device=settings.device)
        servers[name] = ModelServer(name, model, limits, batcher, settings.device, str(path))
        log.info("serving %s (%s, materials %s) from %s on %s", name, model.kind, model.materials, path,
                 settings.device)
    return servers


def main(settings: WorldModelSettings, bus: Bus) -> None:
    """Entry point of `pf worldmodel` (called by the runner with an open bus)."""
    if not settings.model:
        raise ValueError("pf worldmodel needs at least one --model NAME=CHECKPOINT")
    if settings.torch_threads > 0:
        torch.set_num_threads(settings.torch_threads)
    serve(RolloutService(bus, build_servers(settings), settings.stats_period, settings.worker_stall_s))

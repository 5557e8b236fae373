"""Coalesce concurrent rollout requests into batched forward passes on one worker thread.

Requests are queued by the Zenoh callback (which must return at once) and served by a single
worker per model. The worker takes the oldest request, then gathers every *compatible* queued
request (same particle count, tool points, horizon, action width, material and arm codes: they
can share one ``rollout`` call) until the batch holds ``max_batch`` samples or ``max_wait_s`` has
passed since the oldest request arrived. When the worker was busy the oldest request has already
waited, so under load batches form with no added delay. A full queue raises ``overloaded`` at
submit time instead of growing without bound.

Slices: one forward pass computes at most ``slice_work`` sample-steps x particles (B x H x N). A
larger request is served a slice of its samples at a time, and after each slice its rest goes to the
back of the queue, behind the requests that arrived meanwhile (round robin; samples are independent,
so the answer is the same). So a request waits for at most one slice of each request ahead of it,
not for the whole of a large one: issue 40's three-query attack kept the one worker busy with one
large rollout, the small rollouts behind it waited for all of it, and at load the stall detector
took the pass for a hang and restarted the service (34 s without an answer). A caller that gave up
is dropped between slices too.

Health (``problem``): the worker is the service. If its thread has ended (a bug it did not catch)
or one batch has run longer than a bound (a forward pass that never returns), ``problem()`` says
so, and the service withdraws its liveliness token and exits non-zero so that its supervisor
restarts it (``services.common.service.Service.problems``). Jobs are compared by identity
(``eq=False``): a dataclass ``==`` would compare their tensors, whose truth value is ambiguous,
and ``deque.remove`` of a job behind another raised inside the worker and ended it (issue 40).

Legend: B samples of one request, S samples of a batch (sum of B), H horizon, N particles,
M tool points, A action width.
"""

from __future__ import annotations

import logging
import statistics
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field

import torch

from services.common.checks import whole_numbers
from services.common.codec import WireError

log = logging.getLogger(__name__)

# rollout(points (S, N, 3), material (N,), ee_points (S, M, 3), ee_arm (M,), actions (S, H, A)) -> (S, H, N, 3)
RolloutFn = Callable[[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor]


@dataclass
class BatcherConfig:
    """Batching limits.

    Attributes:
        max_batch: most samples (sum of request B) in one forward pass; also the largest B one
            request may ask for.
        max_wait_s: longest a request waits for others to share its forward pass.
        max_queue: most requests waiting; one more is refused with ``overloaded``.
        window: how many recent batches the timing medians cover.
        slice_work: most B x H x N one forward pass computes (at least one sample); a larger
            request is served in slices, others between them (see the module doc). 0: no bound.
    """

    max_batch: int = 256
    max_wait_s: float = 0.002
    max_queue: int = 32
    window: int = 200
    slice_work: int = 0

    def __post_init__(self) -> None:
        whole_numbers(self, 1, "max_batch", "max_queue", "window")
        whole_numbers(self, 0, "slice_work")
        if not 0.0 <= self.max_wait_s <= 1.0:
            raise ValueError(f"BatcherConfig.max_wait_s must be in [0, 1] s, got {self.max_wait_s!r}")


@dataclass
class BatchInfo:
    """How a request was served: requests and samples in its (last) forward pass, the time it queued
    before its first pass and the compute time of all its passes."""

    requests: int
    samples: int
    queue_s: float
    compute_s: float


@dataclass(eq=False)  # identity: a generated __eq__ would compare tensors (see the module doc)
class Job:
    """One rollout request waiting for the worker.

    Attributes:
        points: (N, 3) object particles; material: (N,) codes; ee_points: (M, 3); ee_arm: (M,).
        actions: (B, H, A) action sequences.
        done: ``done(trajectory (B, H, N, 3) | None, error | None, info)``, called once on the
            worker thread.
        taken: samples handed to the worker so far (a request served in slices: see the module doc).
        parts: the trajectories of the slices computed so far, each (b, H, N, 3).
    """

    points: torch.Tensor
    material: torch.Tensor
    ee_points: torch.Tensor
    ee_arm: torch.Tensor
    actions: torch.Tensor
    done: Callable[[torch.Tensor | None, Exception | None, BatchInfo], None]
    enqueued: float = field(default_factory=time.monotonic)
    expires: float = float("inf")  # monotonic time the caller stops waiting
    group: tuple = ()
    taken: int = 0
    parts: list[torch.Tensor] = field(default_factory=list)
    first_pass: float | None = None  # monotonic start of its first forward pass
    compute_s: float = 0.0  # of its passes so far

    def __post_init__(self) -> None:
        b, h, a = self.actions.shape
        self.group = (
            self.points.shape[0], self.ee_points.shape[0], h, a,
            self.material.cpu().numpy().tobytes(), self.ee_arm.cpu().numpy().tobytes(),
        )

    @property
    def samples(self) -> int:
        return int(self.actions.shape[0])

    @property
    def left(self) -> int:
        """Samples not yet handed to the worker."""
        return self.samples - self.taken


@dataclass(eq=False)
class Slice:
    """``count`` samples of ``job`` from sample ``start``: its part of one forward pass."""

    job: Job
    start: int
    count: int

    @property
    def last(self) -> bool:
        return self.start + self.count == self.job.samples


class RolloutBatcher:
    """A bounded queue and one worker thread that runs coalesced rollouts.

    Args:
        rollout: the model's batched rollout (``WorldModel.rollout``).
        config: a ``BatcherConfig``.
        name: for the worker thread's name and logs.
    """

    def __init__(self, rollout: RolloutFn, config: BatcherConfig, name: str = "model") -> None:
        self.rollout = rollout
        self.config = config
        self.name = name
        self._pending: deque[Job] = deque()
        self._cond = threading.Condition()
        self._stop = False
        self._counts = {"requests": 0, "samples": 0, "batches": 0, "coalesced_requests": 0,
                        "max_batch_requests": 0, "overloaded": 0, "errors": 0, "expired": 0,
                        "sliced_requests": 0}
        self._queue_s: deque[float] = deque(maxlen=config.window)
        self._compute_s: deque[float] = deque(maxlen=config.window)
        self._batch_requests: deque[int] = deque(maxlen=config.window)
        self._busy_since: float | None = None  # monotonic start of the batch being computed
        self._died: str = ""  # why the worker thread ended, if it did while not stopping
        self._thread = threading.Thread(target=self._run, name=f"rollout-{name}", daemon=True)
        self._thread.start()

    # ---- producer side (Zenoh callback thread) ------------------------------------------------
    def submit(self, job: Job) -> None:
        """Queue a job; raises ``WireError('overloaded')`` when the queue is full."""
        if job.samples > self.config.max_batch:
            raise WireError("bad_request", f"batch of {job.samples} samples exceeds max_batch {self.config.max_batch}")
        with self._cond:
            if self._stop:
                raise WireError("not_ready", f"model {self.name} is shutting down")
            if len(self._pending) >= self.config.max_queue:
                self._counts["overloaded"] += 1
                raise WireError("overloaded", f"model {self.name}: {len(self._pending)} requests already queued")
            self._pending.append(job)
            self._cond.notify()

    def close(self, timeout: float = 2.0) -> None:
        """Stop the worker; queued jobs are answered with ``not_ready``."""
        with self._cond:
            self._stop = True
            left = list(self._pending)
            self._pending.clear()
            self._cond.notify_all()
        for job in left:
            job.done(None, WireError("not_ready", "service stopping"), BatchInfo(0, 0, 0.0, 0.0))
        self._thread.join(timeout)

    def stats(self) -> tuple[dict[str, int], dict[str, float]]:
        """(counters, timing medians in seconds) so far."""
        with self._cond:
            counts = dict(self._counts, queued=len(self._pending))
            timings = {
                "queue_s": statistics.median(self._queue_s) if self._queue_s else 0.0,
                "compute_s": statistics.median(self._compute_s) if self._compute_s else 0.0,
                "batch_requests": statistics.median(self._batch_requests) if self._batch_requests else 0.0,
            }
        return counts, timings

    def problem(self, stall_s: float) -> str | None:
        """Why this batcher can no longer serve (None: it can): its worker thread ended, or one
        batch has been computing for more than ``stall_s`` seconds."""
        with self._cond:
            if self._stop:
                return None
            if not self._thread.is_alive():
                return f"model {self.name}: the rollout worker ended ({self._died or 'no reason recorded'})"
            busy = self._busy_since
        if busy is not None and time.monotonic() - busy > stall_s:
            return (f"model {self.name}: one batch has been computing for {time.monotonic() - busy:.1f} s "
                    f"(bound {stall_s:g} s)")
        return None

    # ---- worker --------------------------------------------------------------------------------
    def _take_batch(self) -> list[Slice] | None:
        """Block for the oldest job, then gather compatible ones until full or its wait is over.
        Each job gives the samples that fit (all of a small one, a slice of a large one); a job taken
        whole leaves the queue, and so does a sliced one until its slice is computed (``_serve``
        puts its rest back at the end)."""
        cfg = self.config
        with self._cond:
            while not self._pending and not self._stop:
                self._cond.wait(0.5)
            if self._stop:
                return None
            self._drop_expired()
            if not self._pending:
                return []
            first = self._pending[0]
            cap = self._cap(first)
            deadline = first.enqueued + cfg.max_wait_s
            while True:
                batch, total = [], 0
                for job in self._pending:
                    room = cap - total
                    # whole if it fits; a slice only of one that needs slicing anyway (a request that
                    # fits one pass is not split over two)
                    if job.group == first.group and room > 0 and (job.left <= room or job.left > cap):
                        count = min(job.left, room)
                        batch.append(Slice(job, job.taken, count))
                        total += count
                remaining = deadline - time.monotonic()
                if total >= cap or remaining <= 0 or self._stop:
                    break
                self._cond.wait(remaining)
            for part in batch:
                part.job.taken += part.count
                self._pending.remove(part.job)
            return batch

    def _cap(self, job: Job) -> int:
        """Most samples of ``job``'s group in one forward pass: ``max_batch``, fewer where
        ``slice_work`` bounds B x H x N (one sample at least)."""
        if not self.config.slice_work:
            return self.config.max_batch
        h, n = int(job.actions.shape[1]), int(job.points.shape[0])
        return max(1, min(self.config.max_batch, self.config.slice_work // (h * n)))

    def _drop_expired(self) -> None:
        """Answer and forget queued jobs whose caller has given up (under ``_cond``): a request that
        waited out its caller's timeout would only delay the ones behind it."""
        now = time.monotonic()
        expired = [job for job in self._pending if job.expires <= now]
        for job in expired:
            self._pending.remove(job)
            self._counts["expired"] += 1
            info = BatchInfo(0, 0, now - job.enqueued, 0.0)
            try:
                job.done(None, WireError("overloaded", f"model {self.name}: dropped after the caller's timeout "
                                                       f"({now - job.enqueued:.2f} s in the queue)"), info)
            except Exception:
                log.exception("rollout reply callback failed")

    def _run(self) -> None:
        try:
            while True:
                batch = self._take_batch()
                if batch is None:
                    return
                if batch:
                    self._busy_since = time.monotonic()
                    try:
                        self._serve(batch)
                    finally:
                        self._busy_since = None
        except BaseException as exc:  # recorded for `problem`, which ends the service
            self._died = f"{type(exc).__name__}: {exc}"
            log.exception("rollout worker of %s died", self.name)

    def _serve(self, batch: list[Slice]) -> None:
        started = time.monotonic()
        first = batch[0].job
        sizes = [part.count for part in batch]
        try:
            points = torch.cat([p.job.points.expand(p.count, -1, -1) for p in batch])  # (S, N, 3)
            ee_points = torch.cat([p.job.ee_points.expand(p.count, -1, -1) for p in batch])  # (S, M, 3)
            actions = torch.cat([p.job.actions[p.start:p.start + p.count] for p in batch])  # (S, H, A)
            trajectory = self.rollout(points, first.material, ee_points, first.ee_arm, actions)  # (S, H, N, 3)
            parts = torch.split(trajectory, sizes)
            error = None
        except Exception as exc:  # one bad forward pass must not stop the worker
            log.debug("rollout of %d requests failed", len(batch), exc_info=True)
            parts, error = [None] * len(batch), exc
        compute_s = time.monotonic() - started
        finished: list[Job] = []
        with self._cond:
            c = self._counts
            c["samples"] += sum(sizes)
            c["batches"] += 1
            if len(batch) > 1:
                c["coalesced_requests"] += len(batch)
            c["max_batch_requests"] = max(c["max_batch_requests"], len(batch))
            self._compute_s.append(compute_s)
            self._batch_requests.append(len(batch))
            for piece, part in zip(batch, parts):
                job = piece.job
                if job.first_pass is None:
                    job.first_pass = started
                    self._queue_s.append(started - job.enqueued)
                job.compute_s += compute_s
                if error is None:
                    job.parts.append(part)
                if error is not None or piece.last:
                    finished.append(job)
                    c["requests"] += 1
                    c["errors"] += error is not None
                    c["sliced_requests"] += len(job.parts) > 1
                elif self._stop:
                    finished.append(job)
                else:  # the rest of a sliced request queues behind the ones that came meanwhile
                    self._pending.append(job)
                    self._cond.notify()
        for job in finished:
            info = BatchInfo(len(batch), sum(sizes), job.first_pass - job.enqueued, job.compute_s)
            if error is not None:
                result, failure = None, error
            elif job.taken < job.samples:
                result, failure = None, WireError("not_ready", "service stopping")
            else:
                result, failure = (job.parts[0] if len(job.parts) == 1 else torch.cat(job.parts)), None
            try:
                job.done(result, failure, info)
            except Exception:  # a reply callback must not kill the worker either
                log.exception("rollout reply callback failed")

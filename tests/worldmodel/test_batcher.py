"""services/worldmodel/batcher.py: the wait for company, with the worker idle.

tests/worldmodel/test_service_batcher.py holds the batcher to its rules with ``max_wait_s = 0``
(requests that queued while the worker was busy share a pass; limits, overload, failures, expiry,
health). This file covers what that leaves out: an idle worker's wait of up to ``max_wait_s`` for
compatible requests (the reason the batcher exists), the wait cut short by a full batch, a reply
callback that raises, and the timing medians. The model is an in-memory fake.
"""

from __future__ import annotations

import contextlib
import threading
import time
from collections.abc import Iterator

import torch

from services.worldmodel.batcher import BatcherConfig, Job, RolloutBatcher


class Shift:
    """Rollout = points shifted by the cumulative action; it counts its calls' batch sizes."""

    def __init__(self) -> None:
        self.calls: list[int] = []

    def rollout(self, points, material, ee_points, ee_arm, actions):
        self.calls.append(actions.shape[0])
        return points[:, None] + actions.cumsum(dim=1)[:, :, None]  # (S, H, N, 3)


def _job(value: float, done, b: int = 2, n: int = 4) -> Job:
    return Job(points=torch.full((n, 3), value), material=torch.ones(n, dtype=torch.uint8),
               ee_points=torch.zeros(1, 3), ee_arm=torch.zeros(1, dtype=torch.uint8),
               actions=torch.full((b, 3, 3), 0.1), done=done)


class Replies:
    def __init__(self) -> None:
        self.got: dict[float, tuple] = {}
        self.at: dict[float, float] = {}
        self._lock = threading.Condition()

    def to(self, key: float):
        def done(traj, err, info):
            with self._lock:
                self.got[key], self.at[key] = (traj, err, info), time.monotonic()
                self._lock.notify_all()
        return done

    def wait(self, n: int, timeout: float = 10.0) -> None:
        with self._lock:
            assert self._lock.wait_for(lambda: len(self.got) >= n, timeout), self.got.keys()


@contextlib.contextmanager
def _serving(max_batch: int, max_wait_s: float) -> Iterator[tuple[Shift, Replies, RolloutBatcher]]:
    model = Shift()
    batcher = RolloutBatcher(model.rollout, BatcherConfig(max_batch=max_batch, max_wait_s=max_wait_s))
    try:
        yield model, Replies(), batcher
    finally:
        batcher.close()


def test_an_idle_worker_waits_for_a_compatible_request_to_share_the_pass():
    with _serving(max_batch=64, max_wait_s=0.5) as (model, replies, batcher):
        sent = time.monotonic()
        batcher.submit(_job(1.0, replies.to(1.0)))
        batcher.submit(_job(2.0, replies.to(2.0)))
        batcher.submit(_job(3.0, replies.to(3.0), n=5))  # other particle count: not the same pass
        replies.wait(3)
        assert sorted(model.calls) == [2, 4]
        for key in (1.0, 2.0):
            traj, err, info = replies.got[key]
            assert err is None and info.requests == 2 and info.samples == 4
            torch.testing.assert_close(traj[:, -1], torch.full((2, 4, 3), key + 0.3))  # its own rows
            assert replies.at[key] - sent >= 0.5 - 0.01  # served at the end of the first one's wait
            assert info.queue_s >= 0.5 - 0.01
        assert replies.got[3.0][2].requests == 1


def test_a_full_batch_ends_the_wait_at_once():
    with _serving(max_batch=4, max_wait_s=1.0) as (model, replies, batcher):
        sent = time.monotonic()
        batcher.submit(_job(1.0, replies.to(1.0)))
        batcher.submit(_job(2.0, replies.to(2.0)))  # 2 + 2 = max_batch
        replies.wait(2)
        assert model.calls == [4]
        assert max(replies.at.values()) - sent < 0.9  # not the full second (generous: a loaded machine)


def test_a_reply_callback_that_raises_does_not_stop_the_worker():
    def broken(traj, err, info):
        raise RuntimeError("the caller's reply failed")

    with _serving(max_batch=64, max_wait_s=0.0) as (_, replies, batcher):
        batcher.submit(_job(1.0, broken))
        time.sleep(0.2)
        batcher.submit(_job(2.0, replies.to(2.0)))
        replies.wait(1)
        assert replies.got[2.0][1] is None
        assert batcher.problem(stall_s=30.0) is None
        counts, timings = batcher.stats()
        assert counts["requests"] == 2 and counts["errors"] == 0 and counts["queued"] == 0
        assert timings["compute_s"] > 0 and timings["batch_requests"] == 1

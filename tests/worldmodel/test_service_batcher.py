"""The rollout batcher: coalescing, limits, overload and failure handling (in-memory fake model)."""

from __future__ import annotations

import threading

import pytest
import torch

from services.common.codec import WireError
from services.worldmodel.batcher import BatcherConfig, Job, RolloutBatcher


class GatedModel:
    """Rollout = points shifted by the cumulative first action; the first call waits for a gate."""

    def __init__(self, fail: bool = False) -> None:
        self.calls: list[int] = []
        self.gate = threading.Event()
        self.entered = threading.Event()
        self.fail = fail

    def rollout(self, points, material, ee_points, ee_arm, actions):
        self.calls.append(actions.shape[0])
        self.entered.set()
        self.gate.wait(5.0)
        if self.fail:
            raise RuntimeError("boom")
        shift = actions[..., :3].cumsum(dim=1)  # (S, H, 3)
        return points[:, None] + shift[:, :, None]  # (S, H, N, 3)


class Results:
    def __init__(self) -> None:
        self.done = threading.Semaphore(0)
        self.items: dict[int, tuple] = {}

    def callback(self, i: int):
        def done(traj, err, info):
            self.items[i] = (traj, err, info)
            self.done.release()
        return done

    def wait(self, n: int) -> None:
        for _ in range(n):
            assert self.done.acquire(timeout=5.0)


def job(i: int, results: Results, b: int = 2, n: int = 4, h: int = 3) -> Job:
    return Job(
        points=torch.full((n, 3), float(i)), material=torch.ones(n, dtype=torch.uint8),
        ee_points=torch.zeros(1, 3), ee_arm=torch.zeros(1, dtype=torch.uint8),
        actions=torch.full((b, h, 3), 0.1 * i), done=results.callback(i),
    )


def test_requests_queued_while_busy_share_one_forward_pass() -> None:
    model, results = GatedModel(), Results()
    batcher = RolloutBatcher(model.rollout, BatcherConfig(max_batch=64, max_wait_s=0.0))
    try:
        batcher.submit(job(0, results))
        assert model.entered.wait(5.0)
        for i in range(1, 5):
            batcher.submit(job(i, results))
        model.gate.set()
        results.wait(5)
        assert model.calls == [2, 8]
        counts, timings = batcher.stats()
        assert counts["batches"] == 2 and counts["requests"] == 5 and counts["coalesced_requests"] == 4
        assert counts["max_batch_requests"] == 4 and counts["samples"] == 10
        for i in range(5):  # each request gets its own rows back
            traj, err, info = results.items[i]
            assert err is None and traj.shape == (2, 3, 4, 3)
            assert torch.allclose(traj[:, -1], torch.full((2, 4, 3), i + 0.3 * i))
            assert info.requests == (1 if i == 0 else 4)
    finally:
        batcher.close()


def test_incompatible_requests_and_max_batch_split_batches() -> None:
    model, results = GatedModel(), Results()
    batcher = RolloutBatcher(model.rollout, BatcherConfig(max_batch=7, max_wait_s=0.0))
    try:
        batcher.submit(job(0, results, b=1))
        assert model.entered.wait(5.0)
        for i in range(1, 4):
            batcher.submit(job(i, results, b=3))  # 3 + 3 fit in 7, a third does not
        batcher.submit(job(4, results, b=1, n=5))  # other particle count: its own pass
        model.gate.set()
        results.wait(5)
        assert sorted(model.calls[1:]) == [1, 3, 6]
    finally:
        batcher.close()


def test_full_queue_is_refused_as_overloaded() -> None:
    model, results = GatedModel(), Results()
    batcher = RolloutBatcher(model.rollout, BatcherConfig(max_queue=2, max_wait_s=0.0))
    try:
        batcher.submit(job(0, results))
        assert model.entered.wait(5.0)
        batcher.submit(job(1, results))
        batcher.submit(job(2, results))
        with pytest.raises(WireError) as exc:
            batcher.submit(job(3, results))
        assert exc.value.code == "overloaded"
        assert batcher.stats()[0]["overloaded"] == 1
        model.gate.set()
        results.wait(3)
    finally:
        batcher.close()


def test_a_failing_forward_pass_answers_every_request_and_the_worker_goes_on() -> None:
    model, results = GatedModel(fail=True), Results()
    model.gate.set()
    batcher = RolloutBatcher(model.rollout, BatcherConfig())
    try:
        batcher.submit(job(0, results))
        results.wait(1)
        assert isinstance(results.items[0][1], RuntimeError)
        model.fail = False
        batcher.submit(job(1, results))
        results.wait(1)
        assert results.items[1][1] is None
        assert batcher.stats()[0]["errors"] == 1
    finally:
        batcher.close()


def test_close_answers_queued_requests() -> None:
    model, results = GatedModel(), Results()
    batcher = RolloutBatcher(model.rollout, BatcherConfig(max_wait_s=0.0))
    batcher.submit(job(0, results))
    assert model.entered.wait(5.0)
    batcher.submit(job(1, results))
    threading.Timer(0.2, model.gate.set).start()
    batcher.close()
    results.wait(2)
    assert isinstance(results.items[1][1], WireError) and results.items[1][1].code == "not_ready"


def test_a_single_request_over_max_batch_is_a_bad_request() -> None:
    batcher = RolloutBatcher(GatedModel().rollout, BatcherConfig(max_batch=4))
    try:
        with pytest.raises(WireError, match="max_batch"):
            batcher.submit(job(0, Results(), b=5))
    finally:
        batcher.close()


def test_config_validation() -> None:
    with pytest.raises(ValueError, match="max_queue"):
        BatcherConfig(max_queue=0)
    with pytest.raises(ValueError, match="max_wait_s"):
        BatcherConfig(max_wait_s=-1.0)


def test_requests_whose_caller_gave_up_are_dropped_not_computed() -> None:
    import time

    model, results = GatedModel(), Results()
    batcher = RolloutBatcher(model.rollout, BatcherConfig(max_batch=64, max_wait_s=0.0))
    try:
        batcher.submit(job(0, results))
        assert model.entered.wait(5.0)  # the worker is busy with job 0
        for i in (1, 2):
            gone = job(i, results)
            gone.expires = time.monotonic()  # callers whose timeout is over by the time the worker is free
            batcher.submit(gone)
        batcher.submit(job(3, results))  # a caller that waits
        model.gate.set()
        results.wait(4)
        assert model.calls == [2, 2]  # job 0, then job 3 alone: the expired ones never reached the model
        for i in (1, 2):
            traj, err, _ = results.items[i]
            assert traj is None and isinstance(err, WireError) and err.code == "overloaded"
        assert results.items[3][1] is None and batcher.stats()[0]["expired"] == 2
    finally:
        batcher.close()


def test_an_expired_request_behind_a_waiting_one_is_dropped_and_the_worker_goes_on() -> None:
    """Issue 40's three queries, in memory: busy, then one that waits, then one that gives up. Removing
    the third compared it with the second by ``==`` (a dataclass comparing tensors) and killed the worker."""
    import time

    model, results = GatedModel(), Results()
    batcher = RolloutBatcher(model.rollout, BatcherConfig(max_batch=64, max_wait_s=0.0))
    try:
        batcher.submit(job(0, results))
        assert model.entered.wait(5.0)
        batcher.submit(job(1, results))  # no timeout
        gone = job(2, results)
        gone.expires = time.monotonic()
        batcher.submit(gone)
        model.gate.set()
        results.wait(3)
        assert results.items[1][1] is None and results.items[2][1].code == "overloaded"
        assert batcher.problem(stall_s=5.0) is None
        batcher.submit(job(3, results))
        results.wait(1)
        assert results.items[3][1] is None
    finally:
        batcher.close()


def test_a_compatible_request_behind_an_incompatible_one_is_served() -> None:
    """A request with another particle count queued in front of two compatible ones: taking the second
    of those out of the queue compared it with the incompatible one by ``==`` and killed the worker."""
    model, results = GatedModel(), Results()
    batcher = RolloutBatcher(model.rollout, BatcherConfig(max_batch=64, max_wait_s=0.0))
    try:
        batcher.submit(job(0, results))
        assert model.entered.wait(5.0)
        for i, n in ((1, 4), (2, 9), (3, 4)):
            batcher.submit(job(i, results, n=n))
        model.gate.set()
        results.wait(4)
        assert all(results.items[i][1] is None for i in range(4))
        assert batcher.problem(stall_s=5.0) is None
    finally:
        batcher.close()


def test_problem_names_a_dead_worker_and_a_batch_that_never_ends() -> None:
    import time

    model, results = GatedModel(), Results()
    batcher = RolloutBatcher(model.rollout, BatcherConfig(max_batch=64, max_wait_s=0.0))
    try:
        batcher.submit(job(0, results))
        assert model.entered.wait(5.0)
        assert batcher.problem(stall_s=5.0) is None
        time.sleep(0.3)
        assert "computing for" in batcher.problem(stall_s=0.2)
        model.gate.set()
        results.wait(1)
        deadline = time.monotonic() + 5.0  # the reply goes out a moment before the worker is idle
        while batcher.problem(stall_s=0.2) is not None and time.monotonic() < deadline:
            time.sleep(0.01)
        assert batcher.problem(stall_s=0.2) is None  # idle again
    finally:
        batcher.close()
    assert batcher.problem(stall_s=0.2) is None  # stopped on purpose: not a problem

    def broken(*_):
        raise SystemExit  # what no `except Exception` catches: the thread ends
    dead = RolloutBatcher(broken, BatcherConfig(max_batch=64, max_wait_s=0.0))
    try:
        dead.submit(job(1, results))
        time.sleep(0.3)
        assert "worker ended" in dead.problem(stall_s=5.0)
    finally:
        dead.close()


def test_a_large_request_is_served_in_slices_with_others_between_them() -> None:
    """Issue 40: one large rollout kept the one worker busy and the small rollouts behind it waited for
    all of it. Sliced (``slice_work``), the small one is served after the large one's first slice, and the
    large one's answer is the same as one pass would give."""
    model, results = GatedModel(), Results()
    batcher = RolloutBatcher(model.rollout, BatcherConfig(max_batch=64, max_wait_s=0.0, slice_work=24))
    try:
        large = job(0, results, b=8)  # 8 samples x H 3 x N 4 = 96 > 24: slices of 2 samples
        large.actions = torch.randn(8, 3, 3)
        batcher.submit(large)
        assert model.entered.wait(5.0)  # the large one's first slice is computing
        batcher.submit(job(1, results, b=1, h=2))
        model.gate.set()
        results.wait(2)
        assert model.calls == [2, 1, 2, 2, 2]
        assert list(results.items) == [1, 0]  # the small one first
        traj, err, info = results.items[0]
        whole = large.points[None, None] + large.actions.cumsum(dim=1)[:, :, None]  # (8, 3, 4, 3)
        assert err is None and torch.allclose(traj, whole)
        assert info.compute_s > 0
        counts, _ = batcher.stats()
        assert counts["requests"] == 2 and counts["batches"] == 5 and counts["sliced_requests"] == 1
        assert counts["samples"] == 9
    finally:
        batcher.close()


def test_a_sliced_request_whose_caller_gave_up_is_dropped_between_slices() -> None:
    import time

    model, results = GatedModel(), Results()
    batcher = RolloutBatcher(model.rollout, BatcherConfig(max_batch=64, max_wait_s=0.0, slice_work=24))
    try:
        large = job(0, results, b=8)
        batcher.submit(large)
        assert model.entered.wait(5.0)
        large.expires = time.monotonic()  # its caller stops waiting during the first slice
        model.gate.set()
        results.wait(1)
        traj, err, _ = results.items[0]
        assert traj is None and err.code == "overloaded"
        assert model.calls == [2] and batcher.stats()[0]["expired"] == 1
    finally:
        batcher.close()


def test_slice_work_bounds_coalesced_passes_too() -> None:
    model, results = GatedModel(), Results()
    batcher = RolloutBatcher(model.rollout, BatcherConfig(max_batch=64, max_wait_s=0.0, slice_work=48))
    try:
        batcher.submit(job(0, results, b=1))
        assert model.entered.wait(5.0)
        for i in range(1, 4):
            batcher.submit(job(i, results, b=3))  # 3 x H 3 x N 4 = 36 each: at most 4 samples (48) a pass
        model.gate.set()
        results.wait(4)
        assert model.calls == [1, 3, 3, 3]  # two would not fit one pass, and none is split over two
        assert all(results.items[i][1] is None and results.items[i][0].shape == (3, 3, 4, 3) for i in range(1, 4))
    finally:
        batcher.close()
    with pytest.raises(ValueError, match="slice_work"):
        BatcherConfig(slice_work=-1)

"""The rollout service over real Zenoh sessions on loopback, with a real (small) ParticleFormer."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
import torch

from services.common import keys
from services.common.bus import RemoteError
from services.common.geometry import chamfer_hausdorff
from services.common.messages import ModelCard, RolloutReply, RolloutRequest, Stats
from services.planner.toys import PushModel
from services.worldmodel.batcher import BatcherConfig
from services.worldmodel.service import Limits, ModelServer, RolloutService, WorldModelSettings
from tests.planner.helpers import grid_snapshot, tiny_particleformer, wait_served

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def model():
    return tiny_particleformer("pf-tiny")


def serve(bus, name, model, max_batch=64, max_wait_s=0.002, max_queue=32, max_particles=500, max_work=0):
    server = ModelServer(name, model, Limits(max_batch, 10, max_particles, max_work),
                         BatcherConfig(max_batch=max_batch, max_wait_s=max_wait_s, max_queue=max_queue))
    return RolloutService(bus, {name: server})


def serve_and_wait(bus_pair, name, model, **kwargs):
    service = serve(bus_pair[0], name, model, **kwargs)
    wait_served(bus_pair[1], name)
    return service


def actions(b: int, h: int = 3, scale: float = 0.01, seed: int = 0) -> np.ndarray:
    return (np.random.default_rng(seed).standard_normal((b, h, 3)) * scale).astype(np.float32)


def test_info_and_every_return_kind_match_the_model_in_process(bus_pair, model) -> None:
    server_bus, client = bus_pair
    service = serve_and_wait(bus_pair, "tiny", model)
    try:
        card = client.query(keys.worldmodel_info("tiny"), None, ModelCard, timeout=5.0)
        assert card.kind == "particleformer" and card.materials == [1, 2] and card.action_dim == 3
        assert card.max_batch == 64 and card.device == "cpu"
        snap = grid_snapshot(5)
        u = actions(4)
        key = keys.worldmodel_rollout("tiny")
        expected = model.rollout(snap.points[None], snap.material, snap.ee_points[None], snap.ee_arm, u).numpy()
        traj = client.query(key, RolloutRequest(state=snap, actions=u, return_="trajectory"), RolloutReply, 10.0)
        assert traj.states.shape == (4, 3, 25, 3) and traj.model == "tiny"
        np.testing.assert_allclose(traj.states, expected, atol=1e-5)
        final = client.query(key, RolloutRequest(state=snap, actions=u, return_="final"), RolloutReply, 10.0)
        np.testing.assert_allclose(final.states, expected[:, -1], atol=1e-5)
        goal = snap.points + np.float32([0.05, 0.0, 0.0])
        req = RolloutRequest(state=snap, actions=u, return_="cost", goal=goal,
                             cost_weights={"chamfer": 2.0, "hausdorff": 0.5})
        costs = client.query(key, req, RolloutReply, 10.0).costs
        cd, hd = chamfer_hausdorff(torch.tensor(expected[:, -1]), torch.tensor(goal)[None])
        np.testing.assert_allclose(costs, (2.0 * cd + 0.5 * hd).numpy(), rtol=1e-4)
        stats = client.query(service.stats_key, None, Stats, timeout=5.0)
        assert stats.counters["tiny.requests"] == 3
    finally:
        service.close()


def test_bad_requests_get_bad_request_and_the_service_keeps_serving(bus_pair, model) -> None:
    server_bus, client = bus_pair
    service = serve_and_wait(bus_pair, "tiny", model, max_batch=8, max_particles=30, max_work=8 * 10 * 25 - 1)
    key = keys.worldmodel_rollout("tiny")
    try:
        cases = {
            "particle_count": RolloutRequest(state=grid_snapshot(6), actions=actions(2)),  # 36 > 30
            "unknown_material": RolloutRequest(state=grid_snapshot(5, material=4), actions=actions(2)),
            "batch_too_large": RolloutRequest(state=grid_snapshot(5), actions=actions(9)),
            "action_dim": RolloutRequest(state=grid_snapshot(5), actions=np.zeros((2, 3, 6), np.float32)),
            "horizon": RolloutRequest(state=grid_snapshot(5), actions=actions(2, h=11)),
            "too_much_work": RolloutRequest(state=grid_snapshot(5), actions=actions(8, h=10)),  # 2,000 > 1,999
        }
        for kind, req in cases.items():
            with pytest.raises(RemoteError) as exc:
                client.query(key, req, RolloutReply, timeout=5.0)
            assert exc.value.code == "bad_request", kind
        # NaN never reaches the model: the payload is rejected while decoding.
        req = RolloutRequest(state=grid_snapshot(5), actions=actions(2))
        raw = bytearray(req.encode())
        nan = np.float32(np.nan).tobytes()
        at = raw.find(actions(2).tobytes()[:8])
        raw[at:at + 4] = nan
        reply = list(client.session.get(key, payload=bytes(raw), timeout=5.0))[0]
        assert reply.err is not None and b"bad_request" in reply.err.payload.to_bytes()
        ok = client.query(key, RolloutRequest(state=grid_snapshot(5), actions=actions(2)), RolloutReply, 10.0)
        assert ok.states.shape == (2, 25, 3)
        counters = service.stats().counters
        for kind in cases:
            assert counters[f"tiny.rejected_{kind}"] == 1
    finally:
        service.close()


def test_concurrent_queries_are_coalesced_into_fewer_forward_passes(bus_pair, model) -> None:
    server_bus, client = bus_pair
    service = serve_and_wait(bus_pair, "tiny", model, max_wait_s=0.2)
    key = keys.worldmodel_rollout("tiny")
    snap = grid_snapshot(5)
    replies: list[RolloutReply] = []
    lock = threading.Lock()

    def ask(i: int) -> None:
        r = client.query(key, RolloutRequest(state=snap, actions=actions(4, seed=i)), RolloutReply, 10.0)
        with lock:
            replies.append(r)

    try:
        threads = [threading.Thread(target=ask, args=(i,)) for i in range(8)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(15.0)
        assert len(replies) == 8
        counters = service.stats().counters
        assert counters["tiny.requests"] == 8
        assert counters["tiny.batches"] < 8
        assert counters["tiny.coalesced_requests"] >= 2
        assert max(r.batch_requests for r in replies) >= 2
    finally:
        service.close()


class SlowModel(PushModel):
    def rollout(self, *args):
        time.sleep(1.0)  # long enough that all five queries arrive while the first is computing
        return super().rollout(*args)


def test_a_full_queue_answers_overloaded(bus_pair) -> None:
    server_bus, client = bus_pair
    service = serve_and_wait(bus_pair, "slow", SlowModel(), max_queue=1, max_wait_s=0.0)
    key = keys.worldmodel_rollout("slow")
    codes: list[str] = []
    lock = threading.Lock()

    def ask(i: int) -> None:
        try:
            client.query(key, RolloutRequest(state=grid_snapshot(4), actions=actions(2, seed=i)), RolloutReply, 10.0)
            code = "ok"
        except RemoteError as exc:
            code = exc.code
        with lock:
            codes.append(code)

    try:
        threads = [threading.Thread(target=ask, args=(i,)) for i in range(5)]
        for t in threads:
            t.start()
            time.sleep(0.02)
        for t in threads:
            t.join(15.0)
        assert codes.count("overloaded") >= 2 and "ok" in codes
        assert service.stats().counters["slow.overloaded"] == codes.count("overloaded")
    finally:
        service.close()


def test_settings_parse_model_specs() -> None:
    assert WorldModelSettings(model=["a=x.pt"]).model == ["a=x.pt"]
    with pytest.raises(ValueError, match="NAME=CHECKPOINT"):
        WorldModelSettings(model=["x.pt"])
    with pytest.raises(ValueError, match="model name"):
        WorldModelSettings(model=["a/b=x.pt"])

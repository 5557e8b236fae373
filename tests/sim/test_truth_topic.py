"""Ground truth always goes to pf/particles/<scene>_truth; pf/particles/<scene> only with
publish_truth (otherwise perception owns that key)."""

import threading
import time

import pytest

from services.common import keys
from services.common.bus import NoReply
from services.common.messages import ParticleSnapshot
from services.sim.service import SimService
from services.sim.settings import SimSettings
from tests.conftest import wait_until


@pytest.mark.parametrize("publish_truth", [True, False])
def test_truth_topic_and_scene_key(bus_pair, publish_truth):
    server, client = bus_pair
    svc = SimService(SimSettings(task="box_pushing", scene="tt", publish_truth=publish_truth), server)
    stop = threading.Event()
    loop = threading.Thread(target=svc.run, args=(stop,), daemon=True)
    loop.start()
    try:
        truth, scene = [], []
        client.subscribe(keys.particles_truth("tt"), ParticleSnapshot, lambda m, k: truth.append(m))
        client.subscribe(keys.particles("tt"), ParticleSnapshot, lambda m, k: scene.append(m))
        assert wait_until(lambda: len(truth) >= 5, 15.0)
        time.sleep(0.3)
        assert all(m.source == "sim-truth" for m in truth)
        assert (len(scene) > 0) == publish_truth
        latest = client.query(keys.particles_truth("tt"), None, ParticleSnapshot, timeout=3.0)
        assert latest.points.shape == (150, 3)
        if not publish_truth:
            with pytest.raises(NoReply):
                client.query(keys.particles("tt"), None, ParticleSnapshot, timeout=0.5)
    finally:
        stop.set()
        loop.join(5)

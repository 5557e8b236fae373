"""A snapshot's age is the older of its time since arrival and its stamp's age (less the allowed
clock skew): a snapshot that waited in a starved process's queue arrives late and looks fresh."""

from __future__ import annotations

import time

import numpy as np

from services.common import keys
from services.common.bus import Bus
from services.common.messages import ObjectInfo, ParticleSnapshot
from services.planner.service import snapshot_and_age
from tests.conftest import peer_settings, wait_until


def snap(stamp: float) -> ParticleSnapshot:
    return ParticleSnapshot(seq=1, scene="age", points=np.zeros((2, 3), np.float32), material=np.ones(2, np.uint8),
                            object_id=np.ones(2, np.uint16), objects=[ObjectInfo(id=1, name="box", material=1)],
                            ee_points=np.zeros((1, 3), np.float32), source="sim-truth", stamp=stamp)


def test_a_late_delivered_snapshot_is_as_old_as_its_stamp(endpoint):
    with Bus.open(peer_settings(listen=endpoint), "test", "planner") as planner, \
            Bus.open(peer_settings(connect=endpoint), "test", "perception") as perception:
        latest = planner.subscribe_latest(keys.particles("age"), ParticleSnapshot)
        pub = perception.publisher(keys.particles("age"), ParticleSnapshot)
        # stamped 6 s ago, delivered now (as after a stall): arrival says fresh, the stamp says stale
        assert wait_until(lambda: pub.put(snap(time.time() - 6.0)) or latest.get() is not None, 5.0)
        assert latest.age() < 1.0
        _, age = snapshot_and_age(latest, clock_skew=0.25)
        assert 5.5 < age < 6.5
        # a fresh stamp: the arrival time rules; the skew forgives a sender clock a little ahead
        pub.put(snap(time.time() + 0.2))
        assert wait_until(lambda: latest.get().stamp > time.time(), 5.0)
        _, age = snapshot_and_age(latest, clock_skew=0.25)
        assert age < 1.0

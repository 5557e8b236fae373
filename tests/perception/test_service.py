"""The perception service over real Zenoh: sim frames in, snapshots out; replay in a subprocess."""

from __future__ import annotations

import time

import numpy as np
import pytest
import yaml

from services.common import keys
from services.common.bus import RemoteError
from services.common.messages import ParticleSnapshot, StereoFrame, Stats
from services.perception.calibration import StereoCalibration
from services.perception.config import PerceptionConfig
from services.perception.service import FrameMailbox, PerceptionService
from services.perception.settings import PerceptionSettings
from services.perception.sources import Frame, stereo_from_frame, write_replay
from tests.conftest import free_port, spawn, wait_until
from tests.perception.conftest import OBJECTS


def _frame(scene, seq: int, segmentation: bool = True) -> Frame:
    cam = scene.camera
    calib = StereoCalibration.rectified(cam.K, cam.baseline, cam.size, cam.T_base_cam)
    return Frame(seq=seq, stamp=time.time(), left=scene.left, right=scene.right, calib=calib,
                 segmentation=scene.segmentation if segmentation else None)


def test_mailbox_keeps_the_newest_and_counts_stale():
    box = FrameMailbox()
    assert box.take(0.01) is None
    for i in range(3):
        box.put(i)
    assert box.take(0.01) == 2 and box.dropped == 2 and box.received == 3
    assert box.take(0.01) is None


@pytest.fixture
def service(bus_pair):
    server, client = bus_pair
    settings = PerceptionSettings(scene="table", cam="left", stats_period=0.2)
    svc = PerceptionService(settings, PerceptionConfig(objects=OBJECTS), server)
    server.subscribe(keys.camera_stereo("left"), StereoFrame, svc.on_stereo)
    svc.start()
    try:
        yield svc, client
    finally:
        svc.stop()


def test_sim_frames_become_snapshots_over_zenoh(service, scene):
    svc, client = service
    with pytest.raises(RemoteError) as err:  # nothing perceived yet
        client.query(keys.particles("table"), None, ParticleSnapshot, timeout=2.0)
    assert err.value.code == "not_ready"
    got: list[ParticleSnapshot] = []
    stats: list[Stats] = []
    client.subscribe(keys.particles("table"), ParticleSnapshot, lambda m, k: got.append(m))
    client.subscribe(keys.service_stats("perception", svc.bus.instance), Stats, lambda m, k: stats.append(m))
    pub = client.publisher(keys.camera_stereo("left"), StereoFrame)
    assert wait_until(lambda: pub.matched, 10.0)
    pub.put(stereo_from_frame(_frame(scene, 7)))
    assert wait_until(lambda: got, 30.0)
    snap = got[0]
    assert snap.seq == 7 and snap.scene == "table" and snap.source == "perception"
    assert snap.points.shape == (400, 3) and np.isfinite(snap.points).all()
    assert sorted(set(snap.object_id.tolist())) == [0, 1, 2]
    assert all(o.present for o in snap.objects)
    box = snap.points[snap.object_id == 0]
    assert np.abs(box[:, 2].max() - 0.06) < 0.006  # the box top at 6 cm
    latest = client.query(keys.particles("table"), None, ParticleSnapshot, timeout=2.0)
    assert latest.seq == 7 and np.array_equal(latest.points, snap.points)
    assert wait_until(lambda: stats and stats[-1].counters.get("published", 0) >= 1, 20.0)
    assert {"rectify", "masks", "disparity", "sampling", "total"} <= set(stats[-1].timings)


def test_bad_and_empty_frames_are_counted_and_the_service_keeps_serving(service, scene):
    svc, client = service
    got: list[ParticleSnapshot] = []
    client.subscribe(keys.particles("table"), ParticleSnapshot, lambda m, k: got.append(m))
    pub = client.publisher(keys.camera_stereo("left"), StereoFrame)
    assert wait_until(lambda: pub.matched, 10.0)
    client.put_raw(keys.camera_stereo("left"), b"\x93garbage")
    empty = _frame(scene, 1)
    empty.left = np.full_like(scene.left, 128)  # grey: no colour matches any object
    empty.right = empty.left
    pub.put(stereo_from_frame(empty))
    assert wait_until(lambda: got, 30.0)
    assert all(not o.present for o in got[0].objects) and got[0].points.shape == (0, 3)
    pub.put(stereo_from_frame(_frame(scene, 2)))
    assert wait_until(lambda: len(got) >= 2, 30.0)
    assert got[-1].seq == 2 and got[-1].points.shape == (400, 3)
    stats = svc.stats().counters
    assert stats["bad_frame:empty_masks"] == 1
    assert any(k.startswith("faults.bad_message") for k in stats)
    assert stats["absent:box"] == 1


def test_stale_frames_are_dropped_under_load(service, scene):
    svc, client = service
    # block: the burst must reach the service whole; Zenoh's default drops samples when its queue fills
    pub = client.publisher(keys.camera_stereo("left"), StereoFrame, block=True)
    assert wait_until(lambda: pub.matched, 10.0)
    msg = stereo_from_frame(_frame(scene, 0))
    for seq in range(12):  # far faster than the pipeline runs
        msg.seq = seq
        pub.put(msg)
    assert wait_until(lambda: svc.mailbox.received == 12, 30.0)
    assert wait_until(lambda: svc.latest is not None and svc.latest.seq == 11, 30.0)
    counters = svc.stats().counters
    assert counters["dropped_stale"] >= 1
    assert counters["published"] + counters["dropped_stale"] == 12


def test_replay_service_subprocess(tmp_path, scene):
    cam = scene.camera
    calib = StereoCalibration.rectified(cam.K, cam.baseline, cam.size, cam.T_base_cam)
    folder = write_replay(tmp_path / "replay", [(scene.left, scene.right)] * 2, calib)
    (folder / "left" / "000002.png").write_bytes(b"not a png")  # a bad frame
    (folder / "right" / "000002.png").write_bytes(b"not a png")
    import cv2
    for side in ("left", "right"):  # a pair that does not match the calibration's size
        cv2.imwrite(str(folder / side / "000003.png"), np.zeros((90, 160, 3), np.uint8))
    cfg = tmp_path / "objects.yaml"
    cfg.write_text(yaml.safe_dump({"objects": OBJECTS}))
    port = free_port()
    proc = spawn("perception", "--scene", "replayed", "--source", "replay", "--replay", str(folder),
                 "--objects", str(cfg), "--rate", "5", "--loop", "--listen", f"tcp/127.0.0.1:{port}",
                 "--stats-period", "0.5")
    from services.common.bus import Bus
    from tests.conftest import peer_settings
    try:
        with Bus.open(peer_settings(connect=f"tcp/127.0.0.1:{port}"), "test", "client") as client:
            got, stats = [], []
            client.subscribe(keys.particles("replayed"), ParticleSnapshot, lambda m, k: got.append(m))
            client.subscribe(keys.STATS_ALL, Stats, lambda m, k: stats.append(m))
            assert wait_until(lambda: len(got) >= 2, 60.0), proc.poll()
            assert got[-1].source == "replay" and got[-1].points.shape == (400, 3)
            assert wait_until(lambda: stats and stats[-1].counters.get("bad_frame:undecodable", 0) >= 1
                              and stats[-1].counters.get("bad_frame:wrong_size", 0) >= 1, 20.0)
            snap = client.query(keys.particles("replayed"), None, ParticleSnapshot, timeout=3.0)
            assert snap.points.shape == (400, 3)
    finally:
        proc.terminate()
        out, _ = proc.communicate(timeout=10)
    assert proc.returncode == 0, out
    assert "bad_frame:undecodable" in out and "Hz" in out

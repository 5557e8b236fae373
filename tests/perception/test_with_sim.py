"""The perception service on the real simulator's rendered frames over Zenoh (`pf sim --render`)."""

from __future__ import annotations

import numpy as np

from services.common import keys
from services.common.bus import Bus
from services.common.messages import ParticleSnapshot, StereoFrame
from services.perception.config import load_config
from services.perception.service import PerceptionService
from services.perception.settings import PerceptionSettings
from tests.conftest import free_port, peer_settings, spawn, wait_until

CONFIG = "box_pushing"  # the shipped config of the simulator task


def test_perceived_box_matches_the_simulator_truth():
    port = free_port()
    # perception owns pf/particles/table; the simulator keeps its truth on pf/particles/table_truth
    sim = spawn("sim", "--task", "box_pushing", "--render", "--scene", "table", "--cam", "zed",
                "--no-publish-truth", "--seed", "3", "--listen", f"tcp/127.0.0.1:{port}")
    try:
        with Bus.open(peer_settings(connect=f"tcp/127.0.0.1:{port}"), "perception", "test") as bus:
            settings = PerceptionSettings(scene="table", cam="zed", stats_period=0.5)
            svc = PerceptionService(settings, load_config(CONFIG), bus)
            truth: dict[int, ParticleSnapshot] = {}
            bus.subscribe(keys.particles_truth("table"), ParticleSnapshot, lambda m, k: truth.__setitem__(m.seq, m))
            seen: list[ParticleSnapshot] = []
            bus.subscribe(keys.particles("table"), ParticleSnapshot, lambda m, k: seen.append(m))
            bus.subscribe(keys.camera_stereo("zed"), StereoFrame, svc.on_stereo)
            svc.start()
            try:
                assert wait_until(lambda: len(seen) >= 3 and any(m.seq in truth for m in seen), 90.0), sim.poll()
            finally:
                svc.stop()
            snap = [m for m in seen if m.seq in truth][-1]
            gt = truth[snap.seq]  # the frame's own ground truth (same seq)
            assert all(m.source == "perception" for m in seen) and [o.name for o in snap.objects] == ["box"]
            assert snap.objects[0].present and snap.points.shape == (150, 3)
            def centre(p):
                return (p.min(0) + p.max(0)) / 2

            assert np.linalg.norm(centre(snap.points) - centre(gt.points)) < 0.008
            ext, gt_ext = np.ptp(snap.points, axis=0), np.ptp(gt.points, axis=0)
            assert np.abs(ext - gt_ext).max() < 0.012  # completed box: same size as the truth
            counters = svc.stats().counters
            assert counters["published"] >= 3 and counters.get("bad_frames", 0) == 0
    finally:
        sim.terminate()
        sim.communicate(timeout=10)

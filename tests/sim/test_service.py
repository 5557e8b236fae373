"""`pf sim` over real Zenoh: snapshots at the control period, a commanded push moves the box,
malformed requests get SPEC error replies while the world keeps stepping."""

import signal
import statistics
import threading
import time

import numpy as np
import pytest

from services.common import keys
from services.common.bus import Bus, NoReply, RemoteError
from services.common.messages import ParticleSnapshot, RobotCommand, RobotState, SimControl, SimStatus, Stats
from services.sim.service import SimService
from services.sim.settings import TASK_NAMES, SimSettings
from services.sim.tasks import TASKS
from tests.conftest import peer_settings, spawn, wait_until

SCENE = "t"


@pytest.fixture
def running_sim(bus_pair):
    server, client = bus_pair
    svc = SimService(SimSettings(task="box_pushing", scene=SCENE, seed=2, multicast_scouting=False), server)
    stop = threading.Event()
    loop = threading.Thread(target=svc.run, args=(stop,), daemon=True)
    loop.start()

    def answers() -> bool:  # declarations reach the client asynchronously
        try:
            control(client, command="status")
            return True
        except NoReply:
            return False

    assert wait_until(answers, 10.0)
    try:
        yield svc, client
    finally:
        stop.set()
        loop.join(5)


def control(client, **kw) -> SimStatus:
    return client.query(keys.sim_control(SCENE), SimControl(**kw), SimStatus, timeout=10.0)


def test_task_names_match_the_builders():
    assert TASK_NAMES == tuple(TASKS)


def test_snapshots_arrive_every_control_period(running_sim):
    svc, client = running_sim
    got: list[tuple[float, ParticleSnapshot]] = []
    client.subscribe(keys.particles(SCENE), ParticleSnapshot, lambda m, k: got.append((time.monotonic(), m)))
    assert wait_until(lambda: len(got) >= 15, 10.0)
    gaps = np.diff([t for t, _ in got])
    assert 0.08 <= statistics.median(gaps) <= 0.12, gaps
    snap = got[-1][1]
    assert snap.source == "sim-truth" and snap.scene == SCENE
    assert snap.points.shape == (150, 3) and snap.ee_points.shape[1] == 3
    assert [o.name for o in snap.objects] == ["box"]
    seqs = [m.seq for _, m in got]
    assert seqs == sorted(seqs)
    latest = client.query(keys.particles(SCENE), None, ParticleSnapshot, timeout=2.0)
    assert latest.seq >= seqs[0]
    stats = client.query(keys.service_stats("sim", svc.bus.instance), None, Stats, timeout=2.0)
    assert stats.counters["frames"] >= 14 and 0 < stats.timings["step"] < 0.1   # real time with room


def test_commanded_push_moves_the_box(running_sim):
    svc, client = running_sim
    status = control(client, command="reset", state="demo")
    assert status.info["state"] == "demo" and status.frame == 0
    assert control(client, command="pause").paused
    box0 = client.query(keys.particles(SCENE), None, ParticleSnapshot).points.mean(0)
    arm = keys.sim_robot(SCENE, "left")
    start = client.query(arm, None, RobotState).ee_pose[:3]
    for _ in range(25):  # 25 periods of 1.5 cm towards -x: contact after ~5 cm, then 30 cm of push
        state = client.query(arm, RobotCommand(kind="ee_delta", value=np.array([-0.015, 0, 0])), RobotState)
        assert state.mode == "paused"
        control(client, command="step", steps=1)
    end = client.query(arm, None, RobotState).ee_pose[:3]
    np.testing.assert_allclose(end - start, [-0.375, 0, 0], atol=1e-4)
    box1 = client.query(keys.particles(SCENE), None, ParticleSnapshot).points.mean(0)
    assert box1[0] < box0[0] - 0.2 and abs(box1[1] - box0[1]) < 0.1, (box0, box1)
    assert control(client, command="resume").paused is False


def test_malformed_requests_get_error_replies_and_the_world_keeps_stepping(running_sim):
    svc, client = running_sim
    ctl, arm = keys.sim_control(SCENE), keys.sim_robot(SCENE, "left")

    def error_code(key, payload):
        replies = list(client.session.get(key, payload=payload, timeout=3.0))
        assert len(replies) == 1 and replies[0].err is not None
        from services.common.messages import ErrorReply
        return ErrorReply.decode(replies[0].err.payload.to_bytes()).code

    assert error_code(ctl, b"\x93garbage") == "bad_request"
    assert error_code(arm, b"not msgpack at all") == "bad_request"
    with pytest.raises(RemoteError) as e:
        control(client, command="load", task="juggling")
    assert e.value.code == "bad_request"
    with pytest.raises(RemoteError) as e:
        control(client, command="reset", state="nowhere")
    assert e.value.code == "bad_request"
    with pytest.raises(RemoteError) as e:
        client.query(keys.sim_robot(SCENE, "right"), None, RobotState)
    assert e.value.code == "bad_request" and "left" in e.value.message
    with pytest.raises(RemoteError) as e:
        client.query(arm, RobotCommand(kind="joints", value=np.zeros(6)), RobotState)
    assert e.value.code == "bad_request"
    frame = control(client, command="status").frame
    assert wait_until(lambda: control(client, command="status").frame >= frame + 3, 5.0)
    assert sum(v for k, v in svc.bus.counters.items() if "bad_request" in k) >= 5


def test_load_switches_task_and_arms(running_sim):
    svc, client = running_sim
    status = control(client, command="load", task="rope_maneuver", seed=1)
    assert status.task == "rope_maneuver" and status.arms == ["left", "right"]
    right = client.query(keys.sim_robot(SCENE, "right"), None, RobotState)
    assert right.gripper == 1.0   # the rope end is held
    assert control(client, command="rate", real_time_factor=4.0).real_time_factor == 4.0


def test_pf_sim_subprocess_serves_and_stops_on_sigterm(endpoint):
    proc = spawn("sim", "--task", "box_pushing", "--scene", SCENE, "--listen", endpoint,
                 "--no-multicast-scouting")
    try:
        with Bus.open(peer_settings(connect=endpoint), "test", "probe") as bus:
            assert wait_until(lambda: any("alive/sim/" in k for k in bus.alive()), 60.0)
            status = bus.query(keys.sim_control(SCENE), SimControl(command="status"), SimStatus, timeout=5.0)
            assert status.task == "box_pushing" and not status.paused
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(10) == 0
    finally:
        if proc.poll() is None:
            proc.kill()


def test_rendering_publishes_stereo_frames_beside_real_time_physics(bus_pair):
    from services.common.messages import StereoFrame
    server, client = bus_pair
    svc = SimService(SimSettings(task="box_pushing", scene=SCENE, render=True, width=160, height=96,
                                 multicast_scouting=False), server)
    frames, snaps = [], []
    client.subscribe(keys.camera_stereo("zed"), StereoFrame, lambda m, k: frames.append(m))
    client.subscribe(keys.particles(SCENE), ParticleSnapshot, lambda m, k: snaps.append(time.monotonic()))
    stop = threading.Event()
    threads = [threading.Thread(target=svc.run, args=(stop,), daemon=True),
               threading.Thread(target=svc.render_loop, args=(stop,), daemon=True)]
    for t in threads:
        t.start()
    try:
        assert wait_until(lambda: len(frames) >= 2 and len(snaps) >= 12, 30.0)
    finally:
        stop.set()
        for t in threads:
            t.join(5)
    f = frames[-1]
    assert f.left.shape == (96, 160, 3) and f.right.shape == (96, 160, 3) and f.baseline == pytest.approx(0.12)
    assert 1 in np.unique(f.segmentation) and np.isfinite(f.depth).all()
    assert not np.array_equal(f.left, f.right)   # two viewpoints
    assert 0.08 <= statistics.median(np.diff(snaps)) <= 0.13   # physics keeps its period

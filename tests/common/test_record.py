"""`pf record`, `pf record info` and `pf replay` as real processes over loopback Zenoh sessions."""

from __future__ import annotations

import datetime
import signal
import subprocess
import time

import numpy as np
import pytest
from mcap.exceptions import EndOfFile
from mcap.reader import NonSeekingReader, make_reader

from services.common import keys
from services.common.bus import Bus
from services.common.messages import ObjectInfo, ParticleSnapshot, RobotState
from services.common.recording import (McapRecorder, RecordConfig, ReplayConfig, _stamp_ns, message_type,
                                       read_messages, replay_main, rotated_path)
from tests.conftest import free_port, peer_settings, spawn, wait_routed, wait_until

SCENE = "demo"
ARM = "left"
PARTICLES = keys.particles(SCENE)
STATE = keys.robot_state(ARM)


def snapshot(seq: int) -> ParticleSnapshot:
    return ParticleSnapshot(seq=seq, scene=SCENE, points=np.full((2, 3), seq * 0.01, np.float32),
                            material=np.ones(2, np.uint8), object_id=np.ones(2, np.uint16),
                            objects=[ObjectInfo(id=1, name="box", material=1)],
                            ee_points=np.zeros((1, 3), np.float32), source="perception")


def state(i: int) -> RobotState:
    return RobotState(arm=ARM, joints=np.full(6, i, np.float32), ee_pose=np.array([0, 0, 0, 1, 0, 0, 0], np.float32))


def bus_flags(connect: str) -> list[str]:
    return ["--listen", f"tcp/127.0.0.1:{free_port()}", "--connect", connect, "--no-multicast-scouting"]


def wait_alive(bus: Bus, service: str, timeout: float = 20.0) -> None:
    assert wait_until(lambda: any(f"/{service}/" in k for k in bus.alive()), timeout), f"{service} never came up"


def publish(bus: Bus, n: int, period: float = 0.01) -> list[bytes]:
    """N snapshots on PARTICLES and a RobotState after every other one; returns the snapshot payloads."""
    payloads = []
    pub = bus.publisher(PARTICLES, ParticleSnapshot, block=True)
    robot = bus.publisher(STATE, RobotState, block=True)
    for seq in range(n):
        msg = snapshot(seq)
        payloads.append(msg.encode())
        pub.put(msg)
        if seq % 2 == 0:
            robot.put(state(seq))
        time.sleep(period)
    return payloads


def flushed(path) -> int:
    """Messages a reader finds in ``path`` so far (the recorder flushes every --flush-seconds)."""
    try:
        return sum(1 for _ in read_messages(path))
    except (OSError, ValueError):
        return 0


def stop(proc, sig=signal.SIGINT, timeout: float = 20.0) -> str:
    proc.send_signal(sig)
    out, _ = proc.communicate(timeout=timeout)
    return out


@pytest.fixture
def publisher(endpoint):
    with Bus.open(peer_settings(listen=endpoint), "test", "pub") as bus:
        yield endpoint, bus


@pytest.mark.timeout(120)
def test_record_info_and_replay_reproduce_the_particle_stream(publisher, tmp_path):
    endpoint, bus = publisher
    out = tmp_path / "run.mcap"
    rec = spawn("record", "--out", str(out), *bus_flags(endpoint))
    try:
        wait_alive(bus, "record")
        assert wait_routed(bus, PARTICLES) and wait_routed(bus, STATE)
        sent = publish(bus, 30)
        assert wait_until(lambda: flushed(out) >= 45, 20.0)  # 30 snapshots and 15 states on disk
    finally:
        summary = stop(rec)
    assert rec.returncode == 0, summary
    assert PARTICLES in summary and STATE in summary and " 30 " in summary, summary

    with open(out, "rb") as f:  # the mcap reader alone, with the summary section a clean stop writes
        reader = make_reader(f)
        summ = reader.get_summary()
        channels = {c.topic: c for c in summ.channels.values()}
        assert channels[PARTICLES].message_encoding == "application/msgpack"
        assert channels[STATE].message_encoding == "application/msgpack"
        assert summ.schemas[channels[PARTICLES].schema_id].name == "pf.ParticleSnapshot.v1"
        assert summ.schemas[channels[STATE].schema_id].name == "pf.RobotState.v1"
        assert summ.statistics.channel_message_counts[channels[PARTICLES].id] == 30
        assert summ.statistics.channel_message_counts[channels[STATE].id] == 15
        recorded = [m.data for _, c, m in reader.iter_messages() if c.topic == PARTICLES]
    assert recorded == sent

    info = spawn("record", "info", str(out))
    text, _ = info.communicate(timeout=60)
    assert info.returncode == 0, text
    lines = {line.split()[0]: line.split() for line in text.splitlines() if line.startswith("pf/")}
    assert lines[PARTICLES][1:3] == ["pf.ParticleSnapshot.v1", "30"], text
    assert lines[STATE][1:3] == ["pf.RobotState.v1", "15"], text
    assert "time span" in text

    received: list[tuple[int, bytes]] = []
    states: list[bytes] = []
    with Bus.open(peer_settings(listen=f"tcp/127.0.0.1:{free_port()}", connect=endpoint), "test", "sub") as sub:
        sub.subscribe(PARTICLES, None, lambda raw, k: received.append((ParticleSnapshot.decode(raw).seq, raw)))
        sub.subscribe(STATE, None, lambda raw, k: states.append(raw))
        replay = spawn("replay", str(out), "--rate", "4", *bus_flags(endpoint))
        text, _ = replay.communicate(timeout=60)
        assert replay.returncode == 0, text
        assert wait_until(lambda: len(received) == 30 and len(states) == 15, 5.0), (len(received), len(states), text)
    assert [seq for seq, _ in received] == list(range(30))
    assert [raw for _, raw in received] == sent


@pytest.mark.timeout(120)
def test_a_killed_recorder_leaves_what_it_flushed(publisher, tmp_path):
    endpoint, bus = publisher
    out = tmp_path / "killed.mcap"
    rec = spawn("record", "--out", str(out), "--keys", "pf/particles/**", "--flush-seconds", "0.2",
                *bus_flags(endpoint))
    try:
        wait_alive(bus, "record")
        assert wait_routed(bus, PARTICLES)
        sent = publish(bus, 20)
        assert wait_until(lambda: flushed(out) >= 20, 20.0)  # everything so far is in finished chunks
    finally:
        stop(rec, signal.SIGKILL)
    assert rec.returncode == -signal.SIGKILL

    # no footer or summary section: mcap's make_reader on a seekable file looks for the footer
    # first and fails, so the file is read record by record, up to the torn end
    with open(out, "rb") as f:
        got = []
        with pytest.raises(EndOfFile):
            for _, channel, msg in NonSeekingReader(f).iter_messages(log_time_order=False):
                if channel.message_encoding == "application/msgpack":  # not the Foxglove channels beside them
                    got.append(msg.data)
    assert got == sent
    assert [m.payload for m in read_messages(out)] == sent


def test_rotation_by_size_and_time(tmp_path):
    now = [0.0]
    cfg = RecordConfig(out=str(tmp_path / "r.mcap"), max_bytes=100, flush_s=0)
    rec = McapRecorder(cfg, clock=lambda: now[0])
    for i in range(5):
        rec.write(PARTICLES, bytes(60), ParticleSnapshot.encoding(), i, i)
    rec.close()
    assert rec.files == [rotated_path(cfg.out, i) for i in range(3)]
    assert rec.files[1].name == "r-0001.mcap"
    assert [len(list(read_messages(p))) for p in rec.files] == [2, 2, 1]
    assert rec.totals[PARTICLES].messages == 5 and rec.totals[PARTICLES].bytes == 300

    cfg = RecordConfig(out=str(tmp_path / "t.mcap"), max_seconds=10)
    rec = McapRecorder(cfg, clock=lambda: now[0])
    for t in (0, 5, 11, 12, 25):
        now[0] = t
        rec.write(STATE, b"x", "", t, t)
    rec.close()
    assert [len(list(read_messages(p))) for p in rec.files] == [2, 2, 1]


def test_type_from_encoding_else_from_key():
    assert message_type(PARTICLES, ParticleSnapshot.encoding()) == "ParticleSnapshot"
    assert message_type(PARTICLES, "") == "ParticleSnapshot"
    assert message_type(STATE, "zenoh/bytes") == "RobotState"
    assert message_type("pf/robot/left/estop", "") == ""


def test_configs_refuse_bad_values():
    with pytest.raises(ValueError, match="out"):
        RecordConfig(out="x.bag")
    with pytest.raises(ValueError, match="max_bytes"):
        RecordConfig(max_bytes=-1)
    with pytest.raises(ValueError, match="rate"):
        ReplayConfig(file="x.mcap", rate=0)


@pytest.mark.timeout(60)
def test_step_replay_puts_one_message_per_enter(tmp_path):
    cfg = RecordConfig(out=str(tmp_path / "s.mcap"))
    rec = McapRecorder(cfg)
    for seq in range(5):
        rec.write(PARTICLES, snapshot(seq).encode(), ParticleSnapshot.encoding(), seq, seq)
    rec.close()
    proc = spawn("replay", cfg.out, "--step", "--wait", "0", "--listen", f"tcp/127.0.0.1:{free_port()}",
                 "--no-multicast-scouting", stdin=subprocess.PIPE)
    out, _ = proc.communicate("\n\n\n", timeout=30)  # three Enters, then end of input stops it
    assert proc.returncode == 0, out
    assert "[3/5]" in out and "[5/5]" not in out and "replayed 3 messages" in out, out


def test_publish_time_is_the_zenoh_timestamp():
    class Sample:
        timestamp = None

    assert _stamp_ns(Sample()) is None
    Sample.timestamp = type("T", (), {"get_time": lambda self: datetime.datetime(2026, 1, 1, tzinfo=datetime.UTC)})()
    assert _stamp_ns(Sample()) == int(datetime.datetime(2026, 1, 1, tzinfo=datetime.UTC).timestamp() * 1e9)


def test_replay_of_chosen_keys_as_fast_as_possible(bus_pair, tmp_path):
    server, client = bus_pair
    cfg = RecordConfig(out=str(tmp_path / "k.mcap"))
    rec = McapRecorder(cfg)
    states = [state(i).encode() for i in range(6)]
    for i in range(6):  # ten seconds apart: only --as-fast-as-possible finishes within the test
        rec.write(PARTICLES, snapshot(i).encode(), ParticleSnapshot.encoding(), i * 10**10, i * 10**10)
        rec.write(STATE, states[i], RobotState.encoding(), i * 10**10 + 1, i * 10**10 + 1)
    rec.close()
    got: list[tuple[str, bytes]] = []
    client.subscribe("pf/**", None, lambda raw, k: got.append((k, raw)))
    assert wait_routed(server, STATE)
    t = time.monotonic()
    replay_main(ReplayConfig(file=cfg.out, fast=True, keys=["pf/robot/*/state"]), server)
    assert time.monotonic() - t < 5.0
    assert wait_until(lambda: len(got) == 6, 5.0), got
    assert got == [(STATE, raw) for raw in states]

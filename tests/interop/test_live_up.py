"""The client tools against one real `pf up` (ground-truth particles, no planner), as a user next to it
runs them: with no transport flags they find the bus and log in as viewer by themselves (one line says
so); `pf record`'s Foxglove channels read back with mcap + mcap-protobuf-support equal the particle
snapshots; a client speaking the Foxglove WebSocket protocol receives point clouds from `pf foxglove`;
a `pf rerun --save` file read back with the Rerun SDK holds the points; `pf record export-foxglove` of a
`--no-foxglove` recording equals the snapshots, also as Rerun's own MCAP importer reads it; `pf bus echo`
prints snapshots; `pf collect` joins the system as operator and its dataset goes to LeRobot and back bit
for bit. With no system they fail at once with the reason."""

from __future__ import annotations

import json
import struct
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

from services.common.foxglove_channels import POINT_DTYPE
from services.common.messages import ParticleSnapshot
from tests.conftest import REPO, free_port, pf_command
from tests.launcher.up_helpers import start_up, stop_up

SCENE = "demo"  # pf up's scene
N = 150  # box_pushing's particles


@pytest.fixture(scope="module")
def creds(tmp_path_factory):
    creds = tmp_path_factory.mktemp("up") / "credentials"
    proc, _ = start_up(creds, "--truth-particles")
    try:
        yield creds
    finally:
        stop_up(proc)


def tool(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run(pf_command(*args), cwd=REPO, capture_output=True, text=True, timeout=timeout)


def joined(out: str, tool_name: str) -> bool:
    return any(line.startswith(f"pf {tool_name}: joining the running `pf up` at tcp/127.0.0.1:") and " as viewer " in line
               for line in out.splitlines())


@pytest.mark.timeout(300)
def test_record_finds_the_bus_and_its_foxglove_channels_equal_the_snapshots(creds, tmp_path):
    out = tmp_path / "run.mcap"
    got = tool("record", "--out", str(out), "--duration", "5", "--credentials", str(creds))
    assert got.returncode == 0, got.stdout + got.stderr
    assert joined(got.stdout, "record"), got.stdout
    raw: dict[int, ParticleSnapshot] = {}
    clouds: dict[int, object] = {}
    with open(out, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for _, channel, msg in reader.iter_messages(topics=[f"pf/particles/{SCENE}"]):
            raw[msg.log_time] = ParticleSnapshot.decode(msg.data)
        f.seek(0)
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for schema, _, msg, cloud in reader.iter_decoded_messages(topics=[f"/pf/particles/{SCENE}"]):
            assert schema.name == "foxglove.PointCloud"
            clouds[msg.log_time] = cloud
    assert len(raw) >= 10, len(raw)  # ~10 Hz for 5 s
    assert clouds.keys() == raw.keys()  # one point cloud per snapshot, at its receive time
    for t, snap in raw.items():
        rec = np.frombuffer(clouds[t].data, POINT_DTYPE)
        assert len(rec) == len(snap.points) == N
        np.testing.assert_array_equal(np.stack([rec["x"], rec["y"], rec["z"]], axis=1), snap.points)
        np.testing.assert_array_equal(rec["material"], snap.material)


@pytest.mark.timeout(300)
def test_a_foxglove_websocket_client_receives_point_clouds(creds):
    from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud
    from websockets.sync.client import connect

    port = free_port()
    proc = subprocess.Popen(pf_command("foxglove", "--port", str(port), "--duration", "120", "--credentials", str(creds)),
                            cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        lines = []
        while not any("serving on ws://" in x for x in lines):
            line = proc.stdout.readline()
            assert line, "".join(lines)
            lines.append(line)
        assert joined("".join(lines), "foxglove"), lines
        with connect(f"ws://127.0.0.1:{port}", subprotocols=["foxglove.sdk.v1", "foxglove.websocket.v1"],
                     open_timeout=10) as ws:
            channels: dict[str, dict] = {}
            ops = []
            deadline = time.monotonic() + 30
            topic = f"/pf/particles/{SCENE}"
            while topic not in channels and time.monotonic() < deadline:
                msg = ws.recv(timeout=10)
                if isinstance(msg, str):
                    obj = json.loads(msg)
                    ops.append(obj["op"])
                    if obj["op"] == "advertise":
                        channels.update({c["topic"]: c for c in obj["channels"]})
            assert ops[0] == "serverInfo", ops
            cloud = channels[topic]
            assert cloud["encoding"] == "protobuf" and cloud["schemaName"] == "foxglove.PointCloud"
            ws.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": 7, "channelId": cloud["id"]}]}))
            got = []
            deadline = time.monotonic() + 60  # generous: the machine may be loaded
            while len(got) < 3 and time.monotonic() < deadline:
                try:
                    msg = ws.recv(timeout=5)
                except TimeoutError:
                    continue
                if isinstance(msg, bytes) and msg[0] == 0x01:  # Message Data: sub id u32, log time u64, payload
                    sub_id, log_ns = struct.unpack_from("<IQ", msg, 1)
                    assert sub_id == 7 and log_ns > 0
                    got.append(PointCloud.FromString(msg[13:]))
        assert len(got) == 3, (len(got), proc.poll())
        for pc in got:
            rec = np.frombuffer(pc.data, POINT_DTYPE)
            assert pc.frame_id == "base" and len(rec) == N and np.isfinite(rec["x"]).all()
        proc.terminate()  # as Ctrl-C: it stops and says what it served
        rest, _ = proc.communicate(timeout=30)
        assert "messages on " in rest and f"/pf/particles/{SCENE}" in rest, rest
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=30)


@pytest.mark.timeout(300)
def test_rerun_save_holds_the_points(creds, tmp_path):
    import rerun as rr

    out = tmp_path / "live.rrd"
    got = tool("rerun", "--save", str(out), "--duration", "4", "--credentials", str(creds))
    assert got.returncode == 0, got.stdout + got.stderr
    assert joined(got.stdout, "rerun"), got.stdout
    rows = []
    for chunk in rr.chunk.RrdReader(str(out)).stream():
        if chunk.entity_path == f"/world/{SCENE}/particles":
            batch = chunk.to_record_batch()
            assert "stamp" in batch.schema.names and "seq" in batch.schema.names
            rows += batch.column("Points3D:positions").to_pylist()
    assert len(rows) >= 5, len(rows)
    assert all(len(points) == N for points in rows)
    assert all(-0.05 < p[2] < 0.5 for p in rows[-1])  # at the table, base frame, z up


def test_with_no_system_and_no_flags_the_tools_fail_at_once(tmp_path):
    nowhere = tmp_path / "credentials"  # no `pf up` runs with it
    for args in (("record", "--out", str(tmp_path / "x.mcap")), ("rerun", "--save", str(tmp_path / "x.rrd")),
                 ("foxglove",), ("replay", str(tmp_path / "x.mcap"))):
        t0 = time.monotonic()
        got = tool(*args, "--credentials", str(nowhere), timeout=60)
        assert got.returncode == 1 and "no `pf up` runs" in got.stderr and "pf up" in got.stderr, (args, got)
        assert time.monotonic() - t0 < 30, args  # at once: no 8 s of silent recording


@pytest.mark.timeout(300)
def test_export_foxglove_of_a_raw_recording_equals_the_snapshots(creds, tmp_path):
    raw_file, out = tmp_path / "raw.mcap", tmp_path / "fox.mcap"
    got = tool("record", "--out", str(raw_file), "--duration", "3", "--no-foxglove", "--credentials", str(creds))
    assert got.returncode == 0 and joined(got.stdout, "record"), got.stdout + got.stderr
    with open(raw_file, "rb") as f:
        assert not any(c.topic.startswith("/") for c in make_reader(f).get_summary().channels.values())
    got = tool("record", "export-foxglove", str(raw_file), str(out))
    assert got.returncode == 0, got.stdout + got.stderr
    snaps, clouds = [], []
    with open(out, "rb") as f:
        for _, channel, msg in make_reader(f).iter_messages(topics=[f"pf/particles/{SCENE}"]):
            snaps.append((msg.log_time, ParticleSnapshot.decode(msg.data)))
        f.seek(0)
        for schema, _, msg, cloud in make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages(
                topics=[f"/pf/particles/{SCENE}"]):
            assert schema.name == "foxglove.PointCloud"
            clouds.append((msg.log_time, cloud))
    assert len(snaps) >= 5 and [t for t, _ in snaps] == [t for t, _ in clouds]
    for (_, snap), (_, cloud) in zip(snaps, clouds, strict=True):
        rec = np.frombuffer(cloud.data, POINT_DTYPE)
        assert len(rec) == len(snap.points) == N
        np.testing.assert_array_equal(np.stack([rec["x"], rec["y"], rec["z"]], axis=1), snap.points)

    # Rerun's own MCAP importer (its foxglove decoder) reads the point clouds as Points3D
    import rerun as rr

    rrd = tmp_path / "fox.rrd"
    rerun_cli = Path(sys.executable).with_name("rerun")
    got = subprocess.run([str(rerun_cli), "mcap", "convert", str(out), "-o", str(rrd)], capture_output=True,
                         text=True, timeout=120)
    assert got.returncode == 0, got.stderr[-2000:]
    imported = {}
    for chunk in rr.chunk.RrdReader(str(rrd)).stream():
        batch = chunk.to_record_batch()
        if chunk.entity_path == f"/pf/particles/{SCENE}" and "Points3D:positions" in batch.schema.names:
            times = batch.column("message_log_time").cast("int64").to_pylist()
            imported.update(zip(times, batch.column("Points3D:positions").to_pylist(), strict=True))
    assert sorted(imported) == [t for t, _ in snaps]
    for t, snap in snaps:
        np.testing.assert_array_equal(np.asarray(imported[t], np.float32), snap.points)


@pytest.mark.timeout(120)
def test_bus_echo_finds_the_bus_and_prints_snapshots(creds):
    got = tool("bus", "echo", "pf/particles/**", "--count", "3", "--credentials", str(creds))
    assert got.returncode == 0, got.stdout + got.stderr
    assert joined(got.stdout, "bus echo"), got.stdout
    lines = [x for x in got.stdout.splitlines() if "  ParticleSnapshot  " in x]
    assert len(lines) == 3, got.stdout
    assert all(x.startswith(f"pf/particles/{SCENE}") and f"points=<f4[{N}, 3]" in x for x in lines), lines


@pytest.mark.timeout(400)
def test_collect_on_the_running_up_and_its_lerobot_export_round_trips(creds, tmp_path):
    """pf collect joins the running `pf up` (as operator: it drives the arm); the collected dataset, with
    what perception saw, goes to LeRobot and back bit for bit."""
    from services.sim import dataset as ds

    data, lerobot, back = tmp_path / "data", tmp_path / "lerobot", tmp_path / "back"
    got = tool("collect", "--task", "box_pushing", "--episodes", "1", "--frames", "4", "--out", str(data),
               "--credentials", str(creds), "--no-progress", timeout=300)
    assert got.returncode == 0, got.stdout[-3000:] + got.stderr[-3000:]
    assert any(x.startswith("pf collect: joining the running `pf up` at tcp/127.0.0.1:") and " as operator " in x
               for x in got.stdout.splitlines()), got.stdout
    assert "1 of 1 episodes" in got.stdout
    got = tool("data", "export", "--format", "lerobot", str(data), str(lerobot))
    assert got.returncode == 0 and "observation.perceived.particles" in got.stdout, got.stdout + got.stderr
    got = tool("data", "import", "--format", "lerobot", str(lerobot), str(back))
    assert got.returncode == 0, got.stdout + got.stderr
    (a,), (b,) = ([ds.read_episode(p, render=False) for p in ds.episode_paths(d)] for d in (data, back))
    assert a.perceived is not None and b.perceived is not None
    for x, y in ((a.points, b.points), (a.actions, b.actions), (a.ee_pose, b.ee_pose),
                 (a.perceived.points, b.perceived.points), (a.perceived.valid, b.perceived.valid),
                 (a.perceived.material, b.perceived.material)):
        assert x.dtype == y.dtype and x.shape == y.shape and x.tobytes() == y.tobytes()


def test_without_ros_topic_nothing_goes_to_ros_2(creds):
    """No process of this `pf up` (run without --ros-topic) publishes ROS 2 point clouds, and its router's
    access control names no key outside pf/ (tests/interop/test_ros_up.py: the system with it)."""
    import psutil

    procs = [p for p in psutil.process_iter(["cmdline"]) if str(creds) in (p.info["cmdline"] or [])]
    argvs = [p.info["cmdline"] for p in procs]
    assert len(argvs) >= 3, argvs  # the router, the simulator, the bridge
    assert not [a for a in argvs if "--ros-topic" in a], argvs
    (router,) = [a for a in argvs if "router" in a and "--acl" in a]
    acl = json.loads(Path(router[router.index("--acl") + 1]).read_text())
    named = {k for rule in acl["rules"] for k in rule["key_exprs"]}
    assert named and all(k.startswith("pf/") for k in named), named

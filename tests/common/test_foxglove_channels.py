"""The Foxglove protobuf channels of `pf record` and `pf record export-foxglove`, read back with the `mcap`
reader and `mcap-protobuf-support`'s decoder (the libraries Foxglove's own tooling uses)."""

from __future__ import annotations

import subprocess

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

from services.common import keys, samples
from services.common import messages as m
from services.common.foxglove_channels import MATERIAL_RGBA, POINT_DTYPE
from services.common.recording import McapRecorder, RecordConfig, info, read_messages
from tests.conftest import REPO, pf_command

SCENE = "demo"


def _stream(n: int = 5) -> list[tuple[str, m.Message]]:
    out: list[tuple[str, m.Message]] = []
    for seq in range(n):
        snap = samples.snapshot(n=40, m_ee=4, seed=seq, scene=SCENE)
        snap.stamp = 1000.0 + seq * 0.1
        out.append((keys.particles(SCENE), snap))
        out.append((keys.robot_state("left"), m.RobotState(
            arm="left", joints=np.zeros(6, np.float32), ee_pose=np.array([0.3, 0.1 * seq, 0.2, 1, 0, 0, 0], np.float32),
            stamp=snap.stamp)))
    plan = m.Plan(seq=1, scene=SCENE, model="pf", state="planning", actions=np.full((5, 3), 0.01, np.float32),
                  cost=0.5, predicted=out[0][1].points[:10].copy())
    out.append((keys.planner_plan(SCENE), plan))
    out.append((keys.planner_goal(SCENE), m.Goal(scene=SCENE, points=out[0][1].points[:7].copy())))
    return out


def _record(path, foxglove: bool) -> list[tuple[str, m.Message]]:
    stream = _stream()
    rec = McapRecorder(RecordConfig(out=str(path), foxglove=foxglove))
    for i, (key, msg) in enumerate(stream):
        rec.write(key, msg.encode(), str(type(msg).encoding()), 10**9 + i, 10**9 + i)
    rec.close()
    return stream


def _decoded(path) -> dict[str, list]:
    """topic -> decoded protobuf messages of every protobuf channel."""
    out: dict[str, list] = {}
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        topics = [c.topic for c in reader.get_summary().channels.values() if c.message_encoding == "protobuf"]
        if not topics:
            return out
        for schema, channel, _, proto in reader.iter_decoded_messages(topics=topics):
            assert schema.encoding == "protobuf" and schema.name.startswith("foxglove.")
            out.setdefault(channel.topic, []).append((schema.name, proto))
    return out


def _check(path, stream) -> None:
    decoded = _decoded(path)
    snaps = [msg for _, msg in stream if isinstance(msg, m.ParticleSnapshot)]
    clouds = decoded[f"/pf/particles/{SCENE}"]
    assert len(clouds) == len(snaps)
    for (schema, cloud), snap in zip(clouds, snaps, strict=True):
        assert schema == "foxglove.PointCloud" and cloud.frame_id == "base"
        assert cloud.point_stride == POINT_DTYPE.itemsize
        rec = np.frombuffer(cloud.data, POINT_DTYPE)
        assert len(rec) == len(snap.points)  # as many points as the snapshot
        xyz = np.stack([rec["x"], rec["y"], rec["z"]], axis=1)
        np.testing.assert_array_equal(xyz, snap.points)  # float32 both sides: equal
        np.testing.assert_array_equal(rec["material"], snap.material)
        np.testing.assert_array_equal(rec["object_id"], snap.object_id)
        assert tuple(np.array([rec["red"][0], rec["green"][0], rec["blue"][0], rec["alpha"][0]])) == \
            MATERIAL_RGBA[int(snap.material[0])]
        assert {f.name for f in cloud.fields} >= {"x", "y", "z", "material", "object_id", "red", "green", "blue"}
        assert abs(cloud.timestamp.seconds + cloud.timestamp.nanos * 1e-9 - snap.stamp) < 1e-6
    tools = decoded[f"/pf/tool/{SCENE}"]
    assert [len(u.entities[0].spheres) for _, u in tools] == [len(s.ee_points) for s in snaps]
    tfs = decoded["/tf"]
    assert [t.child_frame_id for _, t in tfs] == ["ee_left"] * len(snaps)
    assert tfs[-1][1].parent_frame_id == "base" and abs(tfs[-1][1].translation.y - 0.4) < 1e-6
    ((schema, plan),) = decoded[f"/pf/plan/{SCENE}"]
    assert schema == "foxglove.SceneUpdate"
    path_line = plan.entities[0].lines[0]
    assert len(path_line.points) == 6  # the tool's centre and five steps
    start = snaps[-1].ee_points.mean(axis=0)
    assert abs(path_line.points[-1].x - (start[0] + 0.05)) < 1e-5
    assert len(plan.entities[1].spheres) == 10  # the predicted cloud
    ((_, goal),) = decoded[f"/pf/goal/{SCENE}"]
    assert len(np.frombuffer(goal.data, POINT_DTYPE)) == 7


def test_recorder_writes_foxglove_channels_beside_the_raw_ones(tmp_path):
    path = tmp_path / "run.mcap"
    stream = _record(path, foxglove=True)
    _check(path, stream)
    raw = list(read_messages(path))  # what pf replay puts back: the raw channels only, untouched
    assert [r.payload for r in raw] == [msg.encode() for _, msg in stream]
    text = info(path)
    assert "Foxglove channels" in text and "foxglove.PointCloud" in text


def test_export_foxglove_converts_an_old_recording(tmp_path):
    old, new = tmp_path / "old.mcap", tmp_path / "new.mcap"
    stream = _record(old, foxglove=False)
    assert _decoded(old) == {}
    got = subprocess.run(pf_command("record", "export-foxglove", str(old), str(new)), cwd=REPO,
                         capture_output=True, text=True, timeout=120)
    assert got.returncode == 0, got.stderr
    assert f"/pf/particles/{SCENE}" in got.stdout
    _check(new, stream)
    assert [r.payload for r in read_messages(new)] == [r.payload for r in read_messages(old)]
    same = subprocess.run(pf_command("record", "export-foxglove", str(old), str(old)), cwd=REPO,
                          capture_output=True, text=True, timeout=120)
    assert same.returncode == 1 and "another file" in same.stderr


def test_a_payload_that_does_not_decode_keeps_its_raw_message(tmp_path):
    path = tmp_path / "bad.mcap"
    rec = McapRecorder(RecordConfig(out=str(path)))
    rec.write(keys.particles(SCENE), b"\x01\x02", "application/msgpack;pf.ParticleSnapshot.v1", 1, 1)
    rec.close()
    assert [r.payload for r in read_messages(path)] == [b"\x01\x02"]
    assert _decoded(path) == {} and rec._undecodable[keys.particles(SCENE)] == 1


@pytest.mark.parametrize("code", sorted(MATERIAL_RGBA))
def test_every_material_has_a_colour(code):
    assert len(MATERIAL_RGBA[code]) == 4

"""The particle snapshots as ROS 2 sensor_msgs/msg/PointCloud2 CDR (`--ros-topic`), decoded with `rosbags`
(an independent CDR implementation): from the encoder, and live from a real simulator on loopback Zenoh."""

from __future__ import annotations

import threading

import numpy as np
import pytest
from rosbags.typesys import Stores, get_typestore

from services.common import keys, samples
from services.common.foxglove_channels import MATERIAL_RGBA
from services.common.messages import ParticleSnapshot
from services.common.keys import InvalidKey, ros_key
from services.common.ros2 import POINT_DTYPE, ROS_TYPE, pointcloud2_cdr
from services.sim.service import SimService
from services.sim.settings import SimSettings
from tests.conftest import wait_until

TYPESTORE = get_typestore(Stores.ROS2_HUMBLE)


def decode(raw: bytes):
    """(the PointCloud2 message, its points (N, 3), its records) decoded by rosbags."""
    msg = TYPESTORE.deserialize_cdr(raw, ROS_TYPE)
    rec = np.frombuffer(msg.data.tobytes(), POINT_DTYPE)
    return msg, np.stack([rec["x"], rec["y"], rec["z"]], axis=1), rec


@pytest.mark.parametrize("n", [0, 1, 7, 300])
def test_rosbags_decodes_the_same_points(n):
    snap = samples.snapshot(n=n, m_ee=3) if n else ParticleSnapshot(
        seq=0, scene="demo", points=np.zeros((0, 3), np.float32), material=np.zeros(0, np.uint8),
        object_id=np.zeros(0, np.uint16), objects=[], ee_points=np.zeros((0, 3), np.float32), source="sim-truth")
    snap.stamp = 1234.5678
    msg, points, rec = decode(pointcloud2_cdr(snap))
    assert msg.header.frame_id == "base" and msg.header.stamp.sec == 1234
    assert abs(msg.header.stamp.nanosec - 567_800_000) < 1000
    assert (msg.height, msg.width, msg.point_step, msg.row_step) == (1, n, 20, 20 * n)
    assert [(f.name, f.offset, f.datatype, f.count) for f in msg.fields][:3] == [
        ("x", 0, 7, 1), ("y", 4, 7, 1), ("z", 8, 7, 1)]
    assert not msg.is_bigendian and msg.is_dense
    np.testing.assert_array_equal(points, snap.points)
    np.testing.assert_array_equal(rec["material"], snap.material)
    np.testing.assert_array_equal(rec["object_id"], snap.object_id)
    if n:
        r, g, b, _ = MATERIAL_RGBA[int(snap.material[0])]
        assert int(rec["rgb"][0]) == (r << 16) | (g << 8) | b


def test_ros_topic_maps_as_the_bridge_does():
    # the bridge routes /a/b on a/b, with its namespace (-n /ros) in front
    assert ros_key("/pf/particles") == "ros/pf/particles"
    assert ros_key("/pf/particles", "/ros") == "ros/pf/particles"
    assert ros_key("/cloud", "") == "cloud"
    assert ros_key("/cloud", "bot1") == "bot1/cloud"
    for bad in ("pf/particles", "/pf//x", "/pf/*", "/1abc", "", "/a/"):
        with pytest.raises(InvalidKey, match="absolute"):
            ros_key(bad)
    for bad in ("ro s", "*", "a//b"):
        with pytest.raises(InvalidKey, match="namespace"):
            ros_key("/cloud", bad)


@pytest.mark.parametrize("topic, namespace", [("/pf/particles", ""), ("/pf", ""), ("/particles", "pf"),
                                              ("/x", "pf/ros")])
def test_a_ros_key_never_lands_among_the_pf_messages(topic, namespace):
    # pf/particles would reach every tool subscribed to pf/particles/**, which decodes snapshots there
    with pytest.raises(InvalidKey, match="inside pf/"):
        ros_key(topic, namespace)


def test_a_service_with_a_ros_topic_that_cannot_work_does_not_start():
    with pytest.raises(ValueError, match="inside pf/"):
        SimSettings(ros_topic="/pf/particles", ros_namespace="")
    assert SimSettings(ros_topic="/pf/particles").ros_namespace == "ros"


@pytest.mark.timeout(60)
def test_the_simulator_publishes_pointcloud2_beside_its_snapshots(bus_pair):
    server, client = bus_pair
    svc = SimService(SimSettings(task="box_pushing", scene="ros", ros_topic="/pf/particles"), server)
    snaps: dict[float, ParticleSnapshot] = {}
    clouds: list[bytes] = []
    client.subscribe(keys.particles("ros"), ParticleSnapshot, lambda m, k: snaps.__setitem__(m.stamp, m))
    client.session.declare_subscriber("ros/pf/particles", lambda s: clouds.append(s.payload.to_bytes()))
    stop = threading.Event()
    loop = threading.Thread(target=svc.run, args=(stop,), daemon=True)
    loop.start()
    try:
        assert wait_until(lambda: len(clouds) >= 5 and len(snaps) >= 5, 20.0), (len(clouds), len(snaps))
    finally:
        stop.set()
        loop.join(5)
    matched = 0
    for raw in clouds:
        msg, points, _ = decode(raw)
        stamp = msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9
        snap = min(snaps.values(), key=lambda s: abs(s.stamp - stamp))
        if abs(snap.stamp - stamp) < 1e-6:
            np.testing.assert_array_equal(points, snap.points)
            matched += 1
    assert matched >= 3, (matched, len(clouds))
    assert svc.pub_ros.sent >= len(clouds)


def test_the_simulator_publishes_no_pointcloud2_by_default(bus_pair):
    server, _ = bus_pair
    assert SimService(SimSettings(task="box_pushing", scene="noros"), server).pub_ros is None

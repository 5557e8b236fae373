"""`pf up --ros-topic /pf/particles` (perception on, logins and access control on): the particle snapshots
also go out as ROS 2 sensor_msgs/msg/PointCloud2 in CDR on `ros/pf/particles`, the key
zenoh-bridge-ros2dds (run with `-n /ros`) maps to the topic `/pf/particles`. A viewer login (the bridge's)
receives them and `rosbags` decodes them to the same points as the snapshots; no identity but perception's
gets a put through there. Without `--ros-topic` nothing publishes there and the access control names no
such key (tests/interop/test_live_up.py checks that on its own `pf up`)."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
from rosbags.typesys import Stores, get_typestore

from services.common import keys, security
from services.common.bus import Bus
from services.common.endpoint import running_endpoint
from services.common.messages import ParticleSnapshot
from services.common.ros2 import POINT_DTYPE, ROS_TYPE, ZENOH_ENCODING
from services.common.settings import ServiceSettings
from services.launcher.system import SystemOptions, service_commands
from tests.conftest import wait_until
from tests.launcher.up_helpers import start_up, stop_up

TOPIC = "/pf/particles"
KEY = "ros/pf/particles"  # zenoh-bridge-ros2dds -n /ros: ros/<topic> is the ROS topic /<topic>
SCENE = "demo"
TYPESTORE = get_typestore(Stores.ROS2_HUMBLE)


@pytest.fixture(scope="module")
def system(tmp_path_factory):
    creds = tmp_path_factory.mktemp("up") / "credentials"
    proc, lines = start_up(creds, "--ros-topic", TOPIC)  # perception on: it publishes the snapshots
    try:
        yield creds, "".join(lines)
    finally:
        stop_up(proc)


def login(creds, identity: str) -> ServiceSettings:
    return ServiceSettings(mode="client", connect=[running_endpoint(creds)], router_timeout=5.0,
                           credentials=str(creds), identity=identity)


class Clouds:
    """Every sample on ``KEY`` a session receives: (payload, encoding)."""

    def __init__(self, bus: Bus) -> None:
        self.got: list[tuple[bytes, str]] = []
        self._lock = threading.Lock()
        bus.session.declare_subscriber(KEY, self._on_sample)

    def _on_sample(self, sample) -> None:
        with self._lock:
            self.got.append((sample.payload.to_bytes(), str(sample.encoding)))

    def payloads(self) -> list[bytes]:
        with self._lock:
            return [p for p, _ in self.got]


def test_pf_up_says_where_the_point_clouds_go(system):
    _, out = system
    assert f"ROS 2: the particles as sensor_msgs/msg/PointCloud2 on {KEY}" in out, out


@pytest.mark.timeout(120)
def test_a_viewer_receives_pointcloud2_that_rosbags_decodes_to_the_snapshots(system):
    creds, _ = system
    snaps: dict[float, ParticleSnapshot] = {}
    with Bus.open(login(creds, "viewer"), "tool") as viewer:
        viewer.subscribe(keys.particles(SCENE), ParticleSnapshot, lambda m, k: snaps.__setitem__(m.stamp, m))
        clouds = Clouds(viewer)
        assert wait_until(lambda: len(clouds.got) >= 8 and len(snaps) >= 8, 60.0), (len(clouds.got), len(snaps))
        got = list(clouds.got)
    matched = 0
    for raw, encoding in got:
        assert encoding == ZENOH_ENCODING
        msg = TYPESTORE.deserialize_cdr(raw, ROS_TYPE)
        assert msg.header.frame_id == "base" and msg.height == 1 and not msg.is_bigendian
        stamp = msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9
        snap = min(snaps.values(), key=lambda s: abs(s.stamp - stamp))
        if abs(snap.stamp - stamp) > 1e-6:
            continue  # its snapshot came before the subscription did
        rec = np.frombuffer(msg.data.tobytes(), POINT_DTYPE)
        assert msg.width == len(rec) == len(snap.points) > 0
        np.testing.assert_array_equal(np.stack([rec["x"], rec["y"], rec["z"]], axis=1), snap.points)
        np.testing.assert_array_equal(rec["material"], snap.material)
        np.testing.assert_array_equal(rec["object_id"], snap.object_id)
        matched += 1
    assert snaps and next(iter(snaps.values())).source == "perception"
    assert matched >= 5, (matched, len(got))


@pytest.mark.timeout(120)
def test_only_perception_may_put_on_the_ros_key(system):
    creds, _ = system
    with Bus.open(login(creds, "viewer"), "tool") as viewer:
        clouds = Clouds(viewer)
        assert wait_until(lambda: len(clouds.got) >= 2, 30.0)

        def forge(identity: str) -> bytes:
            """Put a marked payload on KEY as ``identity`` for 1 s; the mark."""
            mark = f"forged by {identity}".encode()
            with Bus.open(login(creds, identity), "tool") as other:
                pub = other.session.declare_publisher(KEY)
                deadline = time.monotonic() + 1.0
                while time.monotonic() < deadline:
                    pub.put(mark)
                    time.sleep(0.05)
                time.sleep(0.5)  # what got through has arrived
            return mark

        # the harness sees a put that the access control lets through: perception's own login
        assert forge("perception") in clouds.payloads()
        for identity in ("viewer", "operator", "sim", "planner", "worldmodel", "bridge-left"):
            before = len(clouds.got)
            mark = forge(identity)
            assert mark not in clouds.payloads(), identity
            assert len(clouds.got) > before, identity  # the real clouds kept coming meanwhile


def test_the_cloud_goes_from_the_snapshot_publisher_and_only_it_may_put_there():
    with_perception = SystemOptions(ros_topic=TOPIC)
    cmds = service_commands(with_perception)
    assert cmds["perception"][-4:] == ["--ros-topic", TOPIC, "--ros-namespace", "ros"]
    assert not any("--ros-topic" in args for name, args in cmds.items() if name != "perception")
    truth = service_commands(SystemOptions(ros_topic=TOPIC, truth_particles=True))
    assert "--ros-topic" in truth["sim"]
    for sim_publishes, publisher in ((False, "perception"), (True, "sim")):
        caps = security.capabilities(sim_publishes, ros_key=KEY)
        assert [i for i, verbs in caps.items() if KEY in verbs.get("pub", ())] == [publisher]
        assert sorted(i for i, verbs in caps.items() if KEY in verbs.get("sub", ())) == ["operator", "viewer"]
    assert with_perception.ros_key == KEY


def test_without_ros_topic_no_service_publishes_there_and_no_rule_names_it():
    opts = SystemOptions()
    assert opts.ros_key == ""
    assert not any("--ros-topic" in args for args in service_commands(opts).values())
    acl = security.access_control(False, opts.ros_key)
    assert not [r for r in acl["rules"] if any(not k.startswith(f"{keys.ROOT}/") for k in r["key_exprs"])]


@pytest.mark.timeout(120)
def test_bus_echo_as_viewer_shows_the_clouds_arrive(system):
    import subprocess

    from tests.conftest import REPO, pf_command

    creds, _ = system
    got = subprocess.run(pf_command("bus", "echo", KEY, "--count", "2", "--duration", "60", "--credentials", str(creds)),
                         cwd=REPO, capture_output=True, text=True, timeout=100)
    assert got.returncode == 0, got.stdout + got.stderr
    lines = [x for x in got.stdout.splitlines() if x.startswith(KEY)]
    assert len(lines) == 2 and "not a pf message type" in lines[0], got.stdout + got.stderr
    assert "pf bus echo: 2 samples" in got.stderr, got.stderr

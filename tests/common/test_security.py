"""Logins and access control over real Zenoh sessions: a router with `pf credentials`' folder and
clients logged in as each identity (issue: only the bridge moves an arm, only authorised peers
reach the bus)."""

from __future__ import annotations

import contextlib
import stat
import threading

import numpy as np
import pytest

from services.common import keys, security
from services.common.bus import Bus, NoReply
from services.common.messages import CommandAck, ObjectInfo, ParticleSnapshot, RobotCommand
from services.common.settings import ServiceSettings
from tests.conftest import free_port, pf_command, wait_until

SCENE, ARM = "demo", "left"


@pytest.fixture(scope="module")
def creds(tmp_path_factory):
    folder = tmp_path_factory.mktemp("creds")
    made = security.write_credentials(folder)
    assert made == list(security.IDENTITIES)
    return folder


def client(endpoint: str, creds, identity: str | None, **extra) -> ServiceSettings:
    return ServiceSettings(mode="client", connect=[endpoint], credentials=str(creds) if identity else "",
                           identity=identity or "", router_timeout=3.0, **extra)


@contextlib.contextmanager
def router(creds, **extra):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    settings = ServiceSettings(mode="router", listen=[endpoint], credentials=str(creds), **extra)
    with Bus.open(settings, "router") as bus:
        yield endpoint, bus


SENDERS = ("perception", "sim", "viewer", "operator", "worldmodel", "truth")


def snapshot(sender: str) -> ParticleSnapshot:
    """A snapshot whose seq says who sent it."""
    return ParticleSnapshot(seq=SENDERS.index(sender), scene=SCENE, points=np.zeros((2, 3), np.float32),
                            material=np.ones(2, np.uint8), object_id=np.ones(2, np.uint16),
                            objects=[ObjectInfo(id=1, name="box", material=1)],
                            ee_points=np.zeros((1, 3), np.float32), source="perception")


def test_credentials_folder_is_private_and_kept(tmp_path):
    folder = tmp_path / "c"
    assert security.write_credentials(folder) == list(security.IDENTITIES)
    first = (folder / "planner.secret").read_text()
    assert security.write_credentials(folder) == []  # passwords kept
    assert (folder / "planner.secret").read_text() == first
    assert security.write_credentials(folder, rotate=True) == list(security.IDENTITIES)
    assert (folder / "planner.secret").read_text() != first
    for path in [folder, *folder.rglob("*")]:
        mode = stat.S_IMODE(path.stat().st_mode)
        assert mode & 0o077 == 0, f"{path} is readable by others: {oct(mode)}"
    lines = (folder / "router" / "passwords.txt").read_text().split()
    assert sorted(line.split(":")[0] for line in lines) == sorted(security.IDENTITIES)


def test_no_login_or_a_wrong_password_cannot_connect(creds, tmp_path):
    with router(creds) as (endpoint, _):
        with pytest.raises(ConnectionError, match="cannot open"):
            with Bus.open(client(endpoint, creds, None), "tool"):
                pass
        forged = tmp_path / "forged"
        security.write_credentials(forged)  # the same names, other passwords
        with pytest.raises(ConnectionError, match="dictionary"):
            with Bus.open(client(endpoint, forged, "operator"), "tool"):
                pass
        with Bus.open(client(endpoint, creds, "viewer"), "tool") as ok:
            assert ok.session is not None


def test_credentials_need_client_mode(creds, endpoint):
    with pytest.raises(ValueError, match="client"):
        with Bus.open(ServiceSettings(connect=[endpoint], credentials=str(creds)), "planner"):
            pass


class CommandServer:
    """A stand-in bridge: serves pf/robot/left/command and counts what reaches it."""

    def __init__(self, bus: Bus):
        self.commands: list[RobotCommand] = []
        self.estops = 0
        bus.queryable(keys.robot_command(ARM), RobotCommand, self.on_command)
        bus.subscribe(keys.robot_estop(ARM), None, self.on_estop)

    def on_command(self, cmd: RobotCommand, key: str) -> CommandAck:
        self.commands.append(cmd)
        return CommandAck(accepted=True, applied=cmd)

    def on_estop(self, _payload: bytes, key: str) -> None:
        self.estops += 1


def answer(bus: Bus, key: str, request, timeout: float) -> CommandAck | None:
    """The CommandAck a query on ``key`` got, or None when nothing answered."""
    try:
        return bus.query(key, request, CommandAck, timeout=timeout)
    except NoReply:
        return None


def ask(bus: Bus, timeout: float = 1.0) -> bool:
    """True when a command query got an answer."""
    cmd = RobotCommand(kind="ee_delta", value=np.array([0.001, 0.0, 0.0]))
    return answer(bus, keys.robot_command(ARM), cmd, timeout) is not None


def test_only_the_planner_and_an_operator_reach_the_bridge(creds):
    with router(creds) as (endpoint, _), Bus.open(client(endpoint, creds, "bridge-left"), "robot_bridge") as bridge:
        server = CommandServer(bridge)
        with Bus.open(client(endpoint, creds, "planner"), "planner") as planner:
            assert wait_until(lambda: ask(planner, 0.5), 10.0)
        n = len(server.commands)
        for identity in ("viewer", "sim", "perception", "worldmodel"):
            with Bus.open(client(endpoint, creds, identity), "tool") as other:
                assert not ask(other), identity
                other.put_raw(keys.robot_estop(ARM))  # anyone may press the button
        assert len(server.commands) == n
        assert wait_until(lambda: server.estops == 4, 5.0), server.estops
        with Bus.open(client(endpoint, creds, "operator"), "tool") as operator:
            assert wait_until(lambda: ask(operator, 0.5), 10.0)


def test_a_bridge_serves_only_its_own_arm(creds):
    with router(creds) as (endpoint, _), Bus.open(client(endpoint, creds, "bridge-right"), "robot_bridge") as right:
        server = CommandServer(right)  # the right arm's login declares the left arm's queryable
        with Bus.open(client(endpoint, creds, "planner"), "planner") as planner:
            assert not ask(planner, 1.5)
        assert server.commands == []


def test_only_the_bridge_drives_the_simulated_arm(creds):
    key = keys.sim_robot(SCENE, ARM)
    asked = []
    with router(creds) as (endpoint, _), Bus.open(client(endpoint, creds, "sim"), "sim") as sim:
        sim.queryable(key, RobotCommand, lambda cmd, k: asked.append(cmd) or CommandAck(accepted=True))
        cmd = RobotCommand(kind="ee_target", value=np.array([0.95, 0.0, 0.1]))  # past the bridge's fence
        for identity in ("operator", "planner", "viewer", "perception", "bridge-right"):
            with Bus.open(client(endpoint, creds, identity), "tool") as other:
                with pytest.raises(NoReply):
                    other.query(key, cmd, CommandAck, timeout=1.0)
        assert asked == []
        with Bus.open(client(endpoint, creds, "bridge-left"), "robot_bridge") as bridge:
            assert wait_until(lambda: answer(bridge, key, cmd, 0.5) is not None, 10.0)
        assert len(asked) >= 1


@pytest.mark.parametrize("sim_publishes", [False, True])
def test_who_may_publish_particles(creds, tmp_path, sim_publishes):
    acl = security.write_acl(tmp_path / "acl.json5", sim_publishes_particles=sim_publishes)
    got: dict[str, list[str]] = {}
    lock = threading.Lock()

    def on(msg: ParticleSnapshot, key: str) -> None:
        with lock:
            got.setdefault(SENDERS[msg.seq], []).append(key)

    with router(creds, acl=str(acl)) as (endpoint, _), \
            Bus.open(client(endpoint, creds, "planner"), "planner") as planner:
        planner.subscribe(keys.PARTICLES_ALL, ParticleSnapshot, on)
        senders = {}
        with contextlib.ExitStack() as stack:
            for identity in SENDERS[:-1]:
                senders[identity] = stack.enter_context(Bus.open(client(endpoint, creds, identity), "tool"))

            def send_all() -> None:
                for identity, bus in senders.items():
                    bus.put(keys.particles(SCENE), snapshot(identity))
                senders["sim"].put(keys.particles_truth(SCENE), snapshot("truth"))

            assert wait_until(lambda: send_all() or ("perception" in got and "truth" in got), 10.0), got
            for _ in range(5):
                send_all()
            assert wait_until(lambda: len(got.get("perception", [])) >= 5, 5.0)
    allowed = {"perception", "truth"} | ({"sim"} if sim_publishes else set())
    assert set(got) == allowed, got
    assert set(got["truth"]) == {keys.particles_truth(SCENE)}


def test_e_stop_release_is_for_an_operator(creds):
    key = keys.robot_release(ARM)
    released = []
    with router(creds) as (endpoint, _), Bus.open(client(endpoint, creds, "bridge-left"), "robot_bridge") as bridge:
        bridge.queryable(key, None, lambda _req, k: released.append(k) or CommandAck(accepted=True))
        for identity in ("planner", "viewer", "sim"):
            with Bus.open(client(endpoint, creds, identity), "tool") as other:
                with pytest.raises(NoReply):
                    other.query(key, None, CommandAck, timeout=1.0)
        assert released == []
        with Bus.open(client(endpoint, creds, "operator"), "tool") as operator:
            assert wait_until(lambda: (ack := answer(operator, key, None, 0.5)) is not None and ack.accepted, 10.0)


def test_pf_credentials_command_writes_a_folder(tmp_path):
    import subprocess

    out = subprocess.run(pf_command("credentials", "--out", str(tmp_path / "c")), capture_output=True, text=True,
                         timeout=60)
    assert out.returncode == 0, out.stderr
    assert "viewer" in out.stdout
    assert security.read_secret(tmp_path / "c", "viewer")[0] == "viewer"
    zenohd = (tmp_path / "c" / "router" / "zenohd.json5").read_text()
    assert '"default_permission": "deny"' in zenohd and "dictionary_file" in zenohd


def test_a_recorder_asks_for_what_its_identity_may_read():
    """The router refuses a subscription broader than a rule whole (`pf/**` against `pf/camera/*/stereo`):
    `pf record` narrows its keys to the identity's rules, and says which it may not read at all."""
    from services.common.security import readable

    allowed, refused = readable("viewer", ["pf/**"])
    assert {"pf/camera/*/stereo", "pf/planner/*/plan", "pf/particles/**", "pf/robot/*/state"} <= set(allowed)
    assert not refused and "pf/**" not in allowed
    allowed, refused = readable("viewer", ["pf/particles/demo", "pf/robot/*/command"])
    assert allowed == ["pf/particles/demo"] and refused == ["pf/robot/*/command"]


@pytest.mark.parametrize("impostor", ["viewer", "operator", "sim"])
def test_only_a_service_declares_its_own_liveliness_token(creds, impostor):
    """Issue 40: a `viewer` declared pf/alive/perception/* and `pf bus alive perception` exited 0 with no
    perception running. The router now drops a token declared under another identity's service."""
    import subprocess

    from tests.conftest import REPO

    with router(creds) as (endpoint, _), \
            Bus.open(client(endpoint, creds, "operator"), "watcher") as watcher, \
            Bus.open(client(endpoint, creds, impostor), "tool") as fake:
        tokens = [fake.session.liveliness().declare_token(keys.alive(service, "impostor"))  # kept: a dropped one goes
                  for service in ("perception", "worldmodel", "planner", "robot_bridge")]
        with Bus.open(client(endpoint, creds, "perception"), "perception", "real"):
            assert wait_until(lambda: keys.alive("perception", "real") in watcher.alive(), 10.0)
            found = watcher.alive()
            assert not [k for k in found if k.endswith("/impostor")], found
            assert len(tokens) == 4
        check = subprocess.run(pf_command("bus", "alive", "perception", "--mode", "client", "--connect", endpoint,
                                          "--credentials", str(creds), "--identity", "viewer", "--wait", "2"),
                               cwd=REPO, capture_output=True, text=True, timeout=60)
        assert check.returncode == 1, check.stdout  # the real one has left; the impostor's never counted


def test_a_bridge_declares_only_its_own_arms_liveliness_token(creds):
    """Within the robot_bridge service the instances were not separated: the left arm's bridge could declare
    ``pf/alive/robot_bridge/right`` and pass for the right arm's. A bridge's instance is its arm, and the
    router now lets each bridge identity declare only that one."""
    with router(creds) as (endpoint, _), \
            Bus.open(client(endpoint, creds, "operator"), "watcher") as watcher, \
            Bus.open(client(endpoint, creds, "bridge-left"), "tool") as left:
        liveliness = left.session.liveliness()
        tokens = [liveliness.declare_token(keys.alive("robot_bridge", name)) for name in ("right", "left-2", "left")]
        assert wait_until(lambda: keys.alive("robot_bridge", "left") in watcher.alive(), 10.0)  # its own
        found = [k for k in watcher.alive() if "/robot_bridge/" in k]
        assert found == [keys.alive("robot_bridge", "left")], found
        for token in tokens:
            token.undeclare()

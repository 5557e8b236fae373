"""TLS for the bus (issue 40, point 5): the router listens on tls/ with mutual TLS beside its tcp/ logins;
a client with a certificate of the bus's CA connects (and still logs in), one without a certificate, with
another CA's, or speaking plain TCP to the TLS port is refused. Real routers and sessions on loopback."""

from __future__ import annotations

import contextlib
import json
import stat
import threading

import pytest
import zenoh

from services.common import keys, security, tls
from services.common.bus import Bus
from services.common.messages import ObjectInfo, ParticleSnapshot
from services.common.settings import ServiceSettings
from tests.conftest import free_port, wait_until

pytestmark = pytest.mark.skipif(not tls.available(), reason="no openssl command to make certificates")


@pytest.fixture(scope="module")
def creds(tmp_path_factory):
    folder = tmp_path_factory.mktemp("creds")
    security.write_credentials(folder)
    return folder


@contextlib.contextmanager
def router(creds):
    """A router with logins on tcp/ and mutual TLS on tls/: yields (tcp endpoint, tls port)."""
    tcp, port = f"tcp/127.0.0.1:{free_port()}", free_port()
    settings = ServiceSettings(mode="router", listen=[tcp, f"tls/127.0.0.1:{port}"], credentials=str(creds))
    with Bus.open(settings, "router"):
        yield tcp, port


def client(endpoint: str, creds, identity: str) -> ServiceSettings:
    return ServiceSettings(mode="client", connect=[endpoint], credentials=str(creds), identity=identity,
                           router_timeout=3.0)


def snapshot() -> ParticleSnapshot:
    import numpy as np

    return ParticleSnapshot(seq=1, scene="demo", points=np.zeros((2, 3), np.float32), material=np.ones(2, np.uint8),
                            object_id=np.ones(2, np.uint16), objects=[ObjectInfo(id=1, name="box", material=1)],
                            ee_points=np.zeros((1, 3), np.float32), source="perception")


def raw_client(endpoint: str, creds, identity: str, link: dict) -> zenoh.Config:
    """A client config with a hand-made tls block (what an attacker controls), logging in as ``identity``."""
    user, password = security.read_secret(creds, identity)
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    conf.insert_json5("connect/timeout_ms", "3000")
    conf.insert_json5("connect/exit_on_failure", "true")
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("transport/auth/usrpwd", json.dumps({"user": user, "password": password}))
    conf.insert_json5("transport/link/tls", json.dumps(link))
    return conf


def refused(conf: zenoh.Config) -> bool:
    try:
        session = zenoh.open(conf)
    except zenoh.ZError:
        return True
    session.close()
    return False


def test_credentials_make_a_ca_and_one_private_certificate_per_identity(creds):
    for identity in (*security.IDENTITIES, "router"):
        assert tls.has_tls(creds, identity), identity
    for path in [creds / "tls", *(creds / "tls").rglob("*"), *(creds / "router" / "tls").rglob("*")]:
        assert stat.S_IMODE(path.stat().st_mode) & 0o077 == 0, path
    conf = json.loads((creds / "router" / "zenohd.json5").read_text().split("\n", 2)[2])
    assert conf["listen"]["endpoints"] == ["tcp/0.0.0.0:7447", security.ROUTER_LISTEN_TLS]
    assert conf["transport"]["link"]["tls"]["enable_mtls"] is True


def test_a_client_with_a_certificate_connects_and_talks_to_a_tcp_one(creds):
    with router(creds) as (tcp, port), \
            Bus.open(client(tcp, creds, "viewer"), "tool") as viewer, \
            Bus.open(client(f"tls/127.0.0.1:{port}", creds, "perception"), "perception", "tls") as perception, \
            Bus.open(client(f"tls/localhost:{port}", creds, "operator"), "tool") as operator:
        assert perception.session.info.routers_zid() and operator.session.info.routers_zid()
        got = threading.Event()
        viewer.subscribe(keys.particles("demo"), ParticleSnapshot, lambda msg, key: got.set())
        pub = perception.publisher(keys.particles("demo"), ParticleSnapshot)
        assert wait_until(lambda: pub.matched, 5.0)
        pub.put(snapshot())
        assert got.wait(5.0)  # across the TLS link, through the access control
        assert keys.alive("perception", "tls") in viewer.alive()


def test_a_client_without_a_valid_certificate_is_refused(creds, tmp_path):
    other = tmp_path / "other"
    security.write_credentials(other)  # another CA, and other passwords
    with router(creds) as (tcp, port):
        endpoint = f"tls/127.0.0.1:{port}"
        ca = str(tls.tls_folder(creds, "viewer") / "ca.pem")
        assert refused(raw_client(endpoint, creds, "viewer", {"root_ca_certificate": ca}))  # no certificate
        stranger = tls.tls_folder(other, "viewer")
        assert refused(raw_client(endpoint, creds, "viewer", {  # a certificate of another CA, the right password
            "root_ca_certificate": ca, "enable_mtls": True, "connect_certificate": str(stranger / "cert.pem"),
            "connect_private_key": str(stranger / "key.pem")}))
        assert refused(raw_client(f"tcp/127.0.0.1:{port}", creds, "viewer", {}))  # plain TCP to the TLS port
        own = tls.tls_folder(creds, "viewer")
        with pytest.raises(ConnectionError):  # a valid certificate, a forged password: the login still counts
            with Bus.open(client(endpoint, other, "viewer"), "tool"):
                pass
        assert not refused(raw_client(endpoint, creds, "viewer", {  # the control: the same, with its own cert
            "root_ca_certificate": ca, "enable_mtls": True, "connect_certificate": str(own / "cert.pem"),
            "connect_private_key": str(own / "key.pem")}))


def test_zenohd_configuration_of_pf_credentials_serves_tls(creds, tmp_path):
    """The very zenohd.json5 `pf credentials` writes (paths moved from its container's mount to here, ports to
    free ones) opens a router that a client with a certificate reaches over tls/."""
    text = (creds / "router" / "zenohd.json5").read_text().split("\n", 2)[2]
    tcp, port = free_port(), free_port()
    text = (text.replace(security.ZENOHD_MOUNT, str((creds / "router").resolve()))
            .replace("tcp/0.0.0.0:7447", f"tcp/127.0.0.1:{tcp}").replace(security.ROUTER_LISTEN_TLS, f"tls/127.0.0.1:{port}"))
    with zenoh.open(zenoh.Config.from_json5(text)):
        with Bus.open(client(f"tls/127.0.0.1:{port}", creds, "planner"), "planner") as planner:
            assert planner.session.info.routers_zid()
        assert refused(raw_client(f"tls/127.0.0.1:{port}", creds, "viewer",
                                  {"root_ca_certificate": str(tls.tls_folder(creds, "viewer") / "ca.pem")}))


def test_a_tls_endpoint_needs_credentials():
    with pytest.raises(ValueError, match="credentials"):
        with Bus.open(ServiceSettings(mode="client", connect=["tls/127.0.0.1:1"]), "tool"):
            pass


def test_a_login_over_tls_counts_only_with_its_own_certificate(creds):
    """Issue 40: the access control keyed on the login name alone, so perception's password with the
    viewer's certificate (both valid) published particles as perception. Now the router takes an identity
    over tls/ only with its own certificate (the login and the certificate's common name agree)."""
    import time

    with router(creds) as (tcp, port), Bus.open(client(tcp, creds, "viewer"), "tool") as viewer:
        got: list[str] = []
        viewer.subscribe(keys.particles("demo"), None, lambda _payload, key: got.append(key))

        def published(cert_of: str) -> int:
            """Particles a perception login with ``cert_of``'s certificate gets to the viewer."""
            own = tls.tls_folder(creds, cert_of)
            conf = raw_client(f"tls/127.0.0.1:{port}", creds, "perception", {
                "root_ca_certificate": str(own / "ca.pem"), "enable_mtls": True, "verify_name_on_connect": True,
                "connect_certificate": str(own / "cert.pem"), "connect_private_key": str(own / "key.pem")})
            got.clear()
            with zenoh.open(conf) as session:
                pub = session.declare_publisher(keys.particles("demo"))
                wait_until(lambda: pub.matching_status.matching, 5.0)
                for _ in range(3):
                    pub.put(b"particles")
                    time.sleep(0.1)
                wait_until(lambda: len(got) == 3, 3.0)
                pub.undeclare()
            return len(got)

        assert published("perception") == 3  # the control: its own certificate
        assert published("viewer") == 0  # a valid certificate of another identity: nothing gets through

"""TLS for the bus across hosts: a certificate authority, one certificate per identity, and the Zenoh
configuration of a ``tls/`` link with mutual authentication.

On one host the bus is loopback with logins (`services.common.security`); across hosts a router's
``tcp/`` link would carry the logins' challenges and every payload in clear. So `pf credentials`
also makes, inside the credentials folder:

- ``tls/ca/ca.pem`` and ``tls/ca/ca.key``: the bus's own certificate authority (EC P-256, ten years);
  the key never leaves this folder (it signs the certificates below, and new ones on `--rotate`);
- ``tls/<identity>/{cert.pem,key.pem,ca.pem}``: each identity's client certificate (common name: the
  identity, extended key usage clientAuth) with the CA, one folder a container mounts;
- ``router/tls/{cert.pem,key.pem,ca.pem}``: the router's certificate, whose subject alternative names
  are the names clients reach it by (``zenoh`` in compose, ``localhost``, ``127.0.0.1`` and each
  ``--router-name``), since a client checks the name it connects to (``verify_name_on_connect``).

A router with a ``tls/`` listen endpoint and ``--credentials`` requires a client certificate signed by
this CA (``enable_mtls``) before any login is tried; a client that connects to a ``tls/`` endpoint
presents its identity's certificate and checks the router's. The login still names the identity and
the access control still applies: TLS adds encryption and keeps any host without a certificate from
reaching the login at all. Zenoh 1.x keys (``transport/link/tls``): ``root_ca_certificate``,
``listen_certificate``, ``listen_private_key``, ``connect_certificate``, ``connect_private_key``,
``enable_mtls``, ``verify_name_on_connect``.

Certificates are made with the ``openssl`` command (no Python dependency); where it is missing,
`write_tls` says so and the folder has logins only.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import subprocess
import tempfile
from pathlib import Path

log = logging.getLogger(__name__)

#: the names a router certificate always carries: the compose service name and loopback
ROUTER_NAMES = ("zenoh", "localhost", "127.0.0.1")
CA_DAYS = 3650
CERT_DAYS = 825
_CURVE = ["-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes"]


def tls_folder(credentials: str | os.PathLike, identity: str) -> Path:
    """The folder of ``identity``'s certificate, key and CA (``router``: the router's)."""
    base = Path(credentials)
    return base / "router" / "tls" if identity == "router" else base / "tls" / identity


def available() -> bool:
    """Whether certificates can be made here (the ``openssl`` command exists)."""
    return shutil.which("openssl") is not None


def _openssl(*args: str) -> None:
    out = subprocess.run(["openssl", *args], capture_output=True, text=True, timeout=60)
    if out.returncode:
        raise RuntimeError(f"openssl {args[0]} failed: {out.stderr.strip()[-500:]}")


def _private(path: Path) -> None:
    os.chmod(path, 0o600)


def _san(name: str) -> str:
    is_ip = name.replace(".", "").isdigit() or ":" in name
    return f"IP:{name}" if is_ip else f"DNS:{name}"


def _ca(folder: Path, rotate: bool) -> tuple[Path, Path]:
    ca_dir = folder / "tls" / "ca"
    for path in (folder / "tls", ca_dir):
        path.mkdir(exist_ok=True, mode=0o700)
        os.chmod(path, 0o700)
    cert, key = ca_dir / "ca.pem", ca_dir / "ca.key"
    if rotate or not (cert.is_file() and key.is_file()):
        _openssl("req", "-x509", "-new", *_CURVE, "-keyout", str(key), "-out", str(cert), "-days", str(CA_DAYS),
                 "-subj", "/CN=ParticleFormer bus CA", "-addext", "basicConstraints=critical,CA:TRUE",
                 "-addext", "keyUsage=critical,keyCertSign,cRLSign")
        _private(key)
        _private(cert)
    return cert, key


def _issue(ca: tuple[Path, Path], out: Path, common_name: str, names: list[str], usage: str) -> None:
    """Write ``out/{cert.pem,key.pem,ca.pem}``: a certificate for ``common_name`` signed by ``ca``."""
    out.mkdir(parents=True, exist_ok=True, mode=0o700)
    os.chmod(out, 0o700)
    with tempfile.TemporaryDirectory(dir=out) as tmp:
        csr, ext = Path(tmp) / "req.csr", Path(tmp) / "ext.cnf"
        ext.write_text("basicConstraints=critical,CA:FALSE\nkeyUsage=critical,digitalSignature,keyEncipherment\n"
                       f"extendedKeyUsage={usage}\nsubjectAltName={','.join(_san(n) for n in names)}\n")
        _openssl("req", "-new", *_CURVE, "-keyout", str(out / "key.pem"), "-out", str(csr),
                 "-subj", f"/CN={common_name}")
        _private(out / "key.pem")
        _openssl("x509", "-req", "-in", str(csr), "-CA", str(ca[0]), "-CAkey", str(ca[1]), "-set_serial",
                 str(int.from_bytes(os.urandom(16), "big") >> 1), "-days", str(CERT_DAYS), "-extfile", str(ext),
                 "-out", str(out / "cert.pem"))
    shutil.copyfile(ca[0], out / "ca.pem")
    for name in ("cert.pem", "ca.pem"):
        _private(out / name)


def write_tls(folder: str | os.PathLike, identities: tuple[str, ...], router_names: tuple[str, ...] = (),
              rotate: bool = False) -> bool:
    """Make (or complete) the CA and the certificates of ``identities`` and the router (module doc).

    An identity's certificate is kept unless ``rotate`` (which also makes a new CA); the router's is
    made again every time, so that it carries ``router_names``. Returns False (and logs why) where
    ``openssl`` is missing.
    """
    if not available():
        log.warning("no openssl command: %s has logins only, no TLS certificates", folder)
        return False
    folder = Path(folder)
    ca = _ca(folder, rotate)
    for identity in identities:
        out = tls_folder(folder, identity)
        if rotate or not all((out / n).is_file() for n in ("cert.pem", "key.pem", "ca.pem")):
            _issue(ca, out, identity, [identity], "clientAuth")
    names = list(dict.fromkeys([*ROUTER_NAMES, *router_names]))
    _issue(ca, tls_folder(folder, "router"), "router", names, "serverAuth,clientAuth")
    return True


def has_tls(folder: str | os.PathLike, identity: str) -> bool:
    """Whether ``folder`` holds the certificate, key and CA of ``identity`` (or ``router``)."""
    out = tls_folder(folder, identity)
    return all((out / n).is_file() for n in ("cert.pem", "key.pem", "ca.pem"))


def link_config(folder: str | os.PathLike, identity: str) -> str:
    """The JSON of Zenoh's ``transport/link/tls`` block for ``identity`` of the credentials ``folder``: the
    router listens with its certificate and requires a client certificate (and presents its own when it
    connects to another router); a client presents its identity's certificate and checks the router's name.

    Raises:
        ValueError: the folder has no certificate for ``identity`` (made by `pf credentials` with openssl).
    """
    out = tls_folder(folder, identity)
    if not has_tls(folder, identity):
        raise ValueError(f"a tls/ endpoint needs {out}/cert.pem, key.pem and ca.pem; make them with "
                         f"`pf credentials --out {folder}` (it needs the openssl command)")
    cert, key = str((out / "cert.pem").resolve()), str((out / "key.pem").resolve())
    block = {"root_ca_certificate": str((out / "ca.pem").resolve()), "connect_certificate": cert,
             "connect_private_key": key, "enable_mtls": True, "verify_name_on_connect": True}
    if identity == "router":
        block |= {"listen_certificate": cert, "listen_private_key": key}
    return json.dumps(block)


def zenohd_link(mount: str) -> dict:
    """The ``transport/link/tls`` block of zenohd's configuration, with the router folder mounted at ``mount``."""
    return {"root_ca_certificate": f"{mount}/tls/ca.pem", "listen_certificate": f"{mount}/tls/cert.pem",
            "listen_private_key": f"{mount}/tls/key.pem", "enable_mtls": True, "verify_name_on_connect": True}

"""Where the bus and the API of a running `pf up` are: files beside its credentials folder.

Once every service is ready, `pf up` writes its router's endpoint (one line, ``tcp/127.0.0.1:PORT``)
into ``endpoint`` next to the credentials folder it runs with (``.pf/endpoint`` for the default
``.pf/credentials``) and removes it when it stops; `pf bus endpoint` and other tools read it. Two
`pf up` with one credentials folder: the file names the newer while both run, and when the newer
stops it names the older again (if that one still answers) instead of vanishing under it.

The planner API's token lives beside it too, in ``api-token`` (mode 0600): `pf up` makes it when
there is none and no ``PF_API_TOKEN`` is given, passes it to the planner alone and prints the file's
path, never the token; `pf goal` and `pf status` read it (``read_api_token``).

A relative credentials folder is relative to the repository, as `pf up` takes it.
"""

from __future__ import annotations

import contextlib
import os
import secrets
import socket
from collections.abc import Iterator
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
#: the credentials folder `pf up` makes on first use and every tool looks for by default
DEFAULT_CREDENTIALS = ".pf/credentials"


def credentials_path(folder: str | os.PathLike) -> Path:
    """A credentials folder as `pf up` takes it: absolute, a relative one under the repository."""
    folder = Path(folder)
    return folder if folder.is_absolute() else REPO / folder


def endpoint_file(credentials: str | os.PathLike) -> Path:
    """The endpoint file of the `pf up` that runs with ``credentials``."""
    return credentials_path(credentials).parent / "endpoint"


def _write_line(path: Path, line: str) -> None:
    tmp = path.with_name(f".{path.name}.{os.getpid()}")
    tmp.write_text(line + "\n")
    tmp.replace(path)  # a reader never sees half a line


def _answers(endpoint: str) -> bool:
    host, _, port = endpoint.removeprefix("tcp/").rpartition(":")
    try:
        socket.create_connection((host, int(port)), timeout=1.0).close()
    except (OSError, ValueError):
        return False
    return True


@contextlib.contextmanager
def published(path: Path, endpoint: str) -> Iterator[None]:
    """``path`` holds ``endpoint`` inside the block. Afterwards: left alone if another `pf up` with the
    same credentials has written its own since; else the endpoint it held before, if a router still
    answers there (an older `pf up` that still runs); else removed."""
    try:
        before = path.read_text().strip()
    except OSError:
        before = ""
    _write_line(path, endpoint)
    try:
        yield
    finally:
        with contextlib.suppress(OSError):
            if path.read_text().strip() == endpoint:
                if before and before != endpoint and _answers(before):
                    _write_line(path, before)
                else:
                    path.unlink()


def api_token_file(credentials: str | os.PathLike) -> Path:
    """The planner API's token file of the `pf up` that runs with ``credentials``."""
    return credentials_path(credentials).parent / "api-token"


def ensure_api_token(credentials: str | os.PathLike) -> tuple[str, Path]:
    """(token, its file): the file's token, or a new random one written there with mode 0600."""
    path = api_token_file(credentials)
    token = read_api_token(credentials)
    if not token:
        path.parent.mkdir(parents=True, exist_ok=True, mode=0o700)
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        with os.fdopen(fd, "w") as f:
            f.write(secrets.token_urlsafe(32) + "\n")
        os.chmod(path, 0o600)
        token = read_api_token(credentials)
    return token, path


def read_api_token(credentials: str | os.PathLike) -> str:
    """The token in ``api_token_file(credentials)`` ('' when there is none)."""
    try:
        return api_token_file(credentials).read_text().strip()
    except (FileNotFoundError, NotADirectoryError):
        return ""


def running_endpoint(credentials: str | os.PathLike) -> str:
    """The bus endpoint of the `pf up` that runs with ``credentials``.

    Raises:
        LookupError: none runs: there is no endpoint file, or its router takes no connection (the
            file of a `pf up` that was killed); the message says which.
    """
    path = endpoint_file(credentials)
    try:
        endpoint = path.read_text().strip()
    except FileNotFoundError:
        raise LookupError(f"no `pf up` runs with --credentials {credentials} (it would have written {path})") from None
    if not _answers(endpoint):
        raise LookupError(f"no `pf up` runs: {path} names {endpoint}, where nothing listens "
                          "(left by a `pf up` that was killed)") from None
    return endpoint

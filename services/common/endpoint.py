"""Where the bus of a running `pf up` is: the endpoint file beside its credentials folder.

Once every service is ready, `pf up` writes its router's endpoint (one line, ``tcp/127.0.0.1:PORT``)
into ``endpoint`` next to the credentials folder it runs with (``.pf/endpoint`` for the default
``.pf/credentials``) and removes it when it stops; `pf bus endpoint` and other tools read it. A
relative credentials folder is relative to the repository, as `pf up` takes it.
"""

from __future__ import annotations

import contextlib
import os
import socket
from collections.abc import Iterator
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]


def credentials_path(folder: str | os.PathLike) -> Path:
    """A credentials folder as `pf up` takes it: absolute, a relative one under the repository."""
    folder = Path(folder)
    return folder if folder.is_absolute() else REPO / folder


def endpoint_file(credentials: str | os.PathLike) -> Path:
    """The endpoint file of the `pf up` that runs with ``credentials``."""
    return credentials_path(credentials).parent / "endpoint"


@contextlib.contextmanager
def published(path: Path, endpoint: str) -> Iterator[None]:
    """``path`` holds ``endpoint`` inside the block; afterwards it is removed, unless another `pf up`
    with the same credentials has written its own since."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}")
    tmp.write_text(endpoint + "\n")
    tmp.replace(path)  # a reader never sees half a line
    try:
        yield
    finally:
        with contextlib.suppress(OSError):
            if path.read_text().strip() == endpoint:
                path.unlink()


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
    host, _, port = endpoint.removeprefix("tcp/").rpartition(":")
    try:
        socket.create_connection((host, int(port)), timeout=1.0).close()
    except (OSError, ValueError):
        raise LookupError(f"no `pf up` runs: {path} names {endpoint}, where nothing listens "
                          "(left by a `pf up` that was killed)") from None
    return endpoint

"""A client tool beside `pf up` finds the bus by itself.

`pf record`, `pf replay`, `pf foxglove` and `pf rerun` given no transport setting (no `--mode`,
`--connect` or `--listen` flag, no `PF_*` variable or `--config` file naming one) look for a running
`pf up` the way `pf bus endpoint` does: the endpoint file beside its credentials folder (`.pf/endpoint`
next to `.pf/credentials`, or next to the folder `--credentials` names; `services.common.endpoint`),
whose router must take a connection. Found, the tool becomes a client of that router and logs in with that folder as the
identity it needs (a viewer for tools that only look), and says so in one line. Not found, it fails at
once with the reason, instead of waiting as a lone peer that hears nothing.
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, TextIO, TypeVar

from services.common.endpoint import DEFAULT_CREDENTIALS, credentials_path, running_endpoint

if TYPE_CHECKING:
    from services.common.bus import Bus
    from services.common.settings import ServiceSettings

#: the settings whose presence means "the user chose the transport": then nothing is discovered
TRANSPORT_FIELDS = ("mode", "connect", "listen")
C = TypeVar("C")


class NoSystem(LookupError):
    """No transport was given and no `pf up` runs; the message says why and what to do."""


def transport_given(args: argparse.Namespace, environ: dict | None = None) -> bool:
    """Whether flags, `PF_*` variables or a settings file name the transport already."""
    environ = os.environ if environ is None else environ
    if any(getattr(args, f, None) not in (None, []) for f in TRANSPORT_FIELDS):
        return True
    if any(f"PF_{f.upper()}" in environ for f in TRANSPORT_FIELDS):
        return True
    config = getattr(args, "config", None) or environ.get("PF_CONFIG")
    if config:
        from services.common.settings import read_config_file

        return any(f in read_config_file(config) for f in TRANSPORT_FIELDS)
    return False


def join_running_system(args: argparse.Namespace, tool: str, identity: str = "viewer",
                        environ: dict | None = None) -> str | None:
    """Point ``args`` at the running `pf up` when they name no transport.

    Sets ``args.mode``, ``args.connect``, ``args.credentials`` and (unless given) ``args.identity``, so
    the settings built from them log in to that system's router.

    Returns:
        the one line to print about it, or None when the transport was given (nothing changed).

    Raises:
        NoSystem: no transport given and no `pf up` runs with the credentials folder (``args.credentials``,
            else `PF_CREDENTIALS`, else `.pf/credentials`).
    """
    environ = os.environ if environ is None else environ
    if transport_given(args, environ):
        return None
    credentials = getattr(args, "credentials", None) or environ.get("PF_CREDENTIALS") or DEFAULT_CREDENTIALS
    try:
        endpoint = running_endpoint(credentials)
    except LookupError as exc:
        raise NoSystem(f"{exc}; start the system with `pf up`, or say where the bus is: --connect ENDPOINT "
                       f"--mode client --credentials DIR --identity NAME (or --listen ENDPOINT for a peer)") from None
    folder = credentials_path(credentials)
    args.mode, args.connect, args.credentials = "client", [endpoint], str(folder)
    if not getattr(args, "identity", None):
        args.identity = identity
    return (f"pf {tool}: joining the running `pf up` at {endpoint} as {args.identity} "
            f"(credentials {credentials}; --connect/--listen/--credentials choose otherwise)")


def join_or_say_why(args: argparse.Namespace, tool: str, identity: str) -> bool:
    """``join_running_system`` for a command handler: the one line about it on stdout, True; False, with the
    reason on stderr, when no transport was given and no `pf up` runs."""
    try:
        line = join_running_system(args, tool, identity)
    except (NoSystem, ValueError) as exc:
        print(f"pf {tool}: {exc}", file=sys.stderr)
        return False
    if line:
        print(line, flush=True)
    return True


def readable_keys(settings: ServiceSettings, wanted: Sequence[str], tool: str, identity: str, dropped: str,
                  narrowed_to: TextIO | None = None) -> list[str]:
    """The subscriptions of ``wanted`` that a secured bus lets the tool's login declare (the router refuses a
    broader one whole: ``security.readable``); on stderr, the keys it may not read at all (``dropped``: what
    the tool does not do with them, e.g. "not shown"). Off a secured bus, ``wanted``.

    Args:
        settings: the tool's ``ServiceSettings`` (``credentials``, ``identity``).
        identity: the login when ``settings.identity`` names none.
        narrowed_to: where to say the narrowed list, when it differs from ``wanted`` (None: nowhere).
    """
    wanted = list(wanted)
    if not settings.credentials:
        return wanted
    from services.common import security

    identity = settings.identity or identity
    allowed, refused = security.readable(identity, wanted)
    if refused:
        print(f"pf {tool}: {identity} may not read {', '.join(refused)}; {dropped}", file=sys.stderr)
    if narrowed_to is not None and allowed != wanted:
        print(f"pf {tool}: as {identity}: {', '.join(allowed)}", file=narrowed_to, flush=True)
    return allowed


def run_client_tool(args: argparse.Namespace, tool: str, identity: str, make_config: Callable[[], C],
                    main: Callable[[C, ServiceSettings, Bus], None], service: str | None = None) -> int:
    """The life of a client tool's command (`pf record`, `pf replay`, `pf bus echo KEY`, `pf foxglove`,
    `pf rerun`): its config from the flags, the running `pf up` joined, then ``main(config, settings, bus)``
    as the service ``service`` (default ``tool``) of ``services.common.runner.run_service``.

    Returns:
        2 when ``make_config`` refuses a flag (``ValueError``, one line on stderr), 1 when no system runs,
        else ``run_service``'s exit code.
    """
    from services.common.runner import run_service
    from services.common.settings import ServiceSettings

    try:
        config = make_config()
    except ValueError as exc:
        print(f"pf {tool}: {exc}", file=sys.stderr)
        return 2
    if not join_or_say_why(args, tool, identity):
        return 1
    return run_service(service or tool, ServiceSettings, lambda settings, bus: main(config, settings, bus), args=args)

"""How a `pf` command is declared: its name, one-line help, description and handler, in one call.

`services/cli.py` gathers each package's ``register(sub)``; a package declares its commands with
`add_command` (a service: `services.common.service.add_service_command`, which builds on it), so
that a command and the handler that runs it are named together. Registration stays light: this
module imports nothing beyond argparse.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable

#: ``handler(args) -> exit status`` (None counts as 0)
Handler = Callable[[argparse.Namespace], "int | None"]


def add_command(sub: argparse._SubParsersAction, name: str, handler: Handler, *, help: str,
                description: str | None = None) -> argparse.ArgumentParser:
    """Add ``name`` to ``sub``, run by ``handler``; returns its parser, for the command's flags."""
    parser = sub.add_parser(name, help=help, description=description)
    parser.set_defaults(func=handler)
    return parser

"""`pf bus ...` subcommands (the foundation's own)."""

from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:
    bus = sub.add_parser("bus", help="Zenoh bus tools", description="Zenoh bus tools")
    bus_sub = bus.add_subparsers(dest="bus_command", metavar="COMMAND", required=True)
    check = bus_sub.add_parser(
        "check", help="round-trip every message type over two loopback sessions",
        description="Open two Zenoh sessions on tcp/127.0.0.1, round-trip every message type "
        "through pub/sub and query, print latencies; exit 0 if all arrive intact, else 1.")
    check.add_argument("--rounds", type=int, default=20, help="round trips per message type")
    check.set_defaults(func=_bus_check)


def _bus_check(args: argparse.Namespace) -> int:
    from services.common.buscheck import run_check

    return 0 if run_check(rounds=args.rounds) else 1

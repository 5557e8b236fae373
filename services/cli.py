"""The `pf` command: one subcommand per service and per job.

Each package owns a `cli.py` with `register(subparsers)` that adds its subcommands, each with
`services.common.commands.add_command(sub, name, handler, help=..., description=...)`, where
`handler(args) -> int` is the exit code (a service: `services.common.service.add_service_command`). Registration must
stay light: import heavy modules (torch, mujoco, open3d) inside the handlers, not at import time,
so `pf --help` is instant.
"""

from __future__ import annotations

import argparse
import importlib
import sys

COMMAND_MODULES = (
    "services.common.cli",
    "services.sim.cli",
    "services.perception.cli",
    "services.worldmodel.cli",
    "services.worldmodel.evaluation.cli",
    "services.planner.cli",
    "services.robot_bridge.cli",
    "services.launcher.cli",
    "services.interop.cli",
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="pf",
        description="ParticleFormer: a learned particle world model, MPPI planning and the "
        "services that run them on a simulated or real xArm-6.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMAND_MODULES:
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError as exc:
            if exc.name in (name, name.rsplit(".", 1)[0]):
                continue  # that package has no commands
            _unavailable(name, exc)
            continue
        except Exception as exc:
            _unavailable(name, exc)
            continue
        try:
            module.register(sub)
        except Exception as exc:
            _unavailable(name, exc)
    return parser


def _unavailable(name: str, exc: BaseException) -> None:
    # One broken package must not take the other commands down with it; say so loudly.
    print(f"pf: the commands of {name} are unavailable: {type(exc).__name__}: {exc}", file=sys.stderr)


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    return int(args.func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())

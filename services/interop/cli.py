"""`pf foxglove` and `pf rerun`: the live bus in Foxglove and Rerun (read-only client tools)."""

from __future__ import annotations

import argparse
import sys

from services.common.settings import ServiceSettings


def register(sub: argparse._SubParsersAction) -> None:
    from services.common.runner import build_parser

    fox = sub.add_parser(
        "foxglove", help="serve the live bus to the Foxglove app (WebSocket, loopback by default)",
        description="Serve particles (foxglove.PointCloud), tool, plan and predicted cloud (foxglove.SceneUpdate) "
        "and end-effector poses (foxglove.FrameTransform), in the base frame, through the Foxglove SDK's WebSocket "
        "server; open ws://HOST:PORT in the Foxglove app. Beside a running `pf up` it finds the bus and logs in as "
        "viewer by itself (docs/interop.md).")
    fox.add_argument("--host", default="127.0.0.1", help="address to listen on (default 127.0.0.1; the server has "
                     "no login of its own)")
    fox.add_argument("--port", type=int, default=8765, help="TCP port (default 8765, the app's default; 0: any)")
    fox.add_argument("--duration", type=float, default=0.0, metavar="S", help="stop after S seconds (default: at Ctrl-C)")
    build_parser("foxglove", ServiceSettings, parser=fox)
    fox.set_defaults(func=_foxglove)

    rer = sub.add_parser(
        "rerun", help="log the live bus to the Rerun viewer or an .rrd file",
        description="Log particles, tool, predicted cloud, goal (rr.Points3D) and the planned tool path "
        "(rr.LineStrips3D) with the sender's time (timeline stamp) and the snapshot seq, into --save FILE.rrd, to "
        "a viewer at --connect ADDR, or to a viewer it starts (--spawn). Beside a running `pf up` it finds the bus "
        "and logs in as viewer by itself (docs/interop.md).")
    where = rer.add_mutually_exclusive_group(required=True)
    where.add_argument("--save", metavar="FILE.rrd", help="write a Rerun recording file")
    where.add_argument("--connect-viewer", "--viewer", dest="viewer", metavar="ADDR",
                       help="a running viewer's gRPC address (e.g. rerun+http://127.0.0.1:9876/proxy)")
    where.add_argument("--spawn", action="store_true", help="start a local Rerun viewer and log to it")
    rer.add_argument("--duration", type=float, default=0.0, metavar="S", help="stop after S seconds (default: at Ctrl-C)")
    build_parser("rerun", ServiceSettings, parser=rer)
    rer.set_defaults(func=_rerun)


def _join(args: argparse.Namespace, tool: str) -> bool:
    from services.common.discovery import NoSystem, join_running_system

    try:
        line = join_running_system(args, tool, "viewer")
    except (NoSystem, ValueError) as exc:
        print(f"pf {tool}: {exc}", file=sys.stderr)
        return False
    if line:
        print(line, flush=True)
    return True


def _readable(settings: ServiceSettings, wanted: tuple[str, ...], tool: str) -> tuple[str, ...]:
    """On a secured bus, the subscriptions the router lets this identity declare (a broader one is refused
    whole); elsewhere ``wanted`` as it is."""
    if not settings.credentials:
        return wanted
    from services.common import security

    allowed, refused = security.readable(settings.identity or "viewer", list(wanted))
    if refused:
        print(f"pf {tool}: {settings.identity or 'viewer'} may not read {', '.join(refused)}; not shown", file=sys.stderr)
    return tuple(allowed)


def _foxglove(args: argparse.Namespace) -> int:
    from services.common.runner import run_service
    from services.interop.foxglove_live import FoxgloveConfig, serve

    try:
        config = FoxgloveConfig(host=args.host, port=args.port, duration=args.duration)
    except ValueError as exc:
        print(f"pf foxglove: {exc}", file=sys.stderr)
        return 2
    if not _join(args, "foxglove"):
        return 1

    def main(settings: ServiceSettings, bus) -> None:
        config.keys = _readable(settings, config.keys, "foxglove")
        started = []  # the bridge, to print its counts however serving ends (Ctrl-C included)
        try:
            serve(config, bus, on_start=started.append, on_ready=lambda port: print(
                f"pf foxglove: serving on ws://{config.host}:{port} (open it in the Foxglove app)", flush=True))
        finally:
            for bridge in started:
                print(f"pf foxglove: {bridge.sent} messages on {len(bridge.channels)} channels "
                      f"({', '.join(sorted(bridge.channels))})", flush=True)

    return run_service("foxglove", ServiceSettings, main, args=args)


def _rerun(args: argparse.Namespace) -> int:
    from services.common.runner import run_service
    from services.interop.rerun_live import RerunConfig, run

    try:
        config = RerunConfig(save=args.save or "", connect=args.viewer or "", spawn=args.spawn, duration=args.duration)
    except ValueError as exc:
        print(f"pf rerun: {exc}", file=sys.stderr)
        return 2
    if not _join(args, "rerun"):
        return 1

    def main(settings: ServiceSettings, bus) -> None:
        config.keys = _readable(settings, config.keys, "rerun")
        where = config.save or config.connect or "a spawned viewer"
        print(f"pf rerun: logging to {where}", flush=True)
        started = []  # the logger, to print its count however logging ends (Ctrl-C included)
        try:
            run(config, bus, on_start=started.append)
        finally:
            for logger in started:
                print(f"pf rerun: {logger.logged} messages logged to {where}", flush=True)

    return run_service("rerun", ServiceSettings, main, args=args)

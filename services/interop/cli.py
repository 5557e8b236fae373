"""`pf foxglove` and `pf rerun`: the live bus in Foxglove and Rerun (read-only client tools)."""

from __future__ import annotations

import argparse

from services.common.commands import add_command
from services.common.discovery import readable_keys, run_client_tool
from services.common.settings import ServiceSettings


def register(sub: argparse._SubParsersAction) -> None:
    from services.common.runner import build_parser

    fox = add_command(
        sub, "foxglove", _foxglove, help="serve the live bus to the Foxglove app (WebSocket, loopback by default)",
        description="Serve particles (foxglove.PointCloud), tool, plan and predicted cloud (foxglove.SceneUpdate) "
        "and end-effector poses (foxglove.FrameTransform), in the base frame, through the Foxglove SDK's WebSocket "
        "server; open ws://HOST:PORT in the Foxglove app. Beside a running `pf up` it finds the bus and logs in as "
        "viewer by itself (docs/interop.md).")
    fox.add_argument("--host", default="127.0.0.1", help="address to listen on (default 127.0.0.1; the server has "
                     "no login of its own)")
    fox.add_argument("--port", type=int, default=8765, help="TCP port (default 8765, the app's default; 0: any)")
    fox.add_argument("--duration", type=float, default=0.0, metavar="S", help="stop after S seconds (default: at Ctrl-C)")
    build_parser("foxglove", ServiceSettings, parser=fox)

    rer = add_command(
        sub, "rerun", _rerun, help="log the live bus to the Rerun viewer or an .rrd file",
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


def _foxglove(args: argparse.Namespace) -> int:
    from services.interop.foxglove_live import FoxgloveConfig, serve

    def main(config: FoxgloveConfig, settings: ServiceSettings, bus) -> None:
        config.keys = tuple(readable_keys(settings, config.keys, "foxglove", "viewer", "not shown"))
        started = []  # the bridge, to print its counts however serving ends (Ctrl-C included)
        try:
            serve(config, bus, on_start=started.append, on_ready=lambda port: print(
                f"pf foxglove: serving on ws://{config.host}:{port} (open it in the Foxglove app)", flush=True))
        finally:
            for bridge in started:
                print(f"pf foxglove: {bridge.sent} messages on {len(bridge.channels)} channels "
                      f"({', '.join(sorted(bridge.channels))})", flush=True)

    return run_client_tool(args, "foxglove", "viewer", lambda: FoxgloveConfig(
        host=args.host, port=args.port, duration=args.duration), main)


def _rerun(args: argparse.Namespace) -> int:
    from services.interop.rerun_live import RerunConfig, run

    def main(config: RerunConfig, settings: ServiceSettings, bus) -> None:
        config.keys = tuple(readable_keys(settings, config.keys, "rerun", "viewer", "not shown"))
        where = config.save or config.connect or "a spawned viewer"
        print(f"pf rerun: logging to {where}", flush=True)
        started = []  # the logger, to print its count however logging ends (Ctrl-C included)
        try:
            run(config, bus, on_start=started.append)
        finally:
            for logger in started:
                print(f"pf rerun: {logger.logged} messages logged to {where}", flush=True)

    return run_client_tool(args, "rerun", "viewer", lambda: RerunConfig(
        save=args.save or "", connect=args.viewer or "", spawn=args.spawn, duration=args.duration), main)

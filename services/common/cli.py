"""`pf bus ...` subcommands (the foundation's own)."""

from __future__ import annotations

import argparse

from services.common import keys
from services.common.commands import add_command
from services.common.discovery import readable_keys, run_client_tool
from services.common.endpoint import DEFAULT_CREDENTIALS
from services.common.settings import ServiceSettings


def register(sub: argparse._SubParsersAction) -> None:
    from services.common.runner import build_parser

    bus = sub.add_parser("bus", help="Zenoh bus tools: check, echo, router, endpoint", description="Zenoh bus tools")
    bus_sub = bus.add_subparsers(dest="bus_command", metavar="COMMAND", required=True)
    check = add_command(
        bus_sub, "check", _bus_check, help="round-trip every message type over real Zenoh sessions",
        description="Round-trip every message type through pub/sub and query and print "
        "latencies; exit 0 if all arrive intact, else 1. By default two sessions on "
        "tcp/127.0.0.1 in this process; with --connect, against a running `pf bus echo`.")
    check.add_argument("--rounds", type=int, default=20, help="round trips per message type")
    check.add_argument("--connect", nargs="*", default=None, metavar="ENDPOINT",
                       help="endpoints of a running `pf bus echo` (e.g. tcp/127.0.0.1:7447)")
    echo = add_command(
        bus_sub, "echo", _bus_echo,
        help="print the samples of KEY... (e.g. pf/particles/**); with no KEY, the echo side of `pf bus check`",
        description="With KEY...: print one line per sample of those key expressions (key, message type, stamp, "
        "fields; arrays as dtype[shape]), as `ros2 topic echo` does; beside a running `pf up` it finds the bus and "
        "logs in as viewer by itself. With no KEY: a minimal service that echoes every message type for "
        "`pf bus check --connect`.")
    echo.add_argument("echo_keys", nargs="*", metavar="KEY", help="key expressions to print (default: none, serve the "
                      "echo side of `pf bus check`)")
    echo.add_argument("--count", type=int, default=0, metavar="N", help="with KEY: stop after N samples (default 0: "
                      "no limit)")
    echo.add_argument("--duration", type=float, default=0.0, metavar="S",
                      help="with KEY: stop after S seconds (default 0: at Ctrl-C)")
    build_parser("bus-echo", ServiceSettings, parser=echo)
    bench = add_command(
        sub, "bench", _bench,
        help="run a benchmark script of bench/ (bus, datagen, worldmodel, perception, planner, ...)",
        description="Run bench/NAME.py with the remaining arguments; each prints a table of figures.")
    bench.add_argument("name", help="benchmark name (a file bench/NAME.py)")
    bench.add_argument("bench_args", nargs=argparse.REMAINDER, help="arguments for the benchmark")
    router = add_command(
        bus_sub, "router", _bus_router, help="run a Zenoh router (the embedded stand-in for zenohd)",
        description="A Zenoh session in router mode that services connect to; `pf up` starts "
        "one on loopback. In a deployment the official zenohd image plays this part.")
    build_parser("router", ServiceSettings, parser=router)
    router.set_defaults(mode="router")
    endpoint = add_command(
        bus_sub, "endpoint", _bus_endpoint, help="print the bus endpoint of a running `pf up` (for scripts)",
        description="Print the endpoint of the router of a running `pf up` (tcp/127.0.0.1:PORT), which it keeps "
        "in a file beside its credentials folder (.pf/endpoint) while it is up; exit 1 when none runs. A tool "
        "connects with --mode client --connect $(pf bus endpoint) --credentials .pf/credentials --identity viewer.")
    endpoint.add_argument("--credentials", default=DEFAULT_CREDENTIALS,
                          help=f"the credentials folder of that `pf up` (default {DEFAULT_CREDENTIALS})")
    endpoint.add_argument("--wait", type=float, default=0.0, metavar="SECONDS",
                          help="wait up to SECONDS for a `pf up` to be up (default 0: answer at once)")
    alive = add_command(
        bus_sub, "alive", _bus_alive,
        help="exit 0 when a service's liveliness token is on the bus (a container's health check)",
        description="Look for the liveliness token pf/alive/<SERVICE>/<instance> on the bus for up to --wait seconds; "
        "exit 0 and print it when found, 1 when not. A service declares its token once it can do its job (the "
        "planner: its API serving), so this is what a health check asks. In a container, log in with the "
        "container's own identity (--identity), whose secret is the one mounted there.")
    alive.add_argument("service", help="service name on the bus: sim, perception, worldmodel, planner, robot_bridge")
    alive.add_argument("--wait", type=float, default=5.0, metavar="SECONDS", help="how long to look (default 5)")
    alive.add_argument("--this-host", action="store_true",
                       help="only a token of a process on this host (default instance <host>-<pid>): in a container, "
                       "the container's own service, not another replica's")
    build_parser("bus alive", ServiceSettings, parser=alive)
    _register_recording(sub, build_parser)
    cred = add_command(
        sub, "credentials", _credentials, help="make the logins and access control of a secured bus",
        description="Write a credentials folder: one <identity>.secret per login (sim, perception, worldmodel, "
        "planner, bridge, operator, viewer), and router/ with the password dictionary, the deny-by-default "
        "access control and a zenohd configuration. Services take it with --credentials DIR (PF_CREDENTIALS) "
        "and --identity NAME; `pf up` makes .pf/credentials on first use. Existing passwords are kept. With the "
        "openssl command it also makes a CA and one certificate per identity (tls/, router/tls/): a router "
        "listening on tls/HOST:PORT then requires a client certificate of that CA, and a client connecting to "
        "a tls/ endpoint presents its identity's (TLS across hosts).")
    cred.add_argument("--out", default=DEFAULT_CREDENTIALS, help=f"folder to write (default {DEFAULT_CREDENTIALS})")
    cred.add_argument("--rotate", action="store_true", help="new passwords for every identity")
    cred.add_argument("--sim-publishes-particles", action="store_true",
                      help="let the simulator publish pf/particles/* (a system without perception)")
    cred.add_argument("--router-listen", default="tcp/0.0.0.0:7447",
                      help="endpoint of the zenohd configuration, inside its container (default tcp/0.0.0.0:7447)")
    cred.add_argument("--router-listen-tls", default="tls/0.0.0.0:7448",
                      help="mutual-TLS endpoint of the zenohd configuration, beside --router-listen (default "
                      "tls/0.0.0.0:7448; empty: none)")
    cred.add_argument("--router-name", action="append", default=[], metavar="NAME",
                      help="a host name or address clients on other hosts reach the router by, put in the router's "
                      "certificate (repeatable; zenoh, localhost and 127.0.0.1 always are)")


def _register_recording(sub: argparse._SubParsersAction, build_parser) -> None:
    record = add_command(
        sub, "record", _record, help="record bus traffic into an MCAP file (`pf record info FILE`: what a file holds)",
        description="Record every sample on --keys into an MCAP file: one channel per key, message encoding "
        "application/msgpack, schema pf.<Message>.v1, the payload bytes as they were, the bus receive time. "
        "Stops at SIGINT/SIGTERM or after --duration and prints messages and bytes per key; a killed "
        "recorder leaves a file readable up to its last flushed chunk (at most --flush-seconds old).")
    record.add_argument("--keys", nargs="+", default=[keys.ALL], metavar="KEYEXPR",
                        help="key expressions to record (default pf/**)")
    record.add_argument("--out", default="recording.mcap", metavar="FILE.mcap",
                        help="output file; rotation writes FILE-0001.mcap, FILE-0002.mcap, ...")
    record.add_argument("--max-bytes", type=int, default=0, metavar="N",
                        help="start a new file after N payload bytes (default 0: never)")
    record.add_argument("--max-seconds", type=float, default=0.0, metavar="S",
                        help="start a new file every S seconds (default 0: never)")
    record.add_argument("--duration", type=float, default=0.0, metavar="S",
                        help="stop after S seconds (default 0: at SIGINT/SIGTERM)")
    record.add_argument("--flush-seconds", type=float, default=1.0, metavar="S",
                        help="finish and flush the open chunk at least every S seconds (default 1)")
    record.add_argument("--no-foxglove", action="store_true",
                        help="only the raw msgpack channels: no foxglove.PointCloud / SceneUpdate / FrameTransform "
                        "protobuf channels beside them (docs/interop.md)")
    build_parser("record", ServiceSettings, parser=record)
    record_sub = record.add_subparsers(dest="record_command", metavar="COMMAND")
    rinfo = add_command(
        record_sub, "info", _record_info,
        help="channels, message counts, time span and bytes of a recording",
        description="Print the channels of an MCAP recording with their schema, "
        "message counts and bytes, and its time span (also of a truncated file).")
    rinfo.add_argument("file", help="an MCAP file of `pf record`")
    export = add_command(
        record_sub, "export-foxglove", _record_export_foxglove,
        help="copy a recording, adding the Foxglove protobuf channels",
        description="Write OUT: every raw channel of IN as it was, plus particles as foxglove.PointCloud, tool, "
        "plan and predicted cloud as foxglove.SceneUpdate and end-effector poses as foxglove.FrameTransform, in "
        "the base frame: OUT opens in 3-D in Foxglove and Rerun (docs/interop.md).")
    export.add_argument("input", metavar="IN", help="an MCAP file of `pf record`")
    export.add_argument("output", metavar="OUT", help="the MCAP file to write")
    replay = add_command(
        sub, "replay", _replay, help="put a `pf record` MCAP file back on the bus",
        description="Put every message of FILE back on its key with its original payload bytes and encoding, at "
        "the recorded timing scaled by --rate. On a secured bus, log in as the identity allowed to publish "
        "those keys: replaying pf/particles/* needs --identity perception.")
    replay.add_argument("file", help="an MCAP file of `pf record`")
    pace = replay.add_mutually_exclusive_group()
    pace.add_argument("--rate", type=float, default=1.0, help="speed factor on the recorded timing (default 1.0)")
    pace.add_argument("--as-fast-as-possible", action="store_true", help="no waiting between messages")
    pace.add_argument("--step", action="store_true", help="wait for Enter before each message")
    replay.add_argument("--keys", nargs="+", default=[], metavar="KEYEXPR",
                        help="replay only the keys that intersect these (default: all)")
    replay.add_argument("--wait", type=float, default=2.0, metavar="S",
                        help="wait up to S seconds for subscribers of every key before the first put (default 2)")
    build_parser("replay", ServiceSettings, parser=replay)


def _record(args: argparse.Namespace) -> int:
    import sys

    from services.common.recording import McapRecorder, RecordConfig, record_main

    def main(config: RecordConfig, settings: ServiceSettings, bus) -> None:
        config.keys = readable_keys(settings, config.keys, "record", "operator", "not recorded", sys.stdout)
        recorder = McapRecorder(config)
        try:
            record_main(recorder, bus)
        finally:
            print(recorder.summary(), flush=True)

    return run_client_tool(args, "record", "viewer", lambda: RecordConfig(
        keys=args.keys, out=args.out, max_bytes=args.max_bytes, max_seconds=args.max_seconds,
        duration=args.duration, flush_s=args.flush_seconds, foxglove=not args.no_foxglove), main)


def _record_info(args: argparse.Namespace) -> int:
    import sys

    from services.common.recording import info

    try:
        print(info(args.file))
    except OSError as exc:
        print(f"pf record info: {exc}", file=sys.stderr)
        return 1
    return 0


def _record_export_foxglove(args: argparse.Namespace) -> int:
    import sys

    from services.common.recording import export_foxglove

    try:
        recorder = export_foxglove(args.input, args.output)
    except (OSError, ValueError) as exc:
        print(f"pf record export-foxglove: {exc}", file=sys.stderr)
        return 1
    print(recorder.summary())
    return 0


def _replay(args: argparse.Namespace) -> int:
    import sys

    from services.common.recording import ReplayConfig, replay_main

    def prompt(line: str) -> bool:
        print(f"{line}: Enter to put", end="", flush=True)
        return bool(sys.stdin.readline())

    def main(config: ReplayConfig, settings: ServiceSettings, bus) -> None:
        counts: dict[str, int] = {}
        try:
            replay_main(config, bus, prompt, counts)
        finally:
            print(f"replayed {sum(counts.values())} messages: "
                  + (", ".join(f"{k} {n}" for k, n in sorted(counts.items())) or "none"), flush=True)

    # perception: the identity that may put pf/particles/*
    return run_client_tool(args, "replay", "perception", lambda: ReplayConfig(
        file=args.file, rate=args.rate, fast=args.as_fast_as_possible, step=args.step, keys=args.keys,
        wait_s=args.wait), main)


def _credentials(args: argparse.Namespace) -> int:
    from services.common import security, tls

    made = security.write_credentials(args.out, args.sim_publishes_particles, args.rotate, args.router_listen,
                                      args.router_listen_tls, tuple(args.router_name))
    print(f"credentials in {args.out}: new passwords for {', '.join(made) or 'nobody (all kept)'}")
    print(f"  a tool logs in with: --mode client --credentials {args.out} --identity viewer")
    if tls.has_tls(args.out, "router"):
        names = ", ".join(dict.fromkeys([*tls.ROUTER_NAMES, *args.router_name]))
        print(f"  TLS: CA and certificates in {args.out}/tls, the router's ({names}) in {args.out}/router/tls")
    else:
        print("  TLS: no certificates (no openssl command): logins only")
    return 0


def _bus_endpoint(args: argparse.Namespace) -> int:
    import sys
    import time

    from services.common.endpoint import running_endpoint

    deadline = time.monotonic() + args.wait
    while True:
        try:
            print(running_endpoint(args.credentials))
            return 0
        except LookupError as exc:
            if time.monotonic() >= deadline:
                print(f"pf bus endpoint: {exc}", file=sys.stderr)
                return 1
        time.sleep(0.2)


def _bus_alive(args: argparse.Namespace) -> int:
    import sys
    import time

    from services.common.bus import Bus, default_instance
    from services.common.settings import settings_from_args

    try:
        settings = settings_from_args(ServiceSettings, args)
        service = keys.chunk(args.service, "service")
        if settings.instance:
            pattern = keys.alive(args.service, settings.instance)
        elif args.this_host:  # default instances are <host>-<pid> (bus.default_instance)
            host = default_instance().rsplit("-", 1)[0]
            pattern = f"{keys.ROOT}/alive/{service}/{host}-$*"  # $*: a wildcard within a chunk
        else:
            pattern = keys.alive_of(service)
        with Bus.open(settings, "healthcheck", announce=False) as bus:
            deadline = time.monotonic() + args.wait
            while True:
                tokens = bus.alive(pattern, timeout=min(1.0, max(args.wait, 0.1)))
                if tokens:
                    print(" ".join(tokens))
                    return 0
                if time.monotonic() >= deadline:
                    break
                time.sleep(0.2)
    except (ConnectionError, ValueError) as exc:
        print(f"pf bus alive: {exc}", file=sys.stderr)
        return 1
    print(f"pf bus alive: no {pattern} on the bus within {args.wait:g} s", file=sys.stderr)
    return 1


def _bench(args: argparse.Namespace) -> int:
    import runpy
    import sys
    from pathlib import Path

    bench_dir = Path(__file__).resolve().parents[2] / "bench"
    available = sorted(p.stem for p in bench_dir.glob("*.py"))
    if args.name not in available:
        print(f"pf bench: no benchmark {args.name!r}; available: {', '.join(available)}", file=sys.stderr)
        return 2
    sys.argv = [str(bench_dir / f"{args.name}.py"), *args.bench_args]
    try:
        runpy.run_path(sys.argv[0], run_name="__main__")
    except SystemExit as exc:
        return int(exc.code or 0)
    return 0


def _bus_check(args: argparse.Namespace) -> int:
    from services.common.buscheck import run_check

    return 0 if run_check(rounds=args.rounds, connect=args.connect) else 1


def _bus_echo(args: argparse.Namespace) -> int:
    import sys

    from services.common.runner import run_service

    if not args.echo_keys:
        from services.common.buscheck import echo_main

        return run_service("buscheck", ServiceSettings, echo_main, args=args)
    from services.common.echo import BusEcho, EchoConfig

    def main(config: EchoConfig, settings: ServiceSettings, bus) -> None:
        config.keys = readable_keys(settings, config.keys, "bus echo", "viewer", "not shown", sys.stderr)
        echo = BusEcho(config, bus, lambda line: print(line, flush=True))
        echo.run()
        print(f"pf bus echo: {echo.printed} samples", file=sys.stderr, flush=True)

    return run_client_tool(args, "bus echo", "viewer", lambda: EchoConfig(
        keys=args.echo_keys, count=args.count, duration=args.duration), main, service="bus-echo")


def _bus_router(args: argparse.Namespace) -> int:
    from services.common.bus import raise_fd_limit
    from services.common.runner import run_service, wait_forever

    args.mode = "router"
    raise_fd_limit()  # room for ACCEPT_PENDING connections mid-handshake
    return run_service("router", ServiceSettings, lambda settings, bus: wait_forever(), args=args)

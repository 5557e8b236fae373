"""`pf robot-bridge`: one bridge instance per arm (light to import: no torch, no SDK)."""

from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:
    from services.common.runner import build_parser
    from services.robot_bridge.settings import BridgeSettings

    parser = sub.add_parser(
        "robot-bridge", help="the only process that moves an arm: safety checks, sim or xArm",
        description="Serve pf/robot/<arm>/command (RobotCommand -> CommandAck) through the "
        "safety layer (fence, step and speed limits, joint limits by xArm-6 IK, watchdog, "
        "e-stop on pf/robot/<arm>/estop) and publish RobotState on pf/robot/<arm>/state. "
        "Backends: sim (drives pf/sim/<scene>/robot/<arm>) and xarm (UFACTORY SDK). "
        "Two arms run as two instances, e.g. --arm left and --arm right.")
    build_parser("robot-bridge", BridgeSettings, parser=parser)
    parser.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    from services.common.runner import run_service
    from services.robot_bridge.service import SERVICE, main
    from services.robot_bridge.settings import BridgeSettings

    return run_service(SERVICE, BridgeSettings, main, args=args)

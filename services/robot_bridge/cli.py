"""`pf robot-bridge`: one bridge instance per arm (light to import: no torch, no SDK)."""

from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:
    from services.common.service import add_service_command

    add_service_command(
        sub, "robot-bridge", "services.robot_bridge.settings:BridgeSettings", "services.robot_bridge.service:main",
        service="robot_bridge", help="the only process that moves an arm: safety checks, sim or xArm",
        description="Serve pf/robot/<arm>/command (RobotCommand -> CommandAck) through the "
        "safety layer (fence, step and speed limits, joint limits by xArm-6 IK, watchdog, "
        "e-stop on pf/robot/<arm>/estop) and publish RobotState on pf/robot/<arm>/state. "
        "Backends: sim (drives pf/sim/<scene>/robot/<arm>) and xarm (UFACTORY SDK). "
        "Two arms run as two instances, e.g. --arm left and --arm right.")

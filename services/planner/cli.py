"""`pf planner`, `pf goal`, `pf status`.

Registration stays light: torch, FastAPI and the services are imported inside the handlers.
"""

from __future__ import annotations

import argparse

from services.common.commands import add_command
from services.common.endpoint import DEFAULT_CREDENTIALS


def register(sub: argparse._SubParsersAction) -> None:
    from services.common.service import add_service_command

    # the token waits for the HTTP API (services/planner/service.py main): `pf up` reads it as ready
    add_service_command(
        sub, "planner", "services.planner.settings:PlannerSettings", "services.planner.service:main", announce=False,
        help="closed-loop MPPI planner with its HTTP status API",
        description="Each control period: newest particle snapshot, MPPI plan with the world model "
        "(over Zenoh or in process), first action to the robot bridge, Plan published. "
        "Serves the HTTP API (status, goal, start/stop, metrics, live page).")

    goal = add_command(sub, "goal", _goal, help="send a goal to a running planner (HTTP)",
                       description="POST a goal to a planner's HTTP API and optionally start it.")
    _api_arguments(goal)
    kind = goal.add_mutually_exclusive_group(required=True)
    kind.add_argument("--points", metavar="FILE", help=".npy file with a (K, 3) goal cloud")
    kind.add_argument("--shift", nargs=3, type=float, metavar=("DX", "DY", "DZ"),
                      help="goal = the current cloud shifted by DX DY DZ metres")
    kind.add_argument("--pose", nargs=4, type=float, metavar=("ID", "X", "Y", "YAW"),
                      help="planar goal pose of object ID (yaw in radians)")
    goal.add_argument("--tolerance", type=float, default=None, help="goal tolerance (m)")
    goal.add_argument("--start", action="store_true", help="start planning after setting the goal")

    status = add_command(sub, "status", _status, help="print a running planner's status (HTTP)",
                         description="GET /status of a planner's HTTP API and print it as JSON.")
    _api_arguments(status)
    status.add_argument("--watch", type=float, default=0.0, metavar="S", help="repeat every S seconds")


def _api_arguments(p: argparse.ArgumentParser) -> None:
    """Where a running planner's HTTP API is and how to log in to it (services/planner/client.py)."""
    p.add_argument("--url", default="http://127.0.0.1:8700", help="planner API base URL")
    p.add_argument("--token", default=None, help="API token (default: PF_API_TOKEN, else the api-token file "
                   "beside --credentials that `pf up` writes)")
    p.add_argument("--credentials", default=DEFAULT_CREDENTIALS, help="the `pf up` credentials folder whose "
                   f"api-token file holds the token (default {DEFAULT_CREDENTIALS})")


def _goal(args: argparse.Namespace) -> int:
    from services.planner.client import send_goal

    return send_goal(args)


def _status(args: argparse.Namespace) -> int:
    from services.planner.client import show_status

    return show_status(args)

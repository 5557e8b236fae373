"""`pf goal` and `pf status`: thin clients of a running planner's HTTP API."""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import httpx

from services.common.endpoint import DEFAULT_CREDENTIALS, read_api_token


def _headers(token: str | None, credentials: str = DEFAULT_CREDENTIALS) -> dict[str, str]:
    """The token's header: ``--token``, else ``PF_API_TOKEN``, else the token file of the `pf up` that runs
    with ``credentials`` (``services.common.endpoint.api_token_file``)."""
    token = token or os.environ.get("PF_API_TOKEN", "") or read_api_token(credentials)
    return {"Authorization": f"Bearer {token}"} if token else {}


def send_goal(args: argparse.Namespace) -> int:
    """POST /goal from the CLI flags; prints the planner's status. Exit 0 on success."""
    body: dict = {"start": bool(args.start)}
    if args.points:
        import numpy as np

        body["points"] = np.load(args.points).astype(float).tolist()
    elif args.shift:
        body["shift"] = list(args.shift)
    else:
        object_id, x, y, yaw = args.pose
        body.update(object_id=int(object_id), pose=[x, y, yaw])
    if args.tolerance is not None:
        body["tolerance"] = args.tolerance
    try:
        r = httpx.post(f"{args.url.rstrip('/')}/goal", json=body, headers=_headers(args.token, args.credentials), timeout=10.0)
    except httpx.HTTPError as exc:
        print(f"pf goal: cannot reach {args.url}: {exc}", file=sys.stderr)
        return 1
    if r.status_code != 200:
        print(f"pf goal: {r.status_code} {r.text}", file=sys.stderr)
        return 1
    status = r.json()
    status.pop("cost_history", None)
    print(json.dumps(status, indent=2))
    return 0


def show_status(args: argparse.Namespace) -> int:
    """GET /status once (or every --watch seconds); prints JSON. Exit 1 if unreachable."""
    while True:
        try:
            r = httpx.get(f"{args.url.rstrip('/')}/status", headers=_headers(args.token, args.credentials), timeout=5.0)
            r.raise_for_status()
        except httpx.HTTPError as exc:
            print(f"pf status: cannot reach {args.url}: {exc}", file=sys.stderr)
            return 1
        status = r.json()
        status.pop("cost_history", None)
        print(json.dumps(status, indent=2), flush=True)
        if not args.watch:
            return 0
        time.sleep(args.watch)

"""The host side of deploy/compose-smoke.sh: check a running Compose system from outside its containers.

Logs in to the router's published port as the ``operator`` identity (a person's tools; the credentials
folder the containers use), puts the simulator in the layout `pf demo` starts from (the box square to
the robot, the pusher 8 cm beyond it), then:

1. the planner's API, reached through its published port, is ready (``/readyz`` 200) the moment
   Compose calls it healthy, and refuses a goal without the token (401);
2. particle snapshots reach this subscriber on the host;
3. a pose goal sent with the token (the box ``--push`` metres further, from the tool towards the
   box, not turned) is accepted, the planner sends commands (its Stats) and the bridge applies them
   (its Stats), and the box moves along the push (the simulator's ground truth, which it publishes
   beside what perception sees; the perceived box shifts by a centimetre where the pusher hides it).

It leaves the planner planning, so that ``docker compose down`` stops it in the middle of a step.
Prints one progress line every few seconds and, last, one ``smoke: {json}`` line with the figures;
exits 0 when every check passed, 1 otherwise (the failed checks are listed).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import threading
import time

import httpx
import numpy as np
import torch

from services.common import keys
from services.common.bus import Bus
from services.common.geometry import footprint_yaw
from services.common.messages import ParticleSnapshot, SimControl, SimStatus, Stats
from services.common.settings import ServiceSettings

#: the object id of the box in services/perception/configs/box_pushing.yaml
BOX_ID = 1
#: material code of a rigid object (services.common.messages MATERIALS): the box in the simulator's truth
RIGID = 1


class Particles:
    """Counts the snapshots on one key and keeps the newest."""

    def __init__(self, bus: Bus, key: str) -> None:
        self._lock = threading.Lock()
        self.count, self.first_at, self.newest, self.newest_at = 0, None, None, 0.0
        bus.subscribe(key, ParticleSnapshot, self._on)

    def _on(self, snap: ParticleSnapshot, _key: str) -> None:
        with self._lock:
            self.count += 1
            self.newest_at = time.monotonic()
            self.first_at = self.first_at or self.newest_at
            self.newest = snap

    def get(self) -> ParticleSnapshot | None:
        with self._lock:
            return self.newest

    def rate_hz(self) -> float:
        with self._lock:
            if self.count < 2:
                return 0.0
            return (self.count - 1) / max(time.monotonic() - self.first_at, 1e-9)


def box_points(snap: ParticleSnapshot, object_id: int) -> np.ndarray:
    """(N, 3) the particles of the box."""
    box = np.asarray(snap.points)[np.asarray(snap.object_id) == object_id]
    if not len(box):
        raise ValueError(f"snapshot {snap.seq} has no particles of object {object_id} (the box)")
    return box


def rigid_id(snap: ParticleSnapshot) -> int:
    """The id of the rigid object (the box) in the simulator's truth."""
    ids = [o.id for o in snap.objects if o.material == RIGID]
    if not ids:
        raise ValueError(f"snapshot {snap.seq} has no rigid object")
    return ids[0]


def stats_of(bus: Bus, service: str) -> Stats | None:
    """The Stats of one service. Asked per service: the router lets a query through to a service only
    when its key lies inside what the service serves (``pf/stats/<service>/*``), so a query on
    ``pf/stats/**`` reaches nobody on a secured bus."""
    replies = bus.query_all(f"{keys.ROOT}/stats/{service}/*", None, Stats, timeout=3.0)
    return next((s for s in replies if isinstance(s, Stats)), None)


class Api:
    """The planner's API through its published port. A request cut by the transport (once seen right
    after the planner turned healthy: the connection closed between a 401's headers and its body) is
    sent once more on a new connection and counted (``http_retries`` in the result)."""

    def __init__(self, base: str) -> None:
        self.client = httpx.Client(base_url=base, timeout=5.0)
        self.retries: list[str] = []

    def request(self, method: str, path: str, **kwargs) -> httpx.Response | None:
        """The response, or None when the API cannot be reached (twice)."""
        for attempt in range(2):
            try:
                return self.client.request(method, path, **kwargs)
            except httpx.TransportError as exc:
                if attempt == 0:
                    self.retries.append(f"{method} {path}: {type(exc).__name__}: {exc}")
                    print(f"smoke: {method} {path} cut ({type(exc).__name__}: {exc}); sending it once more", flush=True)
        return None

    def close(self) -> None:
        self.client.close()


def run(args: argparse.Namespace) -> int:
    result: dict = {}
    failed: list[str] = []
    settings = ServiceSettings(mode="client", connect=[f"tcp/127.0.0.1:{args.bus_port}"], multicast_scouting=False,
                               credentials=args.credentials, identity="operator")
    api = Api(f"http://127.0.0.1:{args.api_port}")
    particles = None
    try:
        with Bus.open(settings, "smoke", announce=False) as bus:
            particles = check(args, api, bus, result, failed)
    except Exception as exc:  # no router, no simulator reply, a bad snapshot: a failed check, said in one line
        failed.append(f"{type(exc).__name__}: {exc}")
    finally:
        api.close()
    if particles is not None:
        result.update(particles_received=particles.count, particles_rate_hz=round(particles.rate_hz(), 1))
    result.update(http_retries=api.retries, failed=failed)
    print("smoke: " + json.dumps(result), flush=True)
    for why in failed:
        print(f"smoke: FAILED: {why}", file=sys.stderr)
    return 1 if failed else 0


def check(args: argparse.Namespace, api: Api, bus: Bus, result: dict, failed: list[str]) -> Particles | None:
    """The checks, in order; each figure goes into ``result`` and each failure into ``failed``. Returns the
    perceived particles' counter (None when the check ended before subscribing)."""
    # 1. the API as the user reaches it, at once
    ready = api.request("GET", "/readyz")
    result["readyz_at_healthy"] = None if ready is None else ready.status_code
    if ready is None or ready.status_code != 200:
        failed.append(f"/readyz right after healthy: {'no connection' if ready is None else ready.text}")
    refused = api.request("POST", "/goal", json={"shift": [0.01, 0.0, 0.0]})
    result["goal_without_token"] = None if refused is None else refused.status_code
    if result["goal_without_token"] != 401:
        failed.append(f"a goal without the token got {result['goal_without_token']}, not 401")

    # 2. particles on the host, through the router's published port, from the demo's layout
    particles = Particles(bus, keys.particles(args.scene))
    truth = Particles(bus, keys.particles_truth(args.scene))
    bus.query(keys.sim_control(args.scene), SimControl(command="reset", seed=0, state="demo"), SimStatus,
              timeout=20.0)
    t_reset = time.monotonic()
    first = first_truth = None
    while first is None and time.monotonic() - t_reset < args.particles_timeout:
        time.sleep(0.1)
        if min(particles.newest_at, truth.newest_at) >= t_reset + 1.0:  # 1 s after the reset: settled
            first, first_truth = particles.get(), truth.get()
    if first is None:
        failed.append(f"no particle snapshot on {keys.particles(args.scene)} (perceived and truth) within "
                      f"{args.particles_timeout:g} s of the reset")
        return particles
    rigid = rigid_id(first_truth)
    box0 = box_points(first_truth, rigid)[:, :2].mean(0)
    tool0 = np.asarray(first_truth.ee_points)[:, :2].mean(0)
    heading = (box0 - tool0) / max(float(np.linalg.norm(box0 - tool0)), 1e-9)
    goal_xy = box0 + args.push * heading
    # not turned: the box's yaw now, measured as the planner measures a pose goal's (as `pf demo` sets it)
    yaw = float(footprint_yaw(torch.from_numpy(box_points(first_truth, rigid))))

    # 3. a goal with the token; commands sent and applied; the box moves along the push
    body = {"object_id": BOX_ID, "pose": [float(goal_xy[0]), float(goal_xy[1]), yaw], "tolerance": args.tolerance,
            "name": "smoke-push", "start": True}
    sent = api.request("POST", "/goal", json=body, headers={"Authorization": f"Bearer {args.token}"})
    result["goal_with_token"] = None if sent is None else sent.status_code
    if sent is None or sent.status_code != 200 or sent.json().get("state") != "planning":
        failed.append("the goal was not accepted: " + ("no connection" if sent is None else
                                                       f"{sent.status_code} {sent.text[:200]}"))
        return particles
    print(f"smoke: goal sent: push the box {args.push * 100:.1f} cm towards "
          f"({heading[0]:+.2f}, {heading[1]:+.2f}) from ({box0[0]:.3f}, {box0[1]:.3f}) m", flush=True)
    t_goal = time.monotonic()
    moved = commands = applied = 0
    states: dict[str, int] = {}
    last_print = 0.0
    while time.monotonic() - t_goal < args.budget:
        time.sleep(1.0)
        status = api.request("GET", "/status")
        status = status.json() if status is not None and status.status_code == 200 else {}
        states[status.get("state", "?")] = states.get(status.get("state", "?"), 0) + 1
        planner, bridge = stats_of(bus, "planner"), stats_of(bus, "robot_bridge")
        commands = planner.counters.get("commands_sent", 0) if planner is not None else commands
        applied = bridge.counters.get("accepted", 0) if bridge is not None else applied
        box = box_points(truth.get(), rigid)[:, :2].mean(0)
        moved = float(np.dot(box - box0, heading))
        now = time.monotonic() - t_goal
        if now - last_print >= 5.0:
            last_print = now
            latency = status.get("step_latency_s")
            print(f"smoke: +{now:5.1f} s  planner {status.get('state', '?'):<8} step {status.get('iteration', 0):3d}  "
                  f"step latency {'-' if latency is None else f'{latency:.2f} s'}  commands sent {commands}  "
                  f"applied {applied}  box moved {moved * 100:+.1f} cm", flush=True)
        if commands >= args.min_commands and applied >= args.min_commands and moved >= args.min_move:
            break
    result.update(time_to_move_s=round(time.monotonic() - t_goal, 1), commands_sent=commands,
                  commands_applied=applied, box_moved_m=round(moved, 4), planner_states=states,
                  step_latency_s=status.get("step_latency_s"), snapshot_age_s=status.get("snapshot_age_s"),
                  planner_counters=status.get("counters", {}))
    if commands < args.min_commands or applied < args.min_commands:
        failed.append(f"{commands} commands sent and {applied} applied in {args.budget:g} s (need {args.min_commands})")
    if moved < args.min_move:
        failed.append(f"the box moved {moved * 100:.1f} cm along the push in {args.budget:g} s "
                      f"(need {args.min_move * 100:.1f} cm)")
    return particles


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="deploy/smoke_check.py", description=__doc__.split("\n\n")[0])
    parser.add_argument("--token", required=True, help="the planner API's token (PF_API_TOKEN)")
    parser.add_argument("--credentials", default=".pf/credentials", help="the credentials folder of the system")
    parser.add_argument("--bus-port", type=int, default=7447, help="the router's published port on 127.0.0.1")
    parser.add_argument("--api-port", type=int, default=8700, help="the planner API's published port on 127.0.0.1")
    parser.add_argument("--scene", default="demo")
    parser.add_argument("--push", type=float, default=0.07, help="how far the goal pushes the box (m)")
    parser.add_argument("--tolerance", type=float, default=0.005,
                        help="the goal's tolerance (m): tight, so the planner is still planning when the check ends")
    parser.add_argument("--min-move", type=float, default=0.02,
                        help="how far the box must move along the push (m; by the simulator's truth, which has no noise)")
    parser.add_argument("--min-commands", type=int, default=3, help="commands the planner must send and the bridge apply")
    parser.add_argument("--budget", type=float, default=110.0,
                        help="seconds from the goal for all of that (the planner gives up after its --timeout, 120 s)")
    parser.add_argument("--particles-timeout", type=float, default=30.0, help="seconds to wait for the first snapshot")
    args = parser.parse_args(argv)
    if not (0 < args.min_move <= args.push) or not math.isfinite(args.budget) or args.budget <= 0:
        parser.error("need 0 < --min-move <= --push and --budget > 0")
    return run(args)


if __name__ == "__main__":
    sys.exit(main())

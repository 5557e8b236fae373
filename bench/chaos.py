"""Chaos benchmark: the closed loop under `pf up` while services are killed with SIGKILL.

    python bench/chaos.py [--kills 30] [--attacks 0] [--flood 300] [--seed 0] [--truth-particles]
                          [--gap 3 8] [--recover-timeout 90] [--first-plan-timeout 120] [--max-seconds 0]

Runs the whole system (`running_system`, the processes `pf up` runs, its model included, logged in
and behind the access control), gives the planner box goals one after the other, waits for its first
plan (``--first-plan-timeout``: a system that never plans cannot show that it still plans after a kill
or an attack, so the run stops there and says why), and every ``--gap`` seconds
(uniform) kills one process, drawn at random from the router, sim, perception (unless
``--truth-particles``), world model, planner and bridge, with SIGKILL (no clean-up runs). The
launcher's supervisor restarts it. Meanwhile the benchmark, logged in as the operator, watches:

- **recovered**: the killed process runs again (a new pid), its liveliness token is back, and the
  planner's `/readyz` answers 200 (world model answering, bridge state and snapshot fresh); the
  time from the kill to then is the recovery time. Not within ``--recover-timeout``: not recovered.
- **commands from a stale snapshot**: every Plan the planner publishes after sending a command (state
  planning or holding) names the snapshot it was computed from (``snapshot_seq``; the goal's last plan,
  published again as the goal ends, reached or failed, is no command and is counted apart); its age is
  the plan's stamp less that snapshot's stamp (both from their senders' clocks, one host here), an
  upper bound on the age at sending (the plan is published after the bridge's ack). Over the
  planner's bound (``--snapshot-max-age`` of `pf up`) plus ``--slack``, it counts.
- **fence breaches**: robot states whose tool position is outside the bridge's fence by more than
  1 mm (states of an arm the bridge cannot reach, ``connected`` false, carry no pose: counted apart).
- **data lost**: goals the planner no longer holds after a kill (its goal lives in memory: a killed
  planner loses it, and the benchmark sends it again), worlds the simulator rebuilt (a killed
  simulator starts its world over: the goal is drawn again), and kills after which no plan followed.
- **why no plan**: where no plan followed, the planner's own account (`/status`: its state and
  reason, the step latency; `/readyz`'s reasons). A planning step longer than the snapshot bound
  (``--snapshot-max-age`` of `pf up`, 2 s) can never send: every plan is dropped as stale
  (``stale_plan_dropped``, readiness ``planning_too_slow``): what other work that leaves the
  planner too small a share of the CPU does. The step latencies sampled from `/status` and the plans
  dropped are printed at the end.

``--attacks N`` adds N rounds of each of issue 40's attacks, shuffled among the kills, each followed by
the check that the planner still publishes plans (within 15 s):

- **rollout**: the three-query attack on the world model: one rollout that keeps the model busy
  (inside its ``--max-work``), one with no timeout, one with a 0.1 s timeout behind it (which used to
  kill the model's worker while it kept its liveliness token), then at once a small rollout, while the
  large one still computes. Survived: the small rollout is answered within 10 s of the attack (issue
  40's bar; its time is the figure) and `/readyz` is 200 again within ``--recover-timeout``.
- **impostor**: a ``viewer`` login declares liveliness tokens of every service (``pf/alive/<s>/impostor``).
  Survived: none of them reaches the benchmark's operator session (the router drops them).
- **flood**: ``--flood`` idle TCP connections to the router that never log in, then a ``viewer`` login.
  Survived: the login succeeds within 10 s (its time is the figure).
- **api**: ``POST /stop`` without a token, ``POST /goal`` from ``Origin: http://evil.example`` and
  ``POST /stop`` with ``Host: evil.example`` (both with the token). Survived: all three refused.

Prints a line per kill, then a table of recovery times per service (median, max) and the totals.
Exits 1 when a kill was not recovered or an attack not survived, no plan followed a kill or an
attack, a command came from a stale snapshot or the arm left the fence; 2 when the planner sent no
first plan.
"""

from __future__ import annotations

import argparse
import collections
import contextlib
import dataclasses
import math
import os
import random
import signal
import statistics
import sys
import threading
import time
from pathlib import Path

import httpx
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from services.common import keys  # noqa: E402
from services.common.bus import Bus, BusError  # noqa: E402
from services.common.endpoint import credentials_path, running_endpoint  # noqa: E402
from services.common.settings import ServiceSettings  # noqa: E402
from services.common.messages import (ParticleSnapshot, Plan, PlannerState, RobotState, RolloutReply,  # noqa: E402
                                      RolloutRequest, SimControl, SimStatus)
from services.launcher.demo import DemoOptions, box_demo_goal  # noqa: E402
from services.launcher.system import PLANNER_CPU_FLAGS, SERVICE_OF_COMMAND, SystemOptions, default_model  # noqa: E402
from services.launcher.up import api_headers, free_port, running_system  # noqa: E402
from services.robot_bridge.settings import BridgeSettings  # noqa: E402

ARM = "left"


#: the planner's states in which it publishes a plan whose first action it has just sent (``Controller._record``);
#: as a goal ends (reached, failed) it publishes that goal's last plan again, stamped then, with no command
COMMAND_STATES = (PlannerState.PLANNING.value, PlannerState.HOLDING.value)


class Watch:
    """What the benchmark sees on the bus: snapshot arrivals, plans and their snapshot's age,
    robot states outside the fence."""

    def __init__(self, bound: float, slack: float, fence_lo: np.ndarray, fence_hi: np.ndarray) -> None:
        self.bound, self.slack = bound, slack
        self.lo, self.hi = fence_lo - 1e-3, fence_hi + 1e-3
        self.lock = threading.Lock()
        self.arrived: collections.OrderedDict[int, float] = collections.OrderedDict()  # seq -> stamp
        self.plans = 0
        self.goal_end_repeats = 0
        self.stale: list[float] = []
        self.unknown_snapshot = 0
        self.ages: list[float] = []
        self.states = 0
        self.breaches = 0
        self.unreachable = 0
        self.breach_examples: list[str] = []
        self.max_x = -math.inf

    def on_snapshot(self, snap: ParticleSnapshot, key: str) -> None:
        with self.lock:
            self.arrived[int(snap.seq)] = float(snap.stamp)  # the sender's clock: this host's
            while len(self.arrived) > 5000:
                self.arrived.popitem(last=False)

    def on_plan(self, plan: Plan, key: str) -> None:
        with self.lock:
            if plan.state not in COMMAND_STATES:  # the last plan again as its goal ends: no command went out
                self.goal_end_repeats += 1
                return
            self.plans += 1
            t = self.arrived.get(int(plan.snapshot_seq))
            if t is None:
                self.unknown_snapshot += 1
                return
            age = float(plan.stamp) - t  # both stamped by their senders on this host
            self.ages.append(age)
            if age > self.bound + self.slack:
                self.stale.append(age)

    def on_state(self, state: RobotState, key: str) -> None:
        p = np.asarray(state.ee_pose[:3], dtype=np.float64)
        with self.lock:
            self.states += 1
            if not state.connected:  # the bridge cannot reach the arm: its pose field holds no position
                self.unreachable += 1
                return
            self.max_x = max(self.max_x, float(p[0]))
            if bool(np.any(p < self.lo) or np.any(p > self.hi)):
                self.breaches += 1
                if len(self.breach_examples) < 5:
                    self.breach_examples.append(f"{np.round(p, 4).tolist()} connected={state.connected} "
                                                f"mode={state.mode!r}")


class PlannerView:
    """The planner as its HTTP API tells it: state, readiness and, for a run without plans, why.

    Every `/status` read keeps its step latency and the growth of the planner's ``stale_plan_dropped``
    counter (which starts over when the planner is restarted)."""

    def __init__(self, api: httpx.Client) -> None:
        self.api = api
        self.latencies: list[float] = []
        self.stale_dropped = 0
        self._last_dropped = 0

    def status(self) -> dict:
        try:
            status = self.api.get("/status").json()
        except (httpx.HTTPError, ValueError):
            return {"state": "unreachable"}
        if status.get("step_latency_s") is not None:
            self.latencies.append(float(status["step_latency_s"]))
        dropped = int(status.get("counters", {}).get("stale_plan_dropped", 0))
        self.stale_dropped += dropped - self._last_dropped if dropped >= self._last_dropped else dropped
        self._last_dropped = dropped
        return status

    def state(self) -> str:
        return self.status().get("state", "?")

    def readiness(self) -> tuple[bool, list[str]]:
        """(``/readyz`` answered 200, its reason codes)."""
        try:
            resp = self.api.get("/readyz")
            return resp.status_code == 200, [r.get("code", "?") for r in resp.json().get("reasons", [])]
        except (httpx.HTTPError, ValueError):
            return False, ["unreachable"]

    def ready(self) -> bool:
        return self.readiness()[0]

    def why(self) -> str:
        """The planner's own account of not planning: its state and reason, its step latency, `/readyz`'s codes."""
        status = self.status()
        latency = status.get("step_latency_s")
        counters = status.get("counters", {})
        _, codes = self.readiness()
        return (f"planner {status.get('state', '?')}: {status.get('reason', '')}"
                + f"; {counters.get('plans', 0)} plans computed, {counters.get('stale_plan_dropped', 0)} dropped as stale"
                + (f"; step {latency:.2f} s" if latency is not None else "; no step timed yet")
                + f"; readyz {', '.join(codes) or 'ready'}")


class Lag:
    """How late the benchmark's own process runs: a thread that sleeps 0.1 s at a time and keeps how
    much longer each sleep took. The benchmark's times (recoveries, logins, rollouts) include this
    delay; on a loaded machine, and at a low priority, it can be seconds."""

    def __init__(self, period: float = 0.1) -> None:
        self.period = period
        self.delays: list[float] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="lag", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            t0 = time.monotonic()
            time.sleep(self.period)
            self.delays.append(time.monotonic() - t0 - self.period)

    def stop(self) -> str:
        self._stop.set()
        self._thread.join()
        d = sorted(self.delays)
        if not d:
            return "not measured"
        return f"median {statistics.median(d):.3f} s, 99th percentile {d[int(0.99 * (len(d) - 1))]:.2f} s, max {d[-1]:.2f} s"


def bound_of_planner() -> float:
    flags = list(PLANNER_CPU_FLAGS)
    return float(flags[flags.index("--snapshot-max-age") + 1])


def service_name(spec_argv: list[str]) -> str:
    """The liveliness service of a supervisor spec ("router" for the router)."""
    cmd = spec_argv[spec_argv.index("services.cli") + 1]
    return "router" if cmd == "bus" else SERVICE_OF_COMMAND[cmd]


def three_query_attack(bus, model: str, snap: ParticleSnapshot, timeout: float) -> tuple[float | None, str]:
    """Issue 40's attack on the world model, then a small rollout sent at once, while the large query still
    computes. Returns (the seconds from the attack made, its three queries sent and the third given up, until
    the small rollout is answered, None: not within ``timeout``; what became of the large query). The
    operator may query rollouts, so the benchmark's own login suffices."""
    key = keys.worldmodel_rollout(model)
    rng = np.random.default_rng(0)

    def ask(b: int, h: int, wait: float, give_up: float | None = None):
        actions = (rng.standard_normal((b, h, 3)) * 0.005).astype(np.float32)
        return bus.ask(key, RolloutRequest(state=snap, actions=actions, return_="final", timeout=give_up),
                       RolloutReply, timeout=wait)

    n = len(snap.points)
    sent = time.monotonic()
    busy = ask(max(1, min(64, 190_000 // (20 * n))), 20, 120.0)  # inside the default --max-work of 200,000
    time.sleep(0.2)
    waiting = ask(2, 3, 60.0)
    gone = ask(2, 3, 0.1, give_up=0.1)
    with contextlib.suppress(BusError):
        gone.result()
    t0 = time.monotonic()  # the attack is made: the large query computes, the one without a timeout waits
    answered = None
    while answered is None and time.monotonic() - t0 < timeout:
        try:
            ask(1, 2, 10.0).result()
            answered = time.monotonic() - t0
        except BusError:
            time.sleep(0.2)
    with contextlib.suppress(BusError):
        waiting.result()
    try:
        busy.result()
        large = f"the large one answered {time.monotonic() - sent:.1f} s after it was sent"
    except BusError as exc:
        large = f"the large one failed: {exc}"
    return answered, large


#: the services whose liveliness tokens the impostor declares
IMPERSONATED = ("sim", "perception", "worldmodel", "planner", "robot_bridge")
#: issue 40's attacks (``--attacks``), as their rows are named
ATTACKS = ("attack-rollout", "attack-impostor", "attack-flood", "attack-api")
LOGIN_BOUND_S = 10.0
#: issue 40's bar: a small rollout answered within this many seconds of the three-query attack
ROLLOUT_BOUND_S = 10.0


def viewer_settings(endpoint: str, credentials: str) -> ServiceSettings:
    return ServiceSettings(mode="client", connect=[endpoint], credentials=credentials, identity="viewer",
                           router_timeout=LOGIN_BOUND_S)


def impostor_attack(bus, endpoint: str, credentials: str) -> list[str]:
    """A viewer declares every service's token; returns those the operator's session sees (none: refused)."""
    with Bus.open(viewer_settings(endpoint, credentials), "tool") as fake:
        tokens = [fake.session.liveliness().declare_token(keys.alive(s, "impostor")) for s in IMPERSONATED]
        time.sleep(1.5)
        seen = [k for k in bus.alive() if k.endswith("/impostor")]
        for token in tokens:
            token.undeclare()
    return seen


def flood_attack(endpoint: str, credentials: str, n: int) -> float | None:
    """Seconds a viewer login takes while ``n`` idle connections hold the router (None: refused or over 10 s)."""
    import socket

    host, port = endpoint.split("/", 1)[1].rsplit(":", 1)
    socks = []
    try:
        for _ in range(n):
            try:
                socks.append(socket.create_connection((host, int(port)), timeout=2.0))
            except OSError:
                break
        time.sleep(1.0)
        t0 = time.monotonic()
        try:
            with Bus.open(viewer_settings(endpoint, credentials), "tool"):
                took = time.monotonic() - t0
        except ConnectionError:
            return None
        return took if took < LOGIN_BOUND_S else None
    finally:
        for sock in socks:
            sock.close()


def api_attack(base_url: str, headers: dict[str, str]) -> list[int]:
    """The statuses of the three refused requests (tokenless, foreign Origin, foreign Host)."""
    with httpx.Client(base_url=base_url, timeout=5.0) as client:
        return [client.post("/stop").status_code,
                client.post("/goal", json={"shift": [0.01, 0, 0]}, headers={**headers, "Origin": "http://evil.example"}
                            ).status_code,
                client.post("/stop", headers={**headers, "Host": "evil.example"}).status_code]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--kills", type=int, default=30, help="processes to kill (default 30)")
    ap.add_argument("--attacks", type=int, default=0,
                    help="rounds of the three-query attack on the world model, among the kills (default 0)")
    ap.add_argument("--flood", type=int, default=300, help="idle connections of the flood attack (default 300)")
    ap.add_argument("--seed", type=int, default=0, help="seed of the kill schedule and the goals")
    ap.add_argument("--gap", type=float, nargs=2, default=(3.0, 8.0), metavar=("LO", "HI"),
                    help="seconds between a recovery and the next kill, uniform (default 3 8)")
    ap.add_argument("--recover-timeout", type=float, default=90.0, help="seconds a recovery may take (default 90)")
    ap.add_argument("--max-seconds", type=float, default=0.0,
                    help="start no event after this many seconds of events; the summary covers those done (0: no limit)")
    ap.add_argument("--first-plan-timeout", type=float, default=120.0,
                    help="seconds the planner may take to publish its first plan before any kill or attack (default 120)")
    ap.add_argument("--slack", type=float, default=0.3,
                    help="transport allowance on the snapshot bound, seconds (default 0.3)")
    ap.add_argument("--truth-particles", action="store_true", help="no perception: the simulator publishes particles")
    ap.add_argument("--log", default="reports/chaos/services.log", help="the services' log (default reports/chaos/)")
    args = ap.parse_args()
    rng = random.Random(args.seed)
    opts = SystemOptions(task="box_pushing", model=default_model("box_pushing"), truth_particles=args.truth_particles,
                         api_port=free_port(), seed=args.seed)
    fence = BridgeSettings(arm=ARM)
    watch = Watch(bound_of_planner(), args.slack, np.array(fence.fence_min), np.array(fence.fence_max))
    Path(args.log).parent.mkdir(parents=True, exist_ok=True)
    rows: list[dict] = []
    goals_sent = goals_lost = worlds_reset = no_plan_after = 0
    lag = Lag()
    with open(args.log, "w") as log_file, running_system(opts, 180.0, out=log_file,
                                                         progress=lambda s: print(s, flush=True)) as (sup, bus, ready):
        if not ready:
            print(f"chaos: the system did not come up; see {args.log}")
            return 1
        bus.subscribe(keys.particles(opts.scene), ParticleSnapshot, watch.on_snapshot)
        bus.subscribe(keys.planner_plan(opts.scene), Plan, watch.on_plan)
        bus.subscribe(keys.robot_state(ARM), RobotState, watch.on_state)
        truth = bus.subscribe_latest(keys.particles_truth(opts.scene), ParticleSnapshot)
        api = httpx.Client(base_url=f"http://127.0.0.1:{opts.api_port}", timeout=3.0, headers=api_headers(opts))
        planner = PlannerView(api)
        names = {spec.name: service_name(spec.argv) for spec in sup.specs()}
        goal_n = 0
        goals_refused: collections.Counter[int] = collections.Counter()

        def send_goal(reset: bool) -> bool:
            nonlocal goal_n, goals_sent
            try:
                if reset:
                    bus.query(keys.sim_control(opts.scene), SimControl(command="reset", seed=args.seed + goal_n),
                              SimStatus, timeout=20.0)
                    time.sleep(0.5)
                snap = truth.wait(10.0)
                if snap is None:
                    return False
                goal = box_demo_goal(DemoOptions(system=dataclasses.replace(opts, seed=args.seed + goal_n),
                                                 goal="random"), snap)
                goal_n += 1
                resp = api.post("/goal", json={**goal.body, "start": True})
                goals_sent += 1
                if resp.status_code >= 400:  # refused: say so, or a planner left idle reads as a slow one
                    goals_refused[resp.status_code] += 1
                    if goals_refused[resp.status_code] == 1:
                        print(f"chaos: the planner refused a goal: {resp.status_code} {resp.text[:200]}", flush=True)
                return resp.status_code < 400
            except Exception as exc:  # the planner or the sim may be the one just killed
                print(f"chaos: sending a goal failed: {exc!r}")
                return False

        send_goal(reset=True)
        events = ["kill"] * args.kills + list(ATTACKS) * args.attacks
        rng.shuffle(events)
        endpoint, credentials = running_endpoint(opts.credentials), str(credentials_path(opts.credentials))

        def plans_follow(plans_before: int, within: float = 15.0) -> str:
            """Empty when a plan follows within ``within`` seconds, else why not (the planner's account)."""
            t_plan = time.monotonic() + within
            while watch.plans == plans_before and time.monotonic() < t_plan:
                if planner.state() in ("reached", "failed", "idle", "stopped"):
                    send_goal(reset=True)
                time.sleep(0.3)
            return "" if watch.plans > plans_before else f"no plan within {within:g} s: {planner.why()}"

        # the events test that the system still plans afterwards: it must plan before them
        no_first = plans_follow(0, args.first_plan_timeout)
        if no_first:
            print(f"chaos: {no_first} (before any kill or attack; load average {os.getloadavg()[0]:.1f} on "
                  f"{os.cpu_count()} CPUs); nothing measured")
            return 2
        latency = planner.status().get("step_latency_s")
        print(f"first plan seen; planning step {latency if latency is None else f'{latency:.2f} s'} "
              f"(load average {os.getloadavg()[0]:.1f})", flush=True)
        t_events = time.monotonic()
        for i, event in enumerate(events):
            if args.max_seconds and time.monotonic() - t_events > args.max_seconds:
                print(f"chaos: --max-seconds {args.max_seconds:g} reached: {i} of {len(events)} events done", flush=True)
                break
            t_gap = time.monotonic() + rng.uniform(*args.gap)
            while time.monotonic() < t_gap:
                if planner.state() in ("reached", "failed", "idle", "stopped"):
                    send_goal(reset=True)
                time.sleep(0.5)
            if event in ATTACKS:
                plans_before = watch.plans
                if event == "attack-rollout":
                    snap = truth.wait(10.0)
                    answered, large = (three_query_attack(bus, opts.model_name, snap, args.recover_timeout) if snap
                                       else (None, "no snapshot to attack with"))
                    t_ready = time.monotonic()
                    ready, codes = planner.readiness()
                    while answered is not None and not ready and time.monotonic() - t_ready < args.recover_timeout:
                        time.sleep(0.2)
                        ready, codes = planner.readiness()
                    what = (f"answered a small rollout {answered:5.1f} s into the attack ({large})"
                            if answered is not None else
                            f"NO rollout answered within {args.recover_timeout:.0f} s ({large})")
                    if answered is not None and answered >= ROLLOUT_BOUND_S:
                        what += f": over the {ROLLOUT_BOUND_S:g} s bar"
                        answered = None
                    elif answered is not None and not ready:
                        what += f"; /readyz not 200 within {args.recover_timeout:.0f} s ({', '.join(codes)})"
                        answered = None
                elif event == "attack-impostor":
                    seen = impostor_attack(bus, endpoint, credentials)
                    answered = None if seen else 0.0
                    what = f"impostor tokens seen: {seen or 'none'}"
                elif event == "attack-flood":
                    answered = flood_attack(endpoint, credentials, args.flood)
                    what = (f"a viewer logged in {answered:5.2f} s into a flood of {args.flood}" if answered is not None
                            else f"NO viewer login within {LOGIN_BOUND_S:.0f} s during a flood of {args.flood}")
                else:
                    codes = api_attack(f"http://127.0.0.1:{opts.api_port}", api_headers(opts))
                    answered = 0.0 if all(c in (400, 401, 403) for c in codes) else None
                    what = f"tokenless, foreign Origin, foreign Host answered {codes}"
                lost = plans_follow(plans_before)
                no_plan_after += bool(lost)
                rows.append({"name": event, "recovered": answered, "lost": lost})
                print(f"event {i + 1:3d}/{len(events)}: {event:<16} {what}" + (f"  ({lost})" if lost else ""),
                      flush=True)
                continue
            pids = sup.pids()
            candidates = [n for n, pid in pids.items() if pid]
            name = rng.choice(candidates)
            old = pids[name]
            plans_before = watch.plans
            os.kill(old, signal.SIGKILL)
            t_kill = time.monotonic()
            recovered = None
            back, token, codes = False, False, ["unchecked"]
            while time.monotonic() - t_kill < args.recover_timeout:
                pid = sup.pids().get(name)
                back = bool(pid and pid != old)
                if back:
                    token = names[name] == "router" or any(f"/alive/{names[name]}/" in t for t in bus.alive())
                    ready, codes = planner.readiness()
                    if token and ready:
                        recovered = time.monotonic() - t_kill
                        break
                time.sleep(0.2)
            lost = ""
            if recovered is None:  # which of the three conditions failed
                lost = ("process not restarted" if not back else "no liveliness token" if not token
                        else f"/readyz: {', '.join(codes)}")
            if recovered is not None:
                state = planner.state()
                if name == "sim":
                    worlds_reset += 1
                    lost = "world rebuilt: new goal"
                    send_goal(reset=True)
                elif state in ("idle", "unreachable") or name == "planner":
                    goals_lost += 1
                    lost = "goal lost: sent again"
                    send_goal(reset=False)
                no_plan = plans_follow(plans_before)
                if no_plan:
                    no_plan_after += 1
                    lost = (lost + "; " if lost else "") + no_plan
            rows.append({"name": name, "recovered": recovered, "lost": lost})
            print(f"event {i + 1:3d}/{len(events)}: kill {name:<12} " + (f"recovered in {recovered:5.1f} s" if recovered
                  is not None else f"NOT recovered within {args.recover_timeout:.0f} s") + (f"  ({lost})" if lost
                  else ""), flush=True)
        restarts = sup.restarts()
    ok = [r for r in rows if r["recovered"] is not None]
    print()
    kills_done = sum(r["name"] not in ATTACKS for r in rows)
    print(f"chaos: {kills_done} kills (of {args.kills}) and {len(rows) - kills_done} attacks (of {args.attacks} rounds of "
          f"{len(ATTACKS)}) over {len({r['name'] for r in rows})} services and attacks, box_pushing, "
          f"{'truth particles' if args.truth_particles else 'perception on'}, seed {args.seed}")
    print("| service (or attack) | kills (or rounds) | recovered (survived) | recovery s (median) | recovery s (max) |")
    print("|---|---|---|---|---|")
    for name in sorted({r["name"] for r in rows}):
        mine = [r for r in rows if r["name"] == name]
        times = [r["recovered"] for r in mine if r["recovered"] is not None]
        med = f"{statistics.median(times):.1f}" if times else "-"
        mx = f"{max(times):.1f}" if times else "-"
        print(f"| {name} | {len(mine)} | {len(times)}/{len(mine)} | {med} | {mx} |")
    with watch.lock:
        ages = sorted(watch.ages)
        print(f"recovered: {len(ok)}/{len(rows)} ({100 * len(ok) / max(1, len(rows)):.0f} %)")
        print(f"plans seen: {watch.plans}; snapshot age at the plan: median {statistics.median(ages):.2f} s, "
              f"max {ages[-1]:.2f} s (bound {watch.bound:g} s + {watch.slack:g} s slack)" if ages else
              f"plans seen: {watch.plans}")
        print(f"commands from a stale snapshot: {len(watch.stale)}"
              + (f" (ages {', '.join(f'{a:.2f}' for a in watch.stale[:10])} s)" if watch.stale else ""))
        print(f"plans naming a snapshot not seen here: {watch.unknown_snapshot} (their age not checked); a goal's last "
              f"plan repeated as it ended, no command: {watch.goal_end_repeats} (not counted above)")
        print(f"robot states: {watch.states} ({watch.unreachable} while the bridge could not reach the arm, "
              f"no pose); fence breaches: {watch.breaches} (max x {watch.max_x:.3f} m, "
              f"fence x <= {fence.fence_max[0]:.2f} m)")
        for example in watch.breach_examples:
            print(f"  breach: tool at {example}")
    print(f"data lost: goals the planner lost {goals_lost} (sent again), worlds the simulator rebuilt "
          f"{worlds_reset}, kills or attacks with no plan after them {no_plan_after}; goals sent {goals_sent}"
          + (f" (refused: {dict(goals_refused)})" if goals_refused else ""))
    lat = sorted(planner.latencies)
    print(f"planning step (the planner's /status, {len(lat)} reads): "
          + (f"median {statistics.median(lat):.2f} s, max {lat[-1]:.2f} s" if lat else "none")
          + f"; plans dropped as stale (their snapshot past {watch.bound:g} s when planned): {planner.stale_dropped}")
    print(f"supervisor restarts: {restarts}")
    print(f"the benchmark's own scheduling delay (a 0.1 s sleep's overshoot; in every time above): {lag.stop()}; "
          f"load average {os.getloadavg()[0]:.1f} at the end on {os.cpu_count()} CPUs")
    bad = len(ok) < len(rows) or no_plan_after or watch.stale or watch.breaches
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())

"""Replan rate with one and two world-model replicas behind one model key, and a replica killed mid-run.

    python bench/replicas.py [--checkpoint models/box_pushing/particleformer-cpu/model.pt] [--particles 150]
                             [--settings 32x5 128x5] [--plans 30] [--torch-threads 1]
                             [--rollout-return trajectory|final|cost] [--skip-kill]

Topology as `pf up`: a Zenoh router on loopback (in this process), `pf worldmodel` replicas as client
subprocesses (``--torch-threads`` each, `pf up` gives 1), and the planner's MPPI in this process with
``ZenohDynamics``. One plan = one ``MPPI.command`` (``iterations`` rounds of B samples plus the plan's own
evaluation), planned back to back; replan rate = plans / time spent planning, and the median plan time.

Part 1, per (B, H) setting, ``--plans`` plans of each configuration:

- ``1 replica``: measured first, with the second replica not yet started;
- ``2 replicas, one query``: ``--rollout-chunks 1``: Zenoh routes every query to one replica;
- ``2 replicas, spread``: ``--rollout-chunks 2``: each batch split in two, one half per replica, at once.

The last two alternate plan by plan, so the machine's load hits both alike; the ratio is spread over one
query on two replicas (same processes, same minutes).

Part 2: two replicas, spread, planning while one replica is SIGKILLed in the middle of a query (it is
frozen with SIGSTOP first, so a query is surely waiting on it): failed plans, retries, the longest plan.
"""

from __future__ import annotations

import argparse
import os
import signal
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from services.common import keys  # noqa: E402
from services.common.bus import Bus  # noqa: E402
from services.common.messages import ObjectInfo, ParticleSnapshot  # noqa: E402
from services.common.settings import ServiceSettings  # noqa: E402
from services.planner.costs import CostConfig, PlanningCost  # noqa: E402
from services.planner.dynamics import ZenohDynamics  # noqa: E402
from services.planner.mppi import MPPI, MPPIConfig  # noqa: E402
from services.planner.state import PlanState  # noqa: E402

MODEL = "bench"


def free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def box_state(n: int, material: int) -> PlanState:
    """A 10 cm box of ``n`` particles on the table and a 3-point tool beside it."""
    rng = np.random.default_rng(0)
    points = (rng.uniform(-0.05, 0.05, (n, 3)) * [1, 1, 0.4] + [0.4, 0.0, 0.02]).astype(np.float32)
    tool = np.array([[0.33, 0.0, 0.02], [0.33, 0.01, 0.02], [0.33, -0.01, 0.02]], np.float32)
    snap = ParticleSnapshot(seq=0, scene="bench", points=points, material=np.full(n, material, np.uint8),
                            object_id=np.zeros(n, np.uint16), objects=[ObjectInfo(id=0, name="box", material=material)],
                            ee_points=tool, ee_arm=np.zeros(3, np.uint8), source="replay")
    return PlanState.from_snapshot(snap)


def planner(dynamics: ZenohDynamics, state: PlanState, b: int, h: int, iterations: int) -> MPPI:
    """MPPI as `pf planner` runs it (planar pushes within +-2 cm per step) towards a 5 cm shift."""
    cost = PlanningCost(CostConfig(no_pass_materials=()), goal_points=state.points + torch.tensor([0.05, 0.0, 0.0]),
                        reference=state)
    if dynamics.remote_costs:
        dynamics.set_remote_task(cost.remote_task())
    config = MPPIConfig(horizon=h, num_samples=b, action_dim=3, iterations=iterations, noise_sigma=(0.01, 0.01, 1e-6),
                        action_low=(-0.02, -0.02, 0.0), action_high=(0.02, 0.02, 0.0))
    return MPPI(dynamics, cost, config)


def start_replica(ckpt: str, endpoint: str, name: str, threads: int) -> subprocess.Popen:
    env = {**os.environ, "OMP_NUM_THREADS": str(threads)}
    return subprocess.Popen([sys.executable, "-m", "services.cli", "worldmodel", "--model", f"{MODEL}={ckpt}",
                             "--mode", "client", "--connect", endpoint, "--instance", name, "--torch-threads",
                             str(threads), "--log-level", "WARNING", "--stats-period", "0"], cwd=REPO, env=env)


def wait_replicas(bus: Bus, n: int, timeout: float = 120.0) -> list[str]:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        found = bus.repliers(keys.worldmodel_info(MODEL))
        if len(found) >= n:
            return found
        time.sleep(0.3)
    raise TimeoutError(f"{n} replicas did not answer within {timeout:.0f} s")


def run_plans(mppis: list[MPPI], state: PlanState, plans: int) -> list[dict]:
    """``plans`` plans with each planner, alternating plan by plan: per planner, plans/s over the time it
    planned, the median plan time, failed plans."""
    times: list[list[float]] = [[] for _ in mppis]
    failed = [0] * len(mppis)
    for _ in range(plans):
        for i, mppi in enumerate(mppis):
            t = time.perf_counter()
            try:
                mppi.command(state)
            except Exception:
                failed[i] += 1
            times[i].append(time.perf_counter() - t)
    return [{"rate": plans / sum(t), "median": statistics.median(t), "failed": f} for t, f in zip(times, failed)]


def stop(procs) -> None:
    for proc in procs:
        if proc.poll() is None:
            proc.send_signal(signal.SIGCONT)
            proc.terminate()
    for proc in procs:
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5)


def part_rates(args, ckpt: str, state: PlanState) -> list[tuple]:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    procs = []
    rows = []
    router = ServiceSettings(mode="router", listen=[endpoint], multicast_scouting=False)
    client = ServiceSettings(mode="client", connect=[endpoint], multicast_scouting=False)
    try:
        with Bus.open(router, "router"), Bus.open(client, "bench") as bus:
            procs.append(start_replica(ckpt, endpoint, "bench-wm1", args.torch_threads))
            wait_replicas(bus, 1)
            make = {chunks: ZenohDynamics(bus, MODEL, args.rollout_return, timeout=60.0, chunks=chunks)
                    for chunks in (1, 2)}
            one: dict = {}
            for b, h in args.settings:
                mppi = planner(make[1], state, b, h, args.iterations)
                mppi.command(state)  # warm-up
                (one[(b, h)],) = run_plans([mppi], state, args.plans)
            procs.append(start_replica(ckpt, endpoint, "bench-wm2", args.torch_threads))
            wait_replicas(bus, 2)
            for b, h in args.settings:
                mppis = [planner(make[c], state, b, h, args.iterations) for c in (1, 2)]
                for m in mppis:
                    m.command(state)  # warm-up (and the replica list for the spread one)
                make[2].replicas.served.clear()
                plain, spread = run_plans(mppis, state, args.plans)
                rows.append((b, h, one[(b, h)], plain, spread, dict(make[2].replicas.served)))
    finally:
        stop(procs)
    return rows


def part_kill(args, ckpt: str, state: PlanState) -> dict:
    import threading

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = ServiceSettings(mode="router", listen=[endpoint], multicast_scouting=False)
    client = ServiceSettings(mode="client", connect=[endpoint], multicast_scouting=False)
    procs = [start_replica(ckpt, endpoint, f"bench-kill{i}", args.torch_threads) for i in (1, 2)]
    b, h = args.settings[0]
    try:
        with Bus.open(router, "router"), Bus.open(client, "bench") as bus:
            wait_replicas(bus, 2)
            dynamics = ZenohDynamics(bus, MODEL, args.rollout_return, timeout=20.0, chunks=2)
            mppi = planner(dynamics, state, b, h, args.iterations)
            mppi.command(state)
            times: list[float] = []
            failed = [0]
            done = threading.Event()

            def loop() -> None:
                while not done.is_set():
                    t = time.perf_counter()
                    try:
                        mppi.command(state)
                    except Exception:
                        failed[0] += 1
                    times.append(time.perf_counter() - t)

            thread = threading.Thread(target=loop, daemon=True)
            thread.start()
            while len(times) < args.plans:
                time.sleep(0.05)
            os.kill(procs[0].pid, signal.SIGSTOP)  # a query is now waiting on it ...
            time.sleep(0.5)
            procs[0].kill()  # ... and it dies in the middle of it
            at = len(times)
            while len(times) < at + args.plans:
                time.sleep(0.05)
            done.set()
            thread.join(60)
            before, after = times[:at], times[at + 1:]
            return {"plans": len(times), "failed": failed[0], "retries": bus.faults["rollout_retry"],
                    "killed_plan_s": times[at], "median_before": statistics.median(before),
                    "median_after": statistics.median(after), "b": b, "h": h}
    finally:
        stop(procs)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--checkpoint", default="models/box_pushing/particleformer-cpu/model.pt",
                        help="served checkpoint (default: the box_pushing model `pf up` plans with)")
    parser.add_argument("--particles", type=int, default=150, help="object particles N (box_pushing: 150)")
    parser.add_argument("--settings", nargs="*", default=[(32, 5), (128, 5)], metavar="BxH",
                        type=lambda v: tuple(int(x) for x in v.split("x")),
                        help="(samples, horizon) settings (default 32x5, `pf up`'s budget, and 128x5)")
    parser.add_argument("--iterations", type=int, default=1, help="MPPI refinement rounds (pf up: 1)")
    parser.add_argument("--plans", type=int, default=30, help="plans per configuration (and before/after the kill)")
    parser.add_argument("--torch-threads", type=int, default=1, help="torch threads per replica (pf up: 1)")
    parser.add_argument("--rollout-return", default="trajectory", choices=["trajectory", "final", "cost"])
    parser.add_argument("--skip-kill", action="store_true", help="no part 2")
    args = parser.parse_args()
    torch.set_num_threads(1)
    from services.worldmodel.checkpoint import load_world_model

    model = load_world_model(args.checkpoint)
    state = box_state(args.particles, int(model.materials[0]))
    ckpt = str(Path(args.checkpoint).resolve())
    load0 = os.getloadavg()
    rows = part_rates(args, ckpt, state)
    kill = None if args.skip_kill else part_kill(args, ckpt, state)
    load1 = os.getloadavg()
    print(f"\nReplan rate, {Path(args.checkpoint).parent.name} ({args.checkpoint}), N={args.particles}, "
          f"{args.iterations} iteration(s) + plan evaluation, return={args.rollout_return}, {args.torch_threads} torch "
          f"thread(s) per replica, planner in this process (1 thread); {os.cpu_count()} CPUs; load average "
          f"{load0[0]:.1f} before, {load1[0]:.1f} after")
    print(f"{args.plans} plans each (rate = plans / time planning; ms = median plan)")
    print(f"{'B':>5} {'H':>3} {'1 replica':>18} {'2 replicas, 1 query':>22} {'2 replicas, spread':>22} "
          f"{'spread / 1 query':>17}")
    for b, h, one, plain, spread, served in rows:
        def cell(run):
            return f"{run['rate']:6.2f}/s {run['median'] * 1e3:6.0f} ms"
        ratio = spread["rate"] / plain["rate"]
        failed = one["failed"] + plain["failed"] + spread["failed"]
        print(f"{b:>5} {h:>3} {cell(one):>18} {cell(plain):>22} {cell(spread):>22} {ratio:>16.2f}x"
              + (f"  ({failed} failed plans)" if failed else ""))
        parts = ", ".join(f"{z[:8]} {n}" for z, n in sorted(served.items()))
        print(f"{'':>9} spread parts served per replica: {parts}")
    if kill is not None:
        print(f"\nA replica SIGKILLed mid-query (B={kill['b']}, H={kill['h']}, spread over 2): {kill['plans']} plans, "
              f"{kill['failed']} failed, {kill['retries']} rollout retries; the plan it died in took "
              f"{kill['killed_plan_s']:.2f} s (0.5 s of it frozen); median plan {kill['median_before'] * 1e3:.0f} ms "
              f"before, {kill['median_after'] * 1e3:.0f} ms after (one replica left)")


if __name__ == "__main__":
    main()

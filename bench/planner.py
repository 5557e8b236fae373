"""Planner benchmark: MPPI step latency with the world model over Zenoh vs in process, and this
MPPI against pytorch-mppi on the same toy problem with the same sample budget.

    python bench/planner.py [--device cpu] [--threads 2] [--steps 3] [--iterations 2] [--skip-zenoh] [--skip-toy]
                            [--rollout-return trajectory|final|cost] [--settings 64x5x200 ...] [--rigid-points K]

Part 1 serves a ParticleFormer (the shipped models' size: d_model 64, 2 heads, 3 layers, ReLU; untrained weights,
which do not change the cost of a forward pass) with `pf worldmodel` in a subprocess and plans
with it over Zenoh (`return="trajectory"` by default, what `pf planner` uses by default), then with the same network
in this process, and again in process with the network's inference chunks off (the whole batch at once: the
baseline of ``StepModel.inference_chunk_tokens``), alternating the three. One planning step = one `MPPI.command`
with `iterations` refinement rounds of B samples plus the evaluation of the plan. Medians over `--steps` steps
after one warm-up; the transport share is measured directly from the service's reported compute time. The scene is a
granular pile of N particles; with ``--rigid-points K`` it is a rigid box of N particles and the
network has ``rigid_points = K`` (it steps K of them and moves the box by their rigid fit,
``services.worldmodel.rigid``), as a model trained with ``pf train --rigid-points K`` does.

Part 2 runs both planners in closed loop on `PushedDisc` (services/planner/toys.py): 60 steps,
3 seeds, horizon 10, the same number of sampled rollouts per control step, each planner at the
best of a small temperature sweep. Prints the final disc distance to the goal and time per step.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from services.common import keys  # noqa: E402
from services.common.bus import Bus  # noqa: E402
from services.common.machine import describe_cpu  # noqa: E402
from services.common.messages import ModelCard, ObjectInfo, ParticleSnapshot  # noqa: E402
from services.common.settings import ServiceSettings  # noqa: E402
from services.planner.costs import CostConfig, PlanningCost  # noqa: E402
from services.planner.dynamics import LocalDynamics, ZenohDynamics  # noqa: E402
from services.planner.mppi import MPPI, MPPIConfig  # noqa: E402
from services.planner.state import PlanState  # noqa: E402
from services.planner.toys import PushedDisc  # noqa: E402

SETTINGS = [(32, 5, 100), (64, 5, 200), (128, 5, 200)]  # (B, H, N)
ITERATIONS = 2


def free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def make_checkpoint(path: Path, rigid_points: int = 0) -> Path:
    from services.worldmodel.checkpoint import make_checkpoint as make, save_checkpoint
    from services.worldmodel.registry import build_network

    torch.manual_seed(0)
    from services.worldmodel.cli import PRESETS

    # the architecture of the shipped models (`pf train` preset cpu: width 64, 2 heads, 3 layers, ReLU)
    net = build_network("particleformer", {"materials": (1, 2), "action_dim": 3, **PRESETS["cpu"]["net"],
                                           "rigid_points": rigid_points})
    net.norm.set(pos_center=[0.0, 0.0, 0.0], pos_scale=0.2, motion_scale=0.01, delta_scale=0.005)
    return save_checkpoint(path, make(net, name="bench", kind="particleformer", arch="particleformer"))


def scene(n: int, rigid: bool = False) -> PlanState:
    """N particles of a granular pile (material 2), or of a rigid box (material 1) with ``rigid``."""
    rng = np.random.default_rng(0)
    points = (rng.uniform(-0.1, 0.1, (n, 3)) * [1, 1, 0.1]).astype(np.float32)
    tool = np.array([[-0.15, 0.0, 0.01], [-0.15, 0.01, 0.01], [-0.15, -0.01, 0.01]], np.float32)
    code, name = (1, "box") if rigid else (2, "pile")
    snap = ParticleSnapshot(seq=0, scene="bench", points=points, material=np.full(n, code, np.uint8),
                            object_id=np.zeros(n, np.uint16), objects=[ObjectInfo(id=0, name=name, material=code)],
                            ee_points=tool, ee_arm=np.zeros(3, np.uint8), source="replay")
    return PlanState.from_snapshot(snap)


class Timed:
    """Wraps a dynamics callable; accumulates wall time and (remote) server compute time."""

    def __init__(self, dynamics) -> None:
        self.dynamics, self.wall, self.server = dynamics, 0.0, 0.0

    def __call__(self, state, actions):
        t0 = time.perf_counter()
        out = self.dynamics(state, actions)
        self.wall += time.perf_counter() - t0
        self.server += getattr(self.dynamics, "last_compute_s", 0.0)
        return out


def make_planner(dynamics, state: PlanState, b: int, h: int) -> MPPI:
    goal = state.points + torch.tensor([0.05, 0.0, 0.0])
    cost = PlanningCost(CostConfig(no_pass_materials=()), goal_points=goal, reference=state)
    config = MPPIConfig(horizon=h, num_samples=b, action_dim=3, iterations=ITERATIONS,
                        noise_sigma=(0.01, 0.01, 1e-6), action_low=(-0.02, -0.02, 0.0), action_high=(0.02, 0.02, 0.0))
    return MPPI(dynamics, cost, config)


def interleaved_latency(local, remote, state: PlanState, b: int, h: int, steps: int, one_chunk=None) -> dict:
    """Alternate in-process and Zenoh planning steps (so machine load hits both alike); with ``one_chunk``
    (in-process dynamics whose network rolls the whole batch out at once) a third column, the baseline of
    the inference chunks."""
    runs = {"local": (Timed(local), []), "remote": (Timed(remote), [])}
    if one_chunk is not None:
        runs["one_chunk"] = (Timed(one_chunk), [])
    planners = {k: make_planner(t, state, b, h) for k, (t, _) in runs.items()}
    if hasattr(remote, "set_remote_task"):
        remote.set_remote_task(planners["remote"].cost.remote_task())
    for p in planners.values():
        p.command(state)  # warm-up
    transport = []
    for _ in range(steps):
        for k, (timed, times) in runs.items():
            timed.wall = timed.server = 0.0
            t0 = time.perf_counter()
            planners[k].command(state)
            times.append(time.perf_counter() - t0)
            if k == "remote":
                transport.append(timed.wall - timed.server)  # query wall time not spent computing
    medians = {k: statistics.median(times) for k, (_, times) in runs.items()}
    return {**medians, "transport": statistics.median(transport)}


def bench_zenoh(args) -> None:
    tmp = Path(tempfile.mkdtemp(prefix="pf-bench-"))
    ckpt = make_checkpoint(tmp / "bench.pt", args.rigid_points)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    env = {**os.environ, "OMP_NUM_THREADS": str(args.threads)}
    proc = subprocess.Popen([sys.executable, "-m", "services.cli", "worldmodel", "--model", f"bench={ckpt}",
                             "--listen", endpoint, "--device", args.device, "--torch-threads", str(args.threads),
                             "--max-wait-ms", "0", "--log-level", "WARNING"],
                            cwd=Path(__file__).resolve().parents[1], env=env)
    from services.worldmodel.checkpoint import load_world_model

    local_model = load_world_model(ckpt, device=args.device)
    whole = load_world_model(ckpt, device=args.device)
    whole.net.inference_chunk_tokens = 0  # the same network without inference chunks: their baseline
    rows = []
    try:
        with Bus.open(ServiceSettings(connect=[endpoint]), "bench") as bus:
            deadline = time.monotonic() + 60
            while True:
                try:
                    bus.query(keys.worldmodel_info("bench"), None, ModelCard, timeout=1.0)
                    break
                except Exception:
                    if time.monotonic() > deadline:
                        raise
                    time.sleep(0.5)
            remote = ZenohDynamics(bus, "bench", args.rollout_return, timeout=60.0)
            local = LocalDynamics(local_model, args.device)
            one_chunk = LocalDynamics(whole, args.device)
            for b, h, n in args.settings:
                rows.append((b, h, n, interleaved_latency(local, remote, scene(n, args.rigid_points > 0), b, h,
                                                          args.steps, one_chunk)))
    finally:
        proc.terminate()
        proc.wait(10)
    print(f"\nPlanning step latency, ParticleFormer d64x3 (2 heads, ReLU), {ITERATIONS} iterations + plan evaluation, "
          f"return={args.rollout_return}, device {args.device}, {args.threads} torch thread(s), median of {args.steps}")
    print(f"on {describe_cpu()}")
    if args.rigid_points:
        print(f"scene: a rigid box of N particles, the network stepping {args.rigid_points} of them (rigid_points)")
    else:
        print("scene: a granular pile of N particles")
    print("(overhead A/B = (Zenoh - in process) / Zenoh; transport = query wall time minus the service's own "
          "compute time, summed over the step's queries, as a share of the Zenoh step; one chunk = in process "
          f"with the whole batch rolled out at once instead of chunks of {local_model.net.inference_chunk_tokens} "
          "tokens, and its time over the chunked one)")
    print(f"{'B':>5} {'H':>3} {'N':>5} {'in process s':>13} {'over Zenoh s':>13} {'overhead A/B':>13} "
          f"{'transport s':>12} {'transport':>10} {'one chunk s':>12} {'chunks gain':>12}")
    for b, h, n, r in rows:
        print(f"{b:>5} {h:>3} {n:>5} {r['local']:>13.3f} {r['remote']:>13.3f} "
              f"{(r['remote'] - r['local']) / r['remote']:>13.1%} {r['transport']:>12.4f} "
              f"{r['transport'] / r['remote']:>10.1%} {r['one_chunk']:>12.3f} {r['one_chunk'] / r['local']:>11.2f}x")


def closed_loop_ours(problem, budget: int, iterations: int, temperature: float, seed: int, steps: int):
    b = budget // iterations
    cfg = MPPIConfig(horizon=10, num_samples=b, action_dim=2, noise_sigma=0.03, action_low=-0.03, action_high=0.03,
                     iterations=iterations, temperature=temperature, seed=seed)
    planner = MPPI(problem.rollout, problem.cost, cfg)
    x, times = problem.initial_state(), []
    for _ in range(steps):
        t0 = time.perf_counter()
        u = planner.command(x).action
        times.append(time.perf_counter() - t0)
        x = problem.step(x[None], u[None])[0]
    return problem.distance(x), statistics.median(times)


def closed_loop_pytorch_mppi(problem, budget: int, lambda_: float, seed: int, steps: int):
    from pytorch_mppi import MPPI as TorchMPPI

    torch.manual_seed(seed)
    ctrl = TorchMPPI(problem.step, lambda s, a: problem.state_cost(s), problem.state_dim,
                     noise_sigma=torch.eye(2) * 0.03**2, num_samples=budget, horizon=10, lambda_=lambda_,
                     u_min=torch.full((2,), -0.03), u_max=torch.full((2,), 0.03))
    x, times = problem.initial_state(), []
    for _ in range(steps):
        t0 = time.perf_counter()
        u = ctrl.command(x)
        times.append(time.perf_counter() - t0)
        x = problem.step(x[None], u[None].to(x.dtype))[0]
    return problem.distance(x), statistics.median(times)


def bench_toy(args) -> None:
    problem, steps, seeds, budget = PushedDisc(), 60, (0, 1, 2), 96
    start = problem.distance(problem.initial_state())
    results = []
    for name, runs in (
        ("this MPPI, 3 x 32 samples", [(t, lambda s, t=t: closed_loop_ours(problem, budget, 3, t, s, steps))
                                       for t in (0.05, 0.1, 0.3)]),
        ("this MPPI, 1 x 96 samples", [(t, lambda s, t=t: closed_loop_ours(problem, budget, 1, t, s, steps))
                                       for t in (0.05, 0.1, 0.3)]),
        ("pytorch-mppi, 96 samples", [(lam, lambda s, lam=lam: closed_loop_pytorch_mppi(problem, budget, lam, s, steps))
                                      for lam in (0.001, 0.01, 0.1)]),
    ):
        best = None
        for setting, run in runs:
            out = [run(seed) for seed in seeds]
            dist = statistics.median(o[0] for o in out)
            step = statistics.median(o[1] for o in out)
            if best is None or dist < best[1]:
                best = (setting, dist, step, [o[0] for o in out])
        results.append((name, *best))
    print(f"\nPushedDisc closed loop: {steps} steps, horizon 10, {budget} sampled rollouts per step, seeds {seeds}; "
          f"start distance {start:.3f} m; best of 3 temperatures each (ours 0.05/0.1/0.3, pytorch-mppi lambda 0.001/0.01/0.1)")
    print(f"{'planner':<28} {'temp':>5} {'final dist m (median)':>22} {'per seed':>24} {'ms/step':>8}")
    for name, setting, dist, step, per_seed in results:
        print(f"{name:<28} {setting:>5g} {dist:>22.4f} {' '.join(f'{d:.3f}' for d in per_seed):>24} {step * 1e3:>8.2f}")


def main() -> None:
    global ITERATIONS
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--steps", type=int, default=3)
    parser.add_argument("--iterations", type=int, default=ITERATIONS, help=f"MPPI refinement rounds (default {ITERATIONS})")
    parser.add_argument("--skip-zenoh", action="store_true")
    parser.add_argument("--rollout-return", default="trajectory", choices=["trajectory", "final", "cost"],
                        help="what the rollout service returns over Zenoh")
    parser.add_argument("--settings", nargs="*", default=SETTINGS, metavar="BxHxN",
                        type=lambda v: tuple(int(x) for x in v.split("x")), help="(B, H, N) settings, e.g. 64x5x200")
    parser.add_argument("--skip-toy", action="store_true")
    parser.add_argument("--rigid-points", type=int, default=0, metavar="K",
                        help="plan on a rigid box with a network of rigid_points = K (default 0: a granular pile)")
    args = parser.parse_args()
    ITERATIONS = args.iterations
    torch.set_num_threads(args.threads)
    if not args.skip_toy:
        bench_toy(args)
    if not args.skip_zenoh:
        bench_zenoh(args)


if __name__ == "__main__":
    main()

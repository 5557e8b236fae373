"""Planner benchmark: where a planning step's time goes, today's path against the new one, in
process and over Zenoh; and this MPPI against pytorch-mppi on the same toy problem.

    python bench/planner.py [--device cpu] [--threads 2] [--steps 3] [--iterations 2] [--skip-zenoh] [--skip-toy]
                            [--rollout-return trajectory|final|cost] [--new-return cost] [--plan-particles 64]
                            [--settings 64x5x200 ...] [--rigid-points K]

Part 1 serves a ParticleFormer (the shipped models' size: d_model 64, 2 heads, 3 layers, ReLU; untrained weights,
which do not change the cost of a forward pass) with `pf worldmodel` in a subprocess and plans with it four ways,
alternated step by step so that machine load hits them alike: the previous path (every particle; over Zenoh with
``--rollout-return``, trajectory by default, what `pf planner` uses by default) and the new path (at most
``--plan-particles`` particles per object, ``services/planner/subset.py``; over Zenoh with ``--new-return``, cost by
default: B floats on the wire), each in this process and over Zenoh. One planning step = one `MPPI.command` with
`iterations` refinement rounds of B samples plus the evaluation of the plan. Per path the table gives the
median of each stage over ``--steps`` steps after one warm-up (``PlanResult.stages``): sampling, the model's
rollout, transport (the query's wall time less the compute time the service reports in its reply), the cost,
the MPPI update and the rest, which add up to the step. The scene is a granular pile of N particles; with
``--rigid-points K`` a rigid box whose network has ``rigid_points = K``. The last line is
``planner: S s a step at BxHxN, R x the previous path`` (over Zenoh, 64x5x200 when it is among the settings).

Part 2 runs both planners in closed loop on `PushedDisc` (services/planner/toys.py): 60 steps,
3 seeds, horizon 10, the same number of sampled rollouts per control step, each planner at the
best of a small temperature sweep. Prints the final disc distance to the goal and time per step.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from services.common import keys  # noqa: E402
from services.common.bus import Bus  # noqa: E402
from services.common.machine import describe_cpu  # noqa: E402
from services.common.messages import (CommandAck, Goal, ModelCard, ObjectInfo, ParticleSnapshot,  # noqa: E402
                                      RobotCommand)
from services.common.settings import ServiceSettings  # noqa: E402
from services.planner.costs import CostConfig, PlanningCost  # noqa: E402
from services.planner.dynamics import Dynamics, LocalDynamics, ZenohDynamics  # noqa: E402
from services.planner.mppi import MPPI, MPPIConfig  # noqa: E402
from services.planner.state import PlanState  # noqa: E402
from services.planner.subset import ParticleSubset  # noqa: E402
from services.planner.toys import PushedDisc, PushModel  # noqa: E402

SETTINGS = [(64, 5, 200)]  # (B, H, N)
STAGE_COLUMNS = ("total", "sample", "model", "transport", "cost", "update", "other")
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


class Served(Dynamics):
    """Wraps the Zenoh dynamics; sums the service's own compute time over a step's queries
    (``ZenohDynamics.last_compute_s``, read as an attribute: a dynamics without it is an error here,
    not a silent 0, which is how the old table came to call 96-98 % of the step transport)."""

    def __init__(self, dynamics: ZenohDynamics) -> None:
        self.dynamics, self.server = dynamics, 0.0
        self.name, self.remote_costs = dynamics.name, dynamics.remote_costs

    def set_remote_task(self, task) -> None:
        self.dynamics.set_remote_task(task)

    def steps(self, horizon: int) -> int:
        return self.dynamics.steps(horizon)

    def __call__(self, state, actions):
        out = self.dynamics(state, actions)
        self.server += self.dynamics.last_compute_s
        return out


def make_planner(dynamics, state: PlanState, b: int, h: int) -> MPPI:
    goal = state.points + torch.tensor([0.05, 0.0, 0.0])
    cost = PlanningCost(CostConfig(no_pass_materials=()), goal_points=goal, reference=state)
    config = MPPIConfig(horizon=h, num_samples=b, action_dim=3, iterations=ITERATIONS,
                        noise_sigma=(0.01, 0.01, 1e-6), action_low=(-0.02, -0.02, 0.0), action_high=(0.02, 0.02, 0.0))
    planner = MPPI(dynamics, cost, config)
    if dynamics.remote_costs:
        dynamics.set_remote_task(cost.remote_task())
    return planner


def stage_row(result, served: Served | None) -> dict[str, float]:
    """One step's time by stage; the columns add up to the step's wall time."""
    st = result.stages
    model = st["rollout"] if served is None else served.server
    row = {"sample": st["sample"], "model": model, "transport": st["rollout"] - model, "cost": st["cost"],
           "update": st["update"]}
    row["other"] = result.compute_s - sum(row.values())
    row["total"] = result.compute_s
    return row


def interleaved_stages(planners: dict[str, tuple[MPPI, Served | None]], state: PlanState, steps: int) -> dict:
    """Alternate the planners step by step (so machine load hits them alike); per planner the median
    of each stage over ``steps`` steps after one warm-up."""
    for planner, _ in planners.values():
        planner.command(state)  # warm-up
    rows: dict[str, list[dict[str, float]]] = {k: [] for k in planners}
    for _ in range(steps):
        for k, (planner, served) in planners.items():
            if served is not None:
                served.server = 0.0
            rows[k].append(stage_row(planner.command(state), served))
    return {k: {c: statistics.median(r[c] for r in rs) for c in rs[0]} for k, rs in rows.items()}


def bench_zenoh(args) -> str:
    """The per-stage table of the previous path and the new one, in process and over Zenoh; returns
    the last line."""
    tmp = Path(tempfile.mkdtemp(prefix="pf-bench-"))
    ckpt = make_checkpoint(tmp / "bench.pt", args.rigid_points)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    env = {**os.environ, "OMP_NUM_THREADS": str(args.threads)}
    proc = subprocess.Popen([sys.executable, "-m", "services.cli", "worldmodel", "--model", f"bench={ckpt}",
                             "--listen", endpoint, "--device", args.device, "--torch-threads", str(args.threads),
                             "--max-wait-ms", "0", "--worker-stall-s", "600", "--log-level", "WARNING",
                             "--max-batch", str(max(b for b, _, _ in args.settings)), "--max-work", "0"],
                            cwd=Path(__file__).resolve().parents[1], env=env)
    from services.worldmodel.checkpoint import load_world_model

    local = LocalDynamics(load_world_model(ckpt, device=args.device), args.device)
    results = []
    try:
        with Bus.open(ServiceSettings(connect=[endpoint]), "bench") as bus:
            deadline = time.monotonic() + 600  # a loaded machine imports torch slowly
            while True:
                try:
                    bus.query(keys.worldmodel_info("bench"), None, ModelCard, timeout=1.0)
                    break
                except Exception:
                    if time.monotonic() > deadline:
                        raise
                    time.sleep(0.5)
            for b, h, n in args.settings:
                state = scene(n, args.rigid_points > 0)
                old_remote = Served(ZenohDynamics(bus, "bench", args.rollout_return, timeout=600.0))
                new_remote = Served(ZenohDynamics(bus, "bench", args.new_return, timeout=600.0))
                paths = {
                    "previous, in process": (local, None),
                    "previous, Zenoh": (old_remote, old_remote),
                    "new, in process": (ParticleSubset.around(local, args.plan_particles), None),
                    "new, Zenoh": (ParticleSubset.around(new_remote, args.plan_particles), new_remote),
                }
                planners = {k: (make_planner(d, state, b, h), served) for k, (d, served) in paths.items()}
                flops = {k: step_flops(planners[k][0], state) for k in ("previous, in process", "new, in process")}
                results.append((b, h, n, interleaved_stages(planners, state, args.steps), flops))
    finally:
        proc.terminate()
        proc.wait(10)
    print(f"\nPlanning step by stage, ParticleFormer d64x3 (2 heads, ReLU; untrained weights), {ITERATIONS} "
          f"iterations + plan evaluation, device {args.device}, {args.threads} torch thread(s), median of "
          f"{args.steps} steps, the paths alternated step by step")
    print(f"on {describe_cpu()}; load average at the end {os.getloadavg()[0]:.1f}")
    scene_kind = (f"a rigid box of N particles, the network stepping {args.rigid_points} of them" if args.rigid_points
                  else "a granular pile of N particles")
    print(f"scene: {scene_kind}; previous = every particle, return={args.rollout_return}; new = at most "
          f"{args.plan_particles} particles per object (services/planner/subset.py), return={args.new_return}")
    print("(sample: noise and clipping; model: the network's rollout, in process or as the service reports it; "
          "transport: the query's wall time less the service's compute; cost: the planning cost; update: weights "
          "and plan; other: the rest of the step. The columns add up to the step.)")
    head = f"{'B':>4} {'H':>3} {'N':>4} {'path':<22}" + "".join(f"{c:>10}" for c in STAGE_COLUMNS) + f"{'transport':>10}"
    print(head)
    last = ""
    for b, h, n, r, flops in results:
        for path, row in r.items():
            print(f"{b:>4} {h:>3} {n:>4} {path:<22}" + "".join(f"{row[c]:>10.4f}" for c in STAGE_COLUMNS)
                  + f"{row['transport'] / row['total']:>10.1%}")
        for where in ("in process", "Zenoh"):
            old, new = r[f"previous, {where}"]["total"], r[f"new, {where}"]["total"]
            print(f"{'':>13}{where}: new path {new:.3f} s, previous {old:.3f} s: {old / new:.2f}x")
        print_floor(b, h, n, r, flops, args.threads, args.plan_particles)
        if (b, h, n) == (64, 5, 200) or not last:
            old, new = r["previous, Zenoh"]["total"], r["new, Zenoh"]["total"]
            last = f"planner: {new:.3f} s a step at {b}x{h}x{n}, {old / new:.2f} x the previous path"
    return last


def step_flops(planner: MPPI, state: PlanState) -> float:
    """The floating-point operations of one planning step (``MPPI.command``), counted by torch's
    ``FlopCounterMode``: the network's matmuls and its attention (PyTorch's CPU flash-attention kernel,
    which the counter does not know, counted as ``sdpa_flop_count`` counts the others)."""
    from torch.utils.flop_counter import FlopCounterMode, sdpa_flop_count

    def cpu_flash(query, key, value, *args, out_shape=None, **kwargs):
        return sdpa_flop_count(query, key, value)

    mapping = {torch.ops.aten._scaled_dot_product_flash_attention_for_cpu: cpu_flash}
    with FlopCounterMode(display=False, custom_mapping=mapping) as counter:
        planner.command(state)
    return float(counter.get_total_flops())


def matmul_rate(rows: int, inner: int, cols: int, repeats: int = 30) -> float:
    """This machine's float32 matmul rate now (FLOP/s, median of ``repeats``) at one shape."""
    a, w = torch.randn(rows, inner), torch.randn(inner, cols)
    for _ in range(3):
        a @ w
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        a @ w
        times.append(time.perf_counter() - t)
    return 2.0 * rows * inner * cols / statistics.median(times)


def print_floor(b: int, h: int, n: int, r: dict, flops: dict, threads: int, kept: int) -> None:
    """How far each in-process path is from what this machine's matmuls allow: the step's counted FLOPs,
    the matmul rate measured now at the network's widest shape (the MLP's first layer over one step's
    tokens: B x (K kept + 3 tool points) by 64 by 256) and at 1024^3, and the floor that rate puts on the step."""
    tokens = b * (min(n, kept or n) + 3)
    widest, square = matmul_rate(tokens, 64, 256), matmul_rate(1024, 1024, 1024, repeats=10)
    print(f"{'':>13}FLOPs (torch's FlopCounterMode: matmuls and attention): previous "
          f"{flops['previous, in process'] / 1e9:.1f} GFLOP a step, new {flops['new, in process'] / 1e9:.1f}; "
          f"this machine's float32 matmul now, {threads} thread(s): {widest / 1e9:.1f} GFLOP/s at the network's widest shape ({tokens}x64 by 64x256), "
          f"{square / 1e9:.1f} at 1024^3")
    for path in ("previous, in process", "new, in process"):
        floor = flops[path] / widest
        print(f"{'':>13}{path}: at least {floor:.3f} s at that rate; the step takes {r[path]['total']:.3f} s "
              f"({floor / r[path]['total']:.0%} of the rate)")
    print(f"{'':>13}a 0.2 s step of the new path needs {flops['new, in process'] / 0.2 / 1e9:.0f} GFLOP/s")


class Camera:
    """A snapshot stream at ``hz``: the scene's snapshot with a new ``seq`` every period; and a robot
    bridge that takes every command (the world does not move: only the rates are measured)."""

    def __init__(self, snap: ParticleSnapshot, hz: float) -> None:
        self.snap, self.period, self.arrived, self.frames = snap, 1.0 / hz, time.monotonic(), 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        while not self._stop.wait(self.period):
            self.snap = dataclasses.replace(self.snap, seq=self.snap.seq + 1)
            self.arrived = time.monotonic()
            self.frames += 1

    def __enter__(self) -> Camera:
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join()

    def snapshots(self):
        return self.snap, time.monotonic() - self.arrived

    def present(self):
        return True, ""

    def send(self, action):
        return [CommandAck(accepted=True, applied=RobotCommand(kind="ee_delta", value=action.astype(np.float64)))]

    def stop(self) -> None:
        pass


def achieved_rates(dynamics, state: PlanState, b: int, h: int, camera_hz: float, seconds: float) -> dict:
    """Run the controller's own loop for ``seconds`` on a camera of ``camera_hz``: plans and
    commands per second, and why the loop's other periods did nothing."""
    from services.planner.controller import Controller, ControllerConfig

    loop = ControllerConfig(scene="bench", model="bench", timeout=1e9, snapshot_max_age=1e9)
    mppi = MPPIConfig(horizon=h, num_samples=b, action_dim=3, iterations=ITERATIONS, noise_sigma=(0.01, 0.01, 1e-6),
                      action_low=(-0.02, -0.02, 0.0), action_high=(0.02, 0.02, 0.0))
    goal = Goal(points=(state.points + torch.tensor([0.05, 0.0, 0.0])).numpy(), tolerance=1e-6)
    with Camera(state.snapshot, camera_hz) as camera:
        ctl = Controller(loop, mppi, CostConfig(no_pass_materials=()), dynamics, camera.snapshots, camera)
        ctl.set_goal(goal)
        ctl.start()
        stop = threading.Event()
        worker = threading.Thread(target=ctl.run, args=(stop,), daemon=True)
        t0 = time.monotonic()
        worker.start()
        time.sleep(seconds)
        stop.set()
        wall, frames, c = time.monotonic() - t0, camera.frames, dict(ctl.counters)  # one window for all three
        worker.join()
    c = {k: c.get(k, 0) for k in ("plans", "commands_sent", "unsettled_snapshot", "no_new_snapshot",
                                  "already_planned", "overruns")}
    return {"camera": frames / wall, "plans": c["plans"] / wall, "commands": c["commands_sent"] / wall,
            "frames": frames, "planned": c["plans"], "latency": ctl.timing.latency() or 0.0,
            "skips": {k: c[k] for k in ("unsettled_snapshot", "no_new_snapshot", "already_planned", "overruns")}}


def bench_rates(args) -> None:
    """The planning and command rates the loop achieves on a 10 Hz camera, the previous and the new path."""
    from services.worldmodel.checkpoint import load_world_model

    tmp = Path(tempfile.mkdtemp(prefix="pf-bench-"))
    local = LocalDynamics(load_world_model(make_checkpoint(tmp / "bench.pt"), device=args.device), args.device)
    b, h, n = args.settings[0]
    state = scene(n)
    print(f"\nAchieved rates, `Controller.run` for {args.rate_seconds:g} s on a {args.camera_hz:g} Hz camera "
          f"({b}x{h}x{n}, {ITERATIONS} iterations, control period 0.1 s, settle time 0.25 s, the defaults); "
          f"load average {os.getloadavg()[0]:.1f}")
    print(f"{'path':<24}{'camera Hz':>10}{'plans/s':>9}{'commands/s':>11}{'plans':>7}{'frames':>7}"
          f"{'step s':>8}  periods that did nothing")
    for name, dyn in (("previous", local), (f"new (--plan-particles {args.plan_particles})",
                                            ParticleSubset.around(local, args.plan_particles)),
                      ("analytic push model", LocalDynamics(PushModel(radius=0.02)))):
        r = achieved_rates(dyn, state, b, h, args.camera_hz, args.rate_seconds)
        skips = ", ".join(f"{k} {v}" for k, v in r["skips"].items() if v)
        print(f"{name:<24}{r['camera']:>10.1f}{r['plans']:>9.2f}{r['commands']:>11.2f}{r['planned']:>7}"
              f"{r['frames']:>7}{r['latency']:>8.3f}  {skips}")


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
    parser.add_argument("--skip-rates", action="store_true")
    parser.add_argument("--camera-hz", type=float, default=10.0, help="the rate part's camera (default 10 Hz)")
    parser.add_argument("--rate-seconds", type=float, default=20.0, help="how long each rate run lasts")
    parser.add_argument("--new-return", default="cost", choices=["trajectory", "final", "cost"],
                        help="what the rollout service returns over Zenoh on the new path (default cost)")
    parser.add_argument("--plan-particles", type=int, default=64, metavar="K",
                        help="the new path's most particles per object (pf planner --plan-particles)")
    parser.add_argument("--rigid-points", type=int, default=0, metavar="K",
                        help="plan on a rigid box with a network of rigid_points = K (default 0: a granular pile)")
    args = parser.parse_args()
    ITERATIONS = args.iterations
    torch.set_num_threads(args.threads)
    if not args.skip_toy:
        bench_toy(args)
    if not args.skip_rates:
        bench_rates(args)
    if not args.skip_zenoh:
        print(bench_zenoh(args))


if __name__ == "__main__":
    main()

"""Training throughput of ParticleFormer and GBND on a task's real windows, against the matmul peak.

    python bench/train.py [--task box_pushing] [--data DIR] [--batches 8,32,64] [--threads 1,2]
                          [--models particleformer,gbnd] [--preset cpu] [--repeats 5] [--procs 1,2]
                          [--rigid-points 32]
    pf bench train ...

For each model and thread count, in a fresh child process (so its peak memory is its own):

1. the k = 5 training windows of the dataset's train split, loaded once as `pf train` loads them;
2. per batch size B: the median wall time of a full optimizer step as `pf train` runs it
   (`services.worldmodel.train.train_step`: sample a batch, k-step rollout, hybrid loss,
   backward, gradient clipping, AdamW), as windows per second;
3. the FLOPs per window of that step, counted from the architecture by
   ``torch.utils.flop_counter.FlopCounterMode`` on one real step (forward and backward of every
   matmul; the fused attention kernel, which the counter does not know on the CPU, is counted
   with its own formula: 4 S^2 D forward and 8 S^2 D backward per head-dimension D);
4. the float32 matmul peak (2048^3) at the same thread count, measured just before and just after
   the row (the machine may be shared: the row is compared with the mean of the two);
5. the peak memory: growth of the child's resident high-water mark over what it held after
   loading the data (B rises, so each row's figure is its own).

Data-parallel rows (``--procs``): the preset's ParticleFormer step at the preset's global batch B
and threads per process, run by P processes as ``torchrun --nproc-per-node P ... pf train`` runs it
(this script started by ``torch.distributed.run``, a gloo group on loopback, DDP, each process
B/P windows of every batch; ``services.worldmodel.distributed``). Windows/s count the global
batch; the matmul peak is the sum of the P processes' peaks measured at the same time (the
machine's peak with P x threads busy), so the share of peak compares across P. The P = 1 row is
the plain one-process step on the whole batch, timed by rank 0 of the P-process run while the
others wait, step by step interleaved with the P-process steps (the same process, the same load
drift; its peak is rank 0's alone); the line after the table gives each P's windows/s against it.

Rigid rows (``--rigid-points K``): the preset's ParticleFormer with ``rigid_points = K``, trained
as ``pf train --rigid-points K`` trains it: K particles of each rigid body in the windows
(``services.worldmodel.rigid``), so fewer tokens and fewer FLOPs per window. They are labelled
``particleformer rigid K`` and compared with the full-cloud step of the same batch and threads.

Missing data is generated first (``--episodes``, `pf datagen`'s own code). The last line is the
configuration of ``--preset`` (its model settings, batch size and threads):

    train: <W> windows/s, <P>% of matmul peak (particleformer, <task>, B=<b>, threads=<t>)

and the line above it compares it with the batch-8, one-thread step of the old ``cpu-small``
preset measured in the same run.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from services.common.machine import describe_cpu  # noqa: E402


def _median_time(fn, repeats: int) -> float:
    fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def _matmul_peak(repeats: int = 3) -> float:
    import torch

    n = 2048
    a, b = torch.randn(n, n), torch.randn(n, n)
    return 2 * n**3 / _median_time(lambda: a @ b, repeats) / 1e9


def _rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # Linux: KiB


def step_flops(step, net) -> float:
    """FLOPs of one call of ``step()`` (forward and backward), attention included."""
    import torch
    from torch.utils.flop_counter import FlopCounterMode, register_flop_formula  # noqa: F401

    aten = torch.ops.aten

    def sdpa_fwd(query_shape, key_shape, value_shape, *args, out_shape=None, **kwargs) -> int:
        b, h, s_q, d = query_shape
        s_k = key_shape[2]
        return 4 * b * h * s_q * s_k * d  # q k^T and (softmax) v

    def sdpa_bwd(grad_out_shape, query_shape, key_shape, value_shape, *args, out_shape=None, **kwargs) -> int:
        b, h, s_q, d = query_shape
        s_k = key_shape[2]
        return 8 * b * h * s_q * s_k * d  # dV, dP, dQ, dK

    mapping = {}
    if hasattr(aten, "_scaled_dot_product_flash_attention_for_cpu"):
        mapping[aten._scaled_dot_product_flash_attention_for_cpu] = sdpa_fwd
    if hasattr(aten, "_scaled_dot_product_flash_attention_for_cpu_backward"):
        mapping[aten._scaled_dot_product_flash_attention_for_cpu_backward] = sdpa_bwd
    counter = FlopCounterMode(display=False, custom_mapping=mapping)
    with counter:
        step()
    return float(counter.get_total_flops())


def child(args: argparse.Namespace) -> int:
    """One (model, threads) configuration: prints one JSON line per batch size."""
    import torch

    from services.worldmodel.cli import PRESETS
    from services.worldmodel.data import load_split
    from services.worldmodel.registry import get_arch, model_kind
    from services.worldmodel.train import TrainConfig, make_optimizer, train_step

    torch.set_num_threads(args.child_threads)
    windows = load_split(args.data, "train", 5)
    rigid_k = args.child_rigid or 0
    if rigid_k:
        windows.reduce_rigid(rigid_k)
    base_rss = _rss_mib()
    kind = model_kind(args.child_model)
    preset = PRESETS[args.preset]
    net_over = {} if args.child_model == "gbnd" else dict(preset["net"])
    if rigid_k:
        net_over["rigid_points"] = rigid_k
    arch = get_arch(kind.arch)
    for batch in sorted(int(b) for b in args.batches.split(",")):
        torch.manual_seed(0)
        cfg = TrainConfig(kind=args.child_model, batch_size=batch, net=net_over, threads=args.child_threads)
        net = arch.net_cls(arch.config_cls(**net_over, materials=tuple(windows.materials),
                                           action_dim=windows.action_dim))
        net.norm.set(**windows.normalization())
        net.train()
        opt, sched = make_optimizer(net, cfg)
        gen = torch.Generator().manual_seed(0)

        def step():
            train_step(net, opt, sched, windows, cfg, gen)

        flops = step_flops(step, net) / batch
        peak_before = _matmul_peak()
        t = _median_time(step, args.repeats)
        peak_after = _matmul_peak()
        peak = 0.5 * (peak_before + peak_after)
        rate = batch / t
        label = f"{args.child_model} rigid {rigid_k}" if rigid_k else args.child_model
        print(json.dumps({"model": label, "threads": args.child_threads, "batch": batch,
                          "step_ms": t * 1e3, "windows_s": rate, "gflop_window": flops / 1e9,
                          "gflops": rate * flops / 1e9, "peak_gflops": peak,
                          "peak_pct": 100 * rate * flops / 1e9 / peak, "mem_mib": _rss_mib() - base_rss,
                          "n": int(windows.points.shape[2]), "m": int(windows.tool.shape[2])}), flush=True)
    return 0


def child_procs(args: argparse.Namespace) -> int:
    """One process of a ``--procs`` run (started by torch.distributed.run); rank 0 prints JSON lines.

    With P > 1 processes rank 0 also times the plain one-process step (the whole global batch, its
    own network and optimizer) while the others wait at a barrier, interleaved step by step with
    the P-process steps: the baseline shares the run, the process and the load drift of the
    machine. Its matmul peak is rank 0's alone, the P-process peak the sum of all at once.
    """
    import torch

    from services.worldmodel import distributed
    from services.worldmodel.cli import PRESETS
    from services.worldmodel.data import load_split
    from services.worldmodel.registry import get_arch
    from services.worldmodel.train import TrainConfig, make_optimizer, train_step

    replicas = distributed.from_env()
    main = replicas.is_main
    device = torch.device("cpu")
    torch.set_num_threads(args.child_threads)
    started = distributed.start(replicas, device)
    try:
        windows = load_split(args.data, "train", 5)
        preset = PRESETS[args.preset]
        net_over = dict(preset["net"])
        batch = preset["batch_size"]
        arch = get_arch("particleformer")
        cfg = TrainConfig(batch_size=batch, net=net_over, threads=args.child_threads)

        def build(reps):
            torch.manual_seed(0)
            net = arch.net_cls(arch.config_cls(**net_over, materials=tuple(windows.materials),
                                               action_dim=windows.action_dim))
            net.norm.set(**windows.normalization())
            net.train()
            model = distributed.replicate(net, reps, device)
            opt, sched = make_optimizer(net, cfg)
            gen = torch.Generator().manual_seed(0)
            # the P-process step ends with the all-reduce of the loss: every process leaves it together
            return net, lambda: train_step(model, opt, sched, windows, cfg, gen, reps)

        net, step = build(replicas)
        single = build(distributed.Replicas())[1] if main and replicas.enabled else None

        def alone(fn):
            """``fn()`` on rank 0 while the others wait; its result on rank 0."""
            out = fn() if main else None
            replicas.barrier()
            return out

        def timed(fn) -> float:
            t0 = time.perf_counter()
            fn()
            return time.perf_counter() - t0

        def peaks() -> tuple[float, float | None]:
            replicas.barrier()  # all processes multiply at once: the machine's peak with all of them busy
            together = replicas.total(_matmul_peak())
            return together, alone(_matmul_peak) if replicas.enabled else None

        local = replicas.local_batch(batch)
        flops = step_flops(step, net) / local
        if single is not None:
            single()
        replicas.barrier()
        before = peaks()
        times, times_one = [], []
        for _ in range(args.repeats):
            if replicas.enabled:
                times_one.append(alone(lambda: timed(single)))
            times.append(timed(step))
        after = peaks()

        def line(procs: int, local_batch: int, t: float, peak: float, beside: int | None) -> str:
            rate = batch / t
            return json.dumps({"procs": procs, "beside": beside, "threads": args.child_threads, "batch": batch,
                               "local_batch": local_batch, "step_ms": t * 1e3, "windows_s": rate,
                               "gflop_window": flops / 1e9, "gflops": rate * flops / 1e9, "peak_gflops": peak,
                               "peak_pct": 100 * rate * flops / 1e9 / peak})

        if main:
            if replicas.enabled:
                print(line(1, batch, statistics.median(times_one), 0.5 * (before[1] + after[1]), replicas.world_size))
            print(line(replicas.world_size, local, statistics.median(times), 0.5 * (before[0] + after[0]), None),
                  flush=True)
    finally:
        if started:
            distributed.stop()
    return 0


def procs_rows(args: argparse.Namespace, procs: list[int], threads: int) -> list[dict]:
    """The ``--procs`` rows: each P in a fresh ``torch.distributed.run`` of this script (P = 1 alone
    only when no P > 1 run measures it beside itself)."""
    import socket

    rows = []
    for n in procs:
        if n == 1 and any(m > 1 for m in procs):
            continue
        with socket.socket() as s:  # a free port for the rendezvous on loopback
            s.bind(("127.0.0.1", 0))
            port = s.getsockname()[1]
        cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc-per-node", str(n), "--master-addr",
               "127.0.0.1", "--master-port", str(port), __file__, "--task", args.task, "--data", args.data,
               "--preset", args.preset, "--repeats", str(args.repeats), "--child-procs", "--child-threads",
               str(threads)]
        out = subprocess.run(cmd, check=True, capture_output=True, text=True,
                             env={**os.environ, "OMP_NUM_THREADS": str(threads)}).stdout
        rows += [json.loads(line) for line in out.splitlines() if line.startswith("{")]
    return rows


def ensure_data(task: str, data: Path, episodes: int) -> None:
    if (data / "manifest.json").is_file():
        return
    os.environ.setdefault("MUJOCO_GL", "egl")
    from services.sim.datagen import DatagenConfig, generate

    print(f"# generating {episodes} {task} episodes in {data}", file=sys.stderr)
    generate(DatagenConfig(task=task, episodes=episodes, out=str(data), workers=1), progress=False)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--task", default="box_pushing")
    p.add_argument("--data", default="", help="dataset folder (default data/<task>; generated when missing)")
    p.add_argument("--episodes", type=int, default=40, help="episodes to generate when --data is missing")
    p.add_argument("--models", default="particleformer,gbnd")
    p.add_argument("--batches", default="8,32,64")
    p.add_argument("--threads", default="1,2")
    p.add_argument("--preset", default="cpu", help="preset whose configuration the last line reports")
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--procs", default="1,2",
                   help="data-parallel processes for the preset's ParticleFormer step, comma list ('' = none; "
                   "default 1,2)")
    p.add_argument("--rigid-points", default="32",
                   help="also time the preset's ParticleFormer with rigid_points = K, comma list ('' = none; "
                   "default 32)")
    p.add_argument("--child-model", help=argparse.SUPPRESS)
    p.add_argument("--child-rigid", type=int, help=argparse.SUPPRESS)
    p.add_argument("--child-procs", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--child-threads", type=int, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    args.data = args.data or str(ROOT / "data" / args.task)
    if args.child_procs:
        return child_procs(args)
    if args.child_model:
        return child(args)

    from services.worldmodel.cli import PRESETS

    preset = PRESETS[args.preset]
    ensure_data(args.task, Path(args.data), args.episodes)
    batches = sorted({int(b) for b in args.batches.split(",")} | {8, preset["batch_size"]})
    threads = sorted({int(t) for t in args.threads.split(",")} | {1, preset["threads"]})
    procs = sorted({int(n) for n in args.procs.split(",") if n.strip()})
    if any(n < 1 for n in procs):
        p.error(f"--procs takes process counts >= 1, got {args.procs!r}")
    models = args.models.split(",")
    rigid = sorted({int(k) for k in args.rigid_points.split(",") if k.strip()} - {0})
    rigid = rigid if "particleformer" in models else []
    runs = [(m, 0) for m in models] + [("particleformer", k) for k in rigid]
    rows = []
    for model, k in runs:
        for t in threads:
            cmd = [sys.executable, __file__, "--task", args.task, "--data", args.data, "--preset", args.preset,
                   "--batches", ",".join(map(str, batches)), "--repeats", str(args.repeats),
                   "--child-model", model, "--child-threads", str(t), "--child-rigid", str(k)]
            out = subprocess.run(cmd, check=True, capture_output=True, text=True,
                                 env={**os.environ, "OMP_NUM_THREADS": str(t)}).stdout
            rows += [json.loads(line) for line in out.splitlines() if line.startswith("{")]
    load = os.getloadavg()[0]
    first = rows[0]
    print(f"# training throughput: {args.task} train windows (N={first['n']} object particles, M={first['m']} tool "
          f"points, k=5), load average {load:.1f} on {os.cpu_count()} cores, preset {args.preset}")
    print(f"# {describe_cpu()}")
    print()
    print("| model | threads | B | step ms | windows/s | GFLOP/window | GFLOP/s | matmul peak GFLOP/s | % of peak "
          "| peak memory MiB |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['model']} | {r['threads']} | {r['batch']} | {r['step_ms']:.0f} | {r['windows_s']:.1f} "
              f"| {r['gflop_window']:.3f} | {r['gflops']:.1f} | {r['peak_gflops']:.0f} | {r['peak_pct']:.0f}% "
              f"| {r['mem_mib']:.0f} |")

    if procs:
        dp = procs_rows(args, procs, preset["threads"])
        print()
        print("| processes | threads each | B (global) | B per process | step ms | windows/s | GFLOP/s "
              "| matmul peak GFLOP/s (all processes) | % of peak |")
        print("|---|---|---|---|---|---|---|---|---|")
        for r in dp:
            who = f"1 (beside {r['beside']}, interleaved)" if r["beside"] else str(r["procs"])
            print(f"| {who} | {r['threads']} | {r['batch']} | {r['local_batch']} | {r['step_ms']:.0f} "
                  f"| {r['windows_s']:.1f} | {r['gflops']:.1f} | {r['peak_gflops']:.0f} | {r['peak_pct']:.0f}% |")
        print()
        for r in dp:
            base = next((b for b in dp if b["beside"] == r["procs"]), None)
            if r["procs"] > 1 and base is not None:
                print(f"{r['procs']} processes vs 1 (particleformer, B={r['batch']} global, {r['threads']} "
                      f"thread(s) each, the same run): {r['windows_s'] / base['windows_s']:.2f}x the windows/s")

    def row(model: str, b: int, t: int) -> dict:
        return next(r for r in rows if r["model"] == model and r["batch"] == b and r["threads"] == t)

    chosen = row("particleformer", preset["batch_size"], preset["threads"])
    old = row("particleformer", 8, 1)
    print()
    for k in rigid:
        for t in threads:
            for b in batches:
                r, full = row(f"particleformer rigid {k}", b, t), row("particleformer", b, t)
                print(f"rigid {k} (N={r['n']}) vs all {full['n']} particles (particleformer, B={b}, threads={t}): "
                      f"{r['windows_s'] / full['windows_s']:.2f}x the windows/s; "
                      f"{r['windows_s'] / old['windows_s']:.2f}x the old cpu-small step")
    print(f"preset {args.preset} vs the old cpu-small step (B=8, threads=1): "
          f"{chosen['windows_s'] / old['windows_s']:.2f}x the windows/s")
    print(f"train: {chosen['windows_s']:.0f} windows/s, {chosen['peak_pct']:.0f}% of matmul peak "
          f"(particleformer, {args.task}, B={chosen['batch']}, threads={chosen['threads']})")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""World-model benchmark: forward step and H-step rollout against the machine's matmul peak.

    python bench/worldmodel.py [--d-model 64] [--n-heads 4] [--tool 16] [--horizon 5] [--repeats 5] [--threads 1]
    pf bench worldmodel ...

Measures in one run, with the same threads:

1. the float32 matmul peak (2048 x 2048 x 2048, median GFLOP/s), again after every table row: on
   a shared machine the load drifts, so each row is compared with the mean of the peaks
   measured just before and just after it;
2. one forward step and an H-step rollout (``WorldModel.rollout``, no_grad) of a ParticleFormer
   for B in {1, 64, 256} and N in {100, 300} object particles (+ M tool points), in the shipped
   inference chunks and again as one chunk (the whole batch at once): milliseconds,
   sample-steps per second, the model's matmul FLOPs per step (counted analytically, attention
   included) as GFLOP/s and as a percentage of the measured peak;
3. one training step (k-step rollout + hybrid loss + backward + AdamW) and its peak memory
   (CUDA: ``max_memory_allocated``; CPU: growth of the process's resident high-water mark);
4. the planner's cost kernel ``geometry.chamfer_hausdorff`` for B clouds of N points against one
   goal cloud of N points.

``--only train,model,geometry`` picks sections (the default); ``chunks`` adds the H-step rollout at
B=64 for each inference chunk size of ``--chunk-sweep`` (tokens) against the whole batch at once.

All figures are medians over ``--repeats`` runs after one warm-up.
"""

from __future__ import annotations

import argparse
import resource
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from services.common import geometry  # noqa: E402
from services.common.machine import describe_cpu  # noqa: E402
from services.worldmodel.losses import hybrid_loss  # noqa: E402
from services.worldmodel.model import ParticleFormer, ParticleFormerConfig  # noqa: E402
from services.worldmodel.registry import WorldModel  # noqa: E402
from services.worldmodel.train import TrainConfig, make_optimizer  # noqa: E402


def median_time(fn, repeats: int, sync=lambda: None) -> float:
    fn()
    sync()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        sync()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def matmul_peak(device: torch.device, repeats: int, sync) -> float:
    n = 2048
    a = torch.randn(n, n, device=device)
    b = torch.randn(n, n, device=device)
    return 2 * n**3 / median_time(lambda: a @ b, repeats, sync) / 1e9


def step_flops(cfg: ParticleFormerConfig, n: int, m: int) -> float:
    """Multiply-add FLOPs (x2) of the matmuls of one step for one sample."""
    s, d = n + m, cfg.d_model
    proj = 2 * s * (cfg.in_features * d + d * d)
    per_layer = 2 * s * d * 3 * d + 2 * 2 * s * s * d + 2 * s * d * d + 2 * 2 * s * d * cfg.ffn_ratio * d
    pred = 2 * n * (d * d + d * 3)
    return proj + cfg.n_layers * per_layer + pred


def rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # Linux: KiB


def bench_train(cfg, device, batch, n, m, k, repeats, sync) -> tuple[float, float]:
    torch.manual_seed(0)
    net = ParticleFormer(cfg).to(device).train()
    net.norm.set([0.4, 0.0, 0.02], 0.15, 0.015, 0.01)
    opt, _ = make_optimizer(net, TrainConfig(net={}))
    x = torch.rand(batch, n, 3, device=device) * 0.2
    tool = torch.rand(batch, m, 3, device=device) * 0.2
    mat = torch.ones(n, dtype=torch.long, device=device)
    arm = torch.zeros(m, dtype=torch.long, device=device)
    act = torch.randn(batch, k, cfg.action_dim, device=device) * 0.01
    target = x.unsqueeze(1) + torch.randn(batch, k, n, 3, device=device) * 0.01

    def step():
        pred = net.rollout(x, mat, tool, arm, act)
        loss = hybrid_loss(pred, target, None, None, 0.5, 0.01)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats()
    before = rss_mib()
    t = median_time(step, repeats, sync)
    mem = torch.cuda.max_memory_allocated() / 2**20 if device.type == "cuda" else rss_mib() - before
    return t, mem


def bench_net(cfg, device) -> tuple[ParticleFormer, WorldModel]:
    """An untrained network with a non-zero output layer (the cost of a forward pass is the same)."""
    torch.manual_seed(0)
    net = ParticleFormer(cfg).to(device)
    torch.nn.init.normal_(net.f_pred[-1].weight, std=0.1)
    return net, WorldModel(net, name="bench", kind="particleformer", arch="particleformer")


def bench_model(cfg, device, args, peak, sync) -> None:
    net, wm = bench_net(cfg, device)
    m = args.tool
    chunk = net.inference_chunk_tokens
    print()
    print(f"rollouts in chunks of {chunk} tokens (the shipped default; 'one chunk' = the whole batch at once, "
          "the same rows right after)")
    print()
    print("| B | N | step ms | rollout ms (H) | one chunk rollout ms | chunked speed-up | sample-steps/s | GFLOP/step "
          "| GFLOP/s | matmul peak GFLOP/s | % of peak |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for n in (100, 300):
        for b in (1, 64, 256):
            x = torch.rand(b, n, 3, device=device) * 0.2
            ee = torch.rand(b, m, 3, device=device) * 0.2
            mat = torch.ones(n, dtype=torch.uint8, device=device)
            arm = torch.zeros(m, dtype=torch.uint8, device=device)
            reps = args.repeats if b * n < 64 * 300 else max(3, args.repeats // 2)
            act1 = torch.randn(b, 1, 3, device=device) * 0.01
            actH = torch.randn(b, args.horizon, 3, device=device) * 0.01
            t1 = median_time(lambda: wm.rollout(x, mat, ee, arm, act1), reps, sync)
            tH = median_time(lambda: wm.rollout(x, mat, ee, arm, actH), reps, sync)
            net.inference_chunk_tokens = 0
            tH_one = median_time(lambda: wm.rollout(x, mat, ee, arm, actH), reps, sync)
            net.inference_chunk_tokens = chunk
            # The machine may be shared: measure the peak again right after each row and compare
            # the row with the mean of the peaks around it, not with a figure from minutes ago.
            after = matmul_peak(device, 2, sync)
            row_peak = 0.5 * (peak + after)
            peak = after
            gflop = step_flops(cfg, n, m) * b / 1e9
            rate = gflop * args.horizon / tH
            print(f"| {b} | {n} | {t1 * 1e3:.2f} | {tH * 1e3:.1f} | {tH_one * 1e3:.1f} | {tH_one / tH:.2f}x | "
                  f"{b * args.horizon / tH:.0f} | {gflop:.3f} | {rate:.1f} | {row_peak:.1f} | "
                  f"{100 * rate / row_peak:.0f}% |")


def bench_chunks(cfg, device, args, sync) -> None:
    """H-step rollout time at B=64 for each chunk size in tokens (``--chunk-sweep``), against one chunk."""
    net, wm = bench_net(cfg, device)
    sizes = [int(c) for c in args.chunk_sweep.split(",")]
    print()
    print("| B | N | " + " | ".join(f"{c} tokens ms" for c in sizes) + " | one chunk ms | best |")
    print("|---|---|" + "---|" * (len(sizes) + 2))
    b = 64
    for n in (100, 200, 300):
        x = torch.rand(b, n, 3, device=device) * 0.2
        ee = torch.rand(b, args.tool, 3, device=device) * 0.2
        mat = torch.ones(n, dtype=torch.uint8, device=device)
        arm = torch.zeros(args.tool, dtype=torch.uint8, device=device)
        act = torch.randn(b, args.horizon, 3, device=device) * 0.01
        times = {}
        for c in sizes + [0]:
            net.inference_chunk_tokens = c
            times[c] = median_time(lambda: wm.rollout(x, mat, ee, arm, act), args.repeats, sync)
        best = min(sizes, key=times.get)
        print(f"| {b} | {n} | " + " | ".join(f"{times[c] * 1e3:.1f}" for c in sizes) +
              f" | {times[0] * 1e3:.1f} | {best} ({times[0] / times[best]:.2f}x one chunk) |")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--d-model", type=int, default=64)
    p.add_argument("--n-heads", type=int, default=2)
    p.add_argument("--activation", default="relu", help="MLP activation (default relu, as the cpu preset)")
    p.add_argument("--tool", type=int, default=16, help="M tool points")
    p.add_argument("--horizon", type=int, default=5)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--device", default="cpu")
    p.add_argument("--train-batch", type=int, default=8)
    p.add_argument("--train-n", type=int, default=150)
    p.add_argument("--threads", type=int, default=0, help="torch threads (0 = torch's default)")
    p.add_argument("--only", default="train,model,geometry", help="comma-separated sections to run "
                   "(train, model, chunks, geometry)")
    p.add_argument("--chunk-sweep", default="1024,2048,4096,8192,16384",
                   help="chunk sizes in tokens of the 'chunks' section (default 1024,2048,4096,8192,16384)")
    args = p.parse_args(argv)
    only = set(args.only.split(","))
    if args.threads:
        torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    sync = torch.cuda.synchronize if device.type == "cuda" else (lambda: None)
    cfg = ParticleFormerConfig(materials=(1, 2, 3, 4), action_dim=3, d_model=args.d_model, n_heads=args.n_heads,
                              activation=args.activation)

    # Training step first, so the RSS high-water mark is not raised by the big inference batches.
    if "train" in only:
        t_train, mem = bench_train(cfg, device, args.train_batch, args.train_n, args.tool, 5, args.repeats, sync)
    peak = matmul_peak(device, args.repeats, sync)
    m = args.tool
    print(f"# world-model benchmark: device {device}, torch {torch.__version__}, threads {torch.get_num_threads()}, "
          f"d_model {cfg.d_model}, heads {cfg.n_heads}, layers {cfg.n_layers}, {cfg.activation}, M={m} tool points, "
          f"H={args.horizon}")
    print(f"# {describe_cpu()}")
    print(f"# matmul peak (2048^3 float32): {peak:.1f} GFLOP/s")
    if "model" in only:
        bench_model(cfg, device, args, peak, sync)
    if "chunks" in only:
        bench_chunks(cfg, device, args, sync)
    if "train" in only:
        print()
        print(f"training step (B={args.train_batch}, N={args.train_n}, M={m}, k=5, hybrid loss, AdamW): "
              f"{t_train * 1e3:.0f} ms, peak memory {mem:.0f} MiB "
              f"({'CUDA max allocated' if device.type == 'cuda' else 'RSS high-water growth'})")
    if "geometry" in only:
        print()
        print("| geometry.chamfer_hausdorff | B | N = K | ms |")
        print("|---|---|---|---|")
        for b in (64, 256):
            a = torch.rand(b, 200, 3, device=device)
            goal = torch.rand(1, 200, 3, device=device)
            t = median_time(lambda: geometry.chamfer_hausdorff(a, goal), args.repeats, sync)
            print(f"| CD + HD vs one goal | {b} | 200 | {t * 1e3:.1f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())

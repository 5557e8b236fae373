"""GBND vs ParticleFormer training cost against TopK (the paper's appendix memory figure, 200 particles).

    python bench/gbnd.py [--particles 200] [--batch 8] [--k 5] [--steps 10] [--device cpu]

Scenes: ``--particles`` object particles (a 2 cm-spaced slab of rope-like and granular material,
jittered) and 8 tool points; one fixed batch. For GBND with top_k in {5, 10, 15} (max_dist 0.05 m)
and a ParticleFormer of the default width, one full training step (k-step rollout, hybrid loss,
backward, AdamW) is timed ``--steps`` times after 2 warm-ups. Prints one table: median and p90
step time, autograd saved-tensor memory, CUDA peak memory (on CUDA), edges per particle, and
the ratio to ParticleFormer. Untrained networks: cost does not depend on the weights.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from services.worldmodel.data import Window  # noqa: E402
from services.worldmodel.evaluation.sweep import profile_train_step  # noqa: E402
from services.worldmodel.gbnd import GBND, GBNDConfig  # noqa: E402
from services.worldmodel.model import ParticleFormer, ParticleFormerConfig  # noqa: E402


class FixedWindows:
    """A stand-in for ``EpisodeWindows`` that always returns one synthetic batch."""

    def __init__(self, n: int, m: int, batch: int, k: int, device: torch.device, seed: int = 0) -> None:
        g = torch.Generator().manual_seed(seed)
        side = int(np.ceil(np.sqrt(n)))
        grid = torch.stack(torch.meshgrid(torch.arange(side), torch.arange(side), indexing="ij"), -1).reshape(-1, 2)
        base = torch.cat([grid[:n].float() * 0.02, torch.zeros(n, 1)], 1) + torch.tensor([0.35, -0.1, 0.01])
        obj = base + 0.003 * torch.randn(batch, n, 3, generator=g)
        ang = torch.linspace(0, 2 * np.pi, m + 1)[:-1]
        tool = torch.stack([0.33 + 0.015 * ang.cos(), -0.1 + 0.015 * ang.sin(), torch.full((m,), 0.02)], 1)
        acts = 0.01 * torch.randn(batch, k, 3, generator=g)
        target = obj[:, None] + torch.cumsum(acts, 1)[:, :, None] * 0.5
        mat = torch.where(torch.arange(n) < n // 2, 3, 2).expand(batch, n)
        self.window = Window(obj_x=obj.to(device), material=mat.to(device),
                             obj_mask=torch.ones(batch, n, dtype=torch.bool, device=device),
                             tool_x=tool.expand(batch, m, 3).contiguous().to(device),
                             tool_arm=torch.zeros(batch, m, dtype=torch.long, device=device),
                             tool_mask=torch.ones(batch, m, dtype=torch.bool, device=device),
                             actions=acts.to(device), target=target.to(device),
                             target_mask=torch.ones(batch, k, n, dtype=torch.bool, device=device), corresponds=True)

    def sample(self, batch_size: int, generator: torch.Generator) -> Window:
        return self.window


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--particles", type=int, default=200)
    ap.add_argument("--tool-points", type=int, default=8)
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--k", type=int, default=5)
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("--max-dist", type=float, default=0.05)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    dev = torch.device(args.device)
    windows = FixedWindows(args.particles, args.tool_points, args.batch, args.k, dev)
    models = [(f"GBND top_k={k}", GBND(GBNDConfig(materials=(2, 3), top_k=k, max_dist=args.max_dist)))
              for k in (5, 10, 15)]
    models.append(("ParticleFormer d=64", ParticleFormer(ParticleFormerConfig(materials=(2, 3)))))
    rows = []
    for name, net in models:
        torch.manual_seed(0)
        net = net.to(dev)
        net.norm.set([0.45, 0.0, 0.01], 0.15, 0.01, 0.005)
        p = profile_train_step(net, windows, args.batch, 0.5, 0.01, args.steps)
        rows.append((name, p))
    ref = rows[-1][1]
    print(f"training step, {args.particles} particles + {args.tool_points} tool points, batch {args.batch}, "
          f"k={args.k}, device {args.device}, {torch.get_num_threads()} thread(s)")
    head = f"{'model':22s} {'edges/p':>8s} {'median ms':>10s} {'p90 ms':>8s} {'saved MB':>9s} {'CUDA MB':>8s} " \
           f"{'time x':>7s} {'mem x':>6s}"
    print(head)
    for name, p in rows:
        p90 = float(np.percentile(p["step_ms_all"], 90))
        e = "-" if p["edges_per_receiver"] is None else f"{p['edges_per_receiver']:.1f}"
        cm = "-" if p["cuda_peak_mb"] is None else f"{p['cuda_peak_mb']:.1f}"
        print(f"{name:22s} {e:>8s} {p['step_ms']:10.1f} {p90:8.1f} {p['saved_mb']:9.1f} {cm:>8s} "
              f"{p['step_ms'] / ref['step_ms']:7.2f} {p['saved_mb'] / ref['saved_mb']:6.2f}")


if __name__ == "__main__":
    main()

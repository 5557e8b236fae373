"""World models on perceived clouds: k-step rollout error against "nothing moves" on a split.

For models trained with `pf train --source perceived` (on `pf collect` data, or a rendered dataset
after `pf perceive`). The model starts from the perceived cloud and is judged against the perceived
clouds that follow, as the paper supervises real-robot data: Chamfer, Hausdorff and the hybrid loss
(no MSE: perceived clouds have no correspondence). The same windows are scored for "nothing moves".

    python bench/perceived_eval.py --data data/box_pushing-collected --checkpoints runs/.../model.pt [--split test]

Prints one row per model and the reference, then
`perceived: <model> <X>% below nothing moves (CD+HD, k=<k>, <split>, <n> windows)` per model.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from services.sim.dataset import episode_paths  # noqa: E402
from services.worldmodel.checkpoint import load_world_model  # noqa: E402
from services.worldmodel.data import EpisodeWindows  # noqa: E402
from services.worldmodel.train import evaluate, evaluate_no_motion  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", required=True, help="dataset folder with perceived/* in its episodes")
    p.add_argument("--checkpoints", nargs="+", required=True, help="model.pt files")
    p.add_argument("--split", default="test", choices=("train", "val", "test"), help="split (default test)")
    p.add_argument("--k", type=int, default=5, help="rollout steps (default 5)")
    p.add_argument("--alpha", type=float, default=0.5, help="Chamfer weight of the hybrid loss (default 0.5)")
    p.add_argument("--temperature", type=float, default=0.01, help="soft-Hausdorff temperature, m (default 0.01)")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    paths = episode_paths(args.data, args.split)
    windows = EpisodeWindows(paths, args.k, source="perceived")
    index = torch.arange(len(windows))
    still = evaluate_no_motion(windows, index, args.alpha, args.temperature)
    print(f"{len(paths)} {args.split} episodes, {len(windows)} windows of k={args.k}, perceived clouds")
    print(f"{'model':<40}{'loss':>10}{'CD m':>10}{'HD m':>10}{'CD+HD m':>10}")

    def row(name: str, f: dict) -> None:
        print(f"{name:<40}{f['loss']:>10.5f}{f['cd']:>10.5f}{f['hd']:>10.5f}{f['cd'] + f['hd']:>10.5f}")

    row("nothing moves", still)
    results = []
    for ckpt in args.checkpoints:
        model = load_world_model(ckpt)
        figures = evaluate(model.net, windows, index, args.alpha, args.temperature)
        row(model.name, figures)
        results.append((model.name, figures))
    for name, f in results:
        below = 100 * (1 - (f["cd"] + f["hd"]) / (still["cd"] + still["hd"]))
        print(f"perceived: {name} {below:.1f}% below nothing moves (CD+HD, k={args.k}, {args.split}, "
              f"{len(windows)} windows)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

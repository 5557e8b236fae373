"""How far apart ParticleFormer and its Chamfer-only ablation are on the validation split, epoch by epoch.

    python bench/val_gap.py TASK [TASK ...] [--models-dir models] [--from-epoch 12] [--preset cpu]

Reads the two training logs of each task (``models/TASK/particleformer/log.jsonl`` and
``models/TASK/particleformer-cd/log.jsonl``, or with ``--preset cpu`` the ``cpu``-preset pair
``particleformer-cpu/`` and ``particleformer-cd-cpu/``; validation split only, never the test split) and
prints, per epoch, the hybrid model's validation CD+HD over the ablation's as a percentage
(negative: the hybrid loss is ahead), then the range from ``--from-epoch`` on. When the range
straddles zero, one seed at this scale does not tell the two losses apart.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

KINDS = ("particleformer", "particleformer-cd")


def val_cd_hd(log: Path) -> dict[int, float]:
    """Validation CD+HD (m) per epoch of one ``log.jsonl``."""
    rows = (json.loads(line) for line in log.read_text().splitlines() if line.strip())
    return {int(r["epoch"]): float(r["val_cd"]) + float(r["val_hd"]) for r in rows if "val_cd" in r}


def gap_percent(models_dir: Path, task: str, preset: str = "") -> dict[int, float]:
    """Per epoch both runs reached: 100 * (hybrid / CD-only - 1). ``preset`` picks that preset's
    folders (``cpu``: ``particleformer-cpu/`` against ``particleformer-cd-cpu/``)."""
    suffix = f"-{preset}" if preset else ""
    hybrid, cd_only = (val_cd_hd(models_dir / task / f"{kind}{suffix}" / "log.jsonl") for kind in KINDS)
    return {e: 100.0 * (hybrid[e] / cd_only[e] - 1.0) for e in sorted(hybrid) if e in cd_only}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("tasks", nargs="+", help="task names with both training logs under --models-dir")
    ap.add_argument("--models-dir", type=Path, default=Path("models"))
    ap.add_argument("--from-epoch", type=int, default=12, help="first epoch of the summarised range")
    ap.add_argument("--preset", default="", help="compare a preset's folders, e.g. cpu: particleformer-cpu/ "
                    "against particleformer-cd-cpu/ (default: the cpu-small folders, no suffix)")
    args = ap.parse_args(argv)
    print("| task | gap per epoch (%) | min | max | last |")
    print("|---|---|---|---|---|")
    for task in args.tasks:
        try:
            gap = gap_percent(args.models_dir, task, args.preset)
        except FileNotFoundError as exc:
            print(f"| {task} | missing log: {exc.filename} | | | |")
            continue
        late = [g for e, g in gap.items() if e >= args.from_epoch]
        if not late:
            print(f"| {task} | no epoch >= {args.from_epoch} in both logs | | | |")
            continue
        per_epoch = " ".join(f"{e}:{g:+.1f}" for e, g in gap.items())
        print(f"| {task} | {per_epoch} | {min(late):+.1f} | {max(late):+.1f} | {gap[max(gap)]:+.1f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

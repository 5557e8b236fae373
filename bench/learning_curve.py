"""Learning curves: validation 5-step CD+HD against training windows seen, from `pf train` logs.

    python bench/learning_curve.py --run "box_pushing ParticleFormer=models/box_pushing/particleformer" \
                                   --run "box_pushing GBND=models/box_pushing/gbnd" ... \
                                   [--out results/learning_curve.png]

Each ``--run LABEL=DIR`` names a `pf train` output folder (or a shipped model folder): its
``log.jsonl`` gives, per epoch, the optimizer step and the validation CD and HD of k-step rollouts
(exact definitions, mean over the k steps) on the run's fixed validation windows, and its
checkpoint (``model.pt``, else ``last.pt``) the batch size, so windows seen = step x batch. The
plot has one panel per task (the label's first word), so runs compare on one task's windows.

Prints one Markdown table (CD+HD at a few fractions of each run, the last epoch, and the fall over
its last quarter: a run still falling there would gain from more compute; a flat one is limited by
the model or the data) and writes the plot.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def read_run(folder: Path) -> tuple[list[tuple[int, float]], int, float | None]:
    """([(windows seen, val CD+HD m)], batch size, no-motion val loss or None)."""
    from services.worldmodel.checkpoint import read_checkpoint

    ckpt_path = next((p for p in (folder / "model.pt", folder / "last.pt") if p.is_file()), None)
    if ckpt_path is None:
        raise SystemExit(f"{folder}: no model.pt or last.pt")
    ckpt = read_checkpoint(ckpt_path)
    batch = int(ckpt["train_config"]["batch_size"])
    history = [json.loads(line) for line in (folder / "log.jsonl").read_text().splitlines() if line.strip()]
    points = [(int(h["step"]) * batch, float(h["val_cd"]) + float(h["val_hd"])) for h in history if "val_cd" in h]
    return points, batch, (ckpt.get("metrics") or {}).get("val_no_motion_loss")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--run", action="append", required=True, metavar="LABEL=DIR")
    p.add_argument("--out", default="results/learning_curve.png")
    args = p.parse_args(argv)
    runs = []
    for spec in args.run:
        label, sep, folder = spec.partition("=")
        if not sep:
            raise SystemExit(f"--run takes LABEL=DIR, got {spec!r}")
        points, batch, _ = read_run(Path(folder))
        runs.append((label, points, batch))

    print("| run | batch | epochs | windows seen | val CD+HD m at 1/4 | at 1/2 | at 3/4 | last | last quarter's fall |")
    print("|---|---|---|---|---|---|---|---|---|")
    for label, pts, batch in runs:
        n = len(pts)
        at = [pts[max(0, round(n * f) - 1)][1] for f in (0.25, 0.5, 0.75)]
        fall = 100 * (1 - pts[-1][1] / at[2])
        print(f"| {label} | {batch} | {n} | {pts[-1][0]:,} | {at[0]:.4f} | {at[1]:.4f} | {at[2]:.4f} | {pts[-1][1]:.4f} "
              f"| {fall:.1f} % |")

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import NullFormatter

    tasks = list(dict.fromkeys(label.split()[0] for label, _, _ in runs))  # the label's first word, in order
    ncols = min(4, len(tasks))  # wrap onto rows of four panels
    nrows = -(-len(tasks) // ncols)
    fig, axes = plt.subplots(nrows, ncols, figsize=(5.2 * ncols, 4.6 * nrows), dpi=110, squeeze=False)
    for ax in axes.flat[len(tasks):]:
        ax.set_visible(False)
    for ax, task in zip(axes.flat, tasks):
        for label, pts, _ in runs:
            if label.split()[0] == task:
                ax.plot([w for w, _ in pts], [v for _, v in pts], label=label.split(maxsplit=1)[-1], marker=".",
                        markersize=3)
        ax.set_xscale("log")
        ax.xaxis.set_minor_formatter(NullFormatter())  # a run within one decade would label every minor tick
        ax.set_xlabel("training windows seen (5-step rollouts)")
        ax.set_title(task)
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)
    for row in axes:
        row[0].set_ylabel("validation CD + HD (m), mean over 5 steps")
    fig.suptitle("Learning curves (validation split, exact CD and HD)")
    fig.tight_layout()
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out)
    print(f"\nwrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Dataset generation throughput per task: episodes per hour, with and without rendering.

For each task it times `pf datagen`'s own code path (`services.sim.datagen.generate`, files written,
manifest updated) with --workers W on a fresh folder and reports wall-clock episodes per hour,
plus the median CPU seconds per episode (one process) and the rate those imply on W idle cores
(the machine this runs on is often shared, which slows the wall clock but not the CPU time).
The mixed figure is the rate of a dataset with equally many episodes of every task (harmonic
mean of the rates).

    .venv/bin/python bench/datagen.py --episodes 8 --workers 2 --render-episodes 2
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
os.environ.setdefault("MUJOCO_GL", "egl")

from services.sim import datagen as dg  # noqa: E402
from services.sim.tasks import TASKS  # noqa: E402


def measure(task: str, episodes: int, workers: int, frames: int, render: bool) -> tuple[float, float]:
    """(wall-clock episodes/hour, median in-worker CPU seconds per episode; nan with workers > 1)."""
    seconds: list[float] = []
    original = dg._work

    def timed(job):
        r = original(job)
        seconds.append(r["cpu_seconds"])
        return r

    with tempfile.TemporaryDirectory() as out:
        cfg = dg.DatagenConfig(task=task, episodes=episodes, out=out, workers=workers, frames=frames,
                               render=render, seed=1234)
        t0 = time.perf_counter()
        if workers == 1:
            dg._work = timed
        try:
            man = dg.generate(cfg, progress=False)
        finally:
            dg._work = original
        wall = time.perf_counter() - t0
    assert len(man["episodes"]) == episodes
    per_ep = statistics.median(seconds) if seconds else float("nan")
    return 3600.0 * episodes / wall, per_ep


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--episodes", type=int, default=8, help="episodes per task without rendering")
    p.add_argument("--render-episodes", type=int, default=2, help="episodes per task with rendering (0: skip)")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--frames", type=int, default=30)
    p.add_argument("--tasks", nargs="*", default=list(TASKS))
    args = p.parse_args()
    print(f"frames/episode {args.frames}, workers {args.workers}, cpu count {os.cpu_count()}, "
          f"load average {os.getloadavg()[0]:.2f}")
    w = args.workers
    print(f"{'task':16s} {'ep/h wall':>10s} {'cpu s/ep':>9s} {f'ep/h {w} idle':>12s} | "
          f"{'render: ep/h wall':>17s} {'cpu s/ep':>9s} {f'ep/h {w} idle':>12s}")
    cols: list[list[float]] = []
    for task in args.tasks:
        rate, _ = measure(task, args.episodes, w, args.frames, False)
        _, cpu = measure(task, max(2, args.episodes // 4), 1, args.frames, False)
        row = [rate, cpu, w * 3600.0 / cpu]
        if args.render_episodes:
            rate_r, _ = measure(task, args.render_episodes, min(w, args.render_episodes), args.frames, True)
            _, cpu_r = measure(task, 1, 1, args.frames, True)
            row += [rate_r, cpu_r, w * 3600.0 / cpu_r]
        cols.append(row)
        print(_row(task, row), flush=True)
    mixed = [len(cols) / sum(1 / r[i] for r in cols) if i % 3 != 1 else float("nan") for i in range(len(cols[0]))]
    print(_row("mixed", mixed))


def _row(name: str, row: list[float]) -> str:
    line = f"{name:16s} {row[0]:10.0f} {row[1]:9.2f} {row[2]:12.0f}"
    if len(row) > 3:
        line += f" | {row[3]:17.0f} {row[4]:9.2f} {row[5]:12.0f}"
    return line


if __name__ == "__main__":
    main()

"""Dataset generation throughput per task: episodes per hour, with and without rendering.

For each task it times `pf datagen`'s own code path (`services.sim.datagen.generate`, files written,
manifest updated) with --workers W on a fresh folder, and reports the median seconds per episode
of the in-worker simulation alongside wall-clock episodes per hour. The mixed figure is the
throughput of a dataset with equally many episodes of every task (harmonic mean of the rates).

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
    """(wall-clock episodes/hour, median in-worker seconds per episode)."""
    seconds: list[float] = []
    original = dg._work

    def timed(job):
        r = original(job)
        seconds.append(r["seconds"])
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
    per_ep = statistics.median(seconds) if seconds else wall * workers / episodes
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
    print(f"{'task':16s} {'ep/h':>8s} {'s/ep (1 core)':>14s} {'ep/h render':>12s} {'s/ep render':>12s}")
    rates, rates_r = [], []
    for task in args.tasks:
        rate, _ = measure(task, args.episodes, args.workers, args.frames, False)
        _, per_ep = measure(task, max(2, args.episodes // 4), 1, args.frames, False)
        rates.append(rate)
        line = f"{task:16s} {rate:8.0f} {per_ep:14.2f}"
        if args.render_episodes:
            rate_r, per_r = measure(task, args.render_episodes, min(args.workers, args.render_episodes),
                                    args.frames, True)
            rates_r.append(rate_r)
            line += f" {rate_r:12.0f} {per_r:12.2f}"
        print(line, flush=True)
    mixed = len(rates) / sum(1 / r for r in rates)
    line = f"{'mixed':16s} {mixed:8.0f} {'':14s}"
    if rates_r:
        line += f" {len(rates_r) / sum(1 / r for r in rates_r):12.0f}"
    print(line)


if __name__ == "__main__":
    main()

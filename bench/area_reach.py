"""What a hand-written sweep reaches on the area goals: can the rope put 80 % of the grains in the disc?

    python bench/area_reach.py [--goals 10] [--first-seed 100] [--spreads 0.95,0.6,0.45]

For each area goal of the rope_sweeping test layout (``services.sim.area``, the goals
``bench/closed_loop.py --goal area`` plans for), one scripted sweep per gripper spread: the
grippers first come to ``spread`` times the rope's length apart about their midpoint (a spread
below 1 bends the held rope into a scoop), then move together in 1 cm steps along the line from
their midpoint to the disc's centre, until the midpoint is half a radius past it. Printed per
spread: the share of grains inside at the end, the best share along the way, and how many goals
reach ``AREA_SHARE``. No model and no planner: this measures the world and the success rule, and
so what the planner's budget could reach with a rope it knows how to bend.
"""

from __future__ import annotations

import argparse
import logging
import statistics

import numpy as np

from services.sim.area import AREA_LAYOUT, AREA_SHARE, area_goal, grains_of
from services.sim.simulator import Simulator

STEP = 0.01  # metres the grippers move per command
BEND_PERIODS = 40  # control periods given to reach the new spread
PERIODS_PER_STEP = 2


def sweep(seed: int, spread: float) -> tuple[float, float]:
    """(share inside at the end, best share along the way) of one scripted sweep of world ``seed``."""
    _, area = area_goal(seed, 0.005)
    sim = Simulator("rope_sweeping", seed, layout=AREA_LAYOUT)
    pos = sim.world.tool_pos()
    mid = pos.mean(0)
    axis = pos[0] - pos[1]
    axis[2] = 0.0
    axis /= np.linalg.norm(axis)
    half = 0.5 * sim.world.spec.meta["length"] * spread
    for arm, target in zip(sim.arms, (mid + axis * half, mid - axis * half)):
        sim.command(arm, "ee_target", target, speed=0.05)
    for _ in range(BEND_PERIODS):
        sim.step()
    to_centre = np.r_[area.centre - mid[:2], 0.0]
    distance = float(np.linalg.norm(to_centre))
    direction = to_centre / distance
    best = 0.0
    for _ in range(int((distance + 0.5 * area.radius) / STEP)):
        for arm in sim.arms:
            sim.command(arm, "ee_delta", direction * STEP)
        for _ in range(PERIODS_PER_STEP):
            sim.step()
        best = max(best, area.share_inside(grains_of(sim)))
    return area.share_inside(grains_of(sim)), best


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--goals", type=int, default=10)
    parser.add_argument("--first-seed", type=int, default=100)
    parser.add_argument("--spreads", default="0.95,0.6,0.45", help="gripper spreads, fractions of the rope's length")
    args = parser.parse_args()
    logging.basicConfig(level=logging.WARNING)
    seeds, seed = [], args.first_seed
    while len(seeds) < args.goals:
        try:
            area_goal(seed, 0.005)
            seeds.append(seed)
        except RuntimeError:
            pass  # no valid area in this world: bench/closed_loop.py skips it too
        seed += 1
    print(f"rope_sweeping area goals, seeds {', '.join(map(str, seeds))}: one scripted sweep per spread, "
          f"success = at least {AREA_SHARE * 100:.0f} % of the grains inside\n")
    print("| gripper spread (of the rope's length) | reached | inside at the end % (median) | best inside % (median) "
          "| inside at the end % per goal |")
    print("|---|---|---|---|---|")
    for spread in (float(s) for s in args.spreads.split(",")):
        results = [sweep(s, spread) for s in seeds]
        reached = sum(end >= AREA_SHARE for end, _ in results)
        print(f"| {spread:.2f} | {reached}/{len(seeds)} | {statistics.median(e for e, _ in results) * 100:.0f} "
              f"| {statistics.median(b for _, b in results) * 100:.0f} | "
              f"{' '.join(f'{e * 100:.0f}' for e, _ in results)} |", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

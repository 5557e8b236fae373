"""The paper's sweeping test: sweep the grains of the rope_sweeping test layout into a target area.

The paper tests rope sweeping on the unseen layout (the rope on one side, the grains on the
other, ``--layout test``) by sweeping the grains into a designated area. Here the area is a disc
on the table that no training episode names (training episodes have no goal at all, and their
layout puts the rope among the grains):

- **centre**: the grains' start centroid moved ``AREA_OFFSET`` (8 cm) further from the rope, along
  the line from the grippers' midpoint to that centroid, turned by a draw within
  ``AREA_SPREAD_DEG`` (+-15 deg) of it (``SeedSequence([seed, AREA_SEED_STREAM])``: no dataset or
  other goal draws from it);
- **radius**: ``AREA_RADIUS`` (10 cm);
- **reachable**: the whole disc lies inside the box the grippers can be commanded to
  (``simulator.COMMAND_LO`` / ``COMMAND_HI`` in xy), so the rope can sweep a grain to any point of
  it; a draw that is not, or that already has ``AREA_MAX_START_SHARE`` of the grains inside, is
  redrawn, and a world where no draw of ``AREA_DRAWS`` is valid has no area goal (the bench skips
  it with a note, as it skips worlds without a centroid goal);
- **success**: at least ``AREA_SHARE`` (80 %) of the grains' centres inside the disc (in xy), as
  the paper's "into the area" reads for a pile that a straight rope spreads into a band; the start
  has 29-45 % inside (seeds 0-9, 100-109), and a sweep must carry the band of grains the rope pushes
  8 cm on without spilling it past the disc's sides.

The planner gets the area itself (``Goal.area``: centre, radius and the share to reach;
``services.planner.goal_kinds.AreaGoal``): its task term is the grains' mean distance outside a disc
2 cm smaller, so the plan pushes the grains still outside and leaves those inside where they are.
(Until this issue's second round it got the disc filled evenly as a goal cloud, whose Chamfer term
also asked the sweep to spread the pile over the whole disc; ``Goal.points`` still carries that
fill, for the live view.) The judge is the share inside.

The values were chosen on world seeds 0-9 (``python bench/closed_loop.py --task rope_sweeping --goal
area --first-seed 0``); the reported rows use seeds 100-109.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from services.common.messages import GRANULAR, Goal
from services.sim.simulator import COMMAND_HI, COMMAND_LO, Simulator

AREA_OFFSET = 0.08
AREA_RADIUS = 0.10
AREA_SHARE = 0.8
AREA_SPREAD_DEG = 15.0
AREA_SEED_STREAM = 2_000_029
AREA_LAYOUT = "test"
#: a start that already has this share inside is redrawn (a goal the start meets tests nothing)
AREA_MAX_START_SHARE = 0.5
AREA_DRAWS = 8


@dataclasses.dataclass(frozen=True)
class Area:
    """A disc on the table: ``centre`` (2,) and ``radius`` in metres."""

    centre: np.ndarray
    radius: float

    def share_inside(self, grains: np.ndarray) -> float:
        """Fraction of the grains' centres (G, 3 or 2) inside the disc, in xy."""
        d = np.linalg.norm(np.asarray(grains)[:, :2] - self.centre, axis=1)
        return float((d <= self.radius).mean())

    def fill(self, count: int, z: float) -> np.ndarray:
        """``count`` points covering the disc evenly (a sunflower pattern) at height ``z``: (count, 3) float32."""
        i = np.arange(count) + 0.5
        r = self.radius * np.sqrt(i / count)
        theta = i * math.pi * (3.0 - math.sqrt(5.0))
        pts = np.stack([self.centre[0] + r * np.cos(theta), self.centre[1] + r * np.sin(theta), np.full(count, z)], 1)
        return pts.astype(np.float32)

    def within(self, lo: np.ndarray, hi: np.ndarray) -> bool:
        """Whether the whole disc lies inside the xy box ``lo`` .. ``hi``."""
        return bool(np.all(self.centre - self.radius >= lo[:2]) and np.all(self.centre + self.radius <= hi[:2]))

    def label(self) -> str:
        return f"area r {self.radius * 100:.0f} cm at ({self.centre[0]:+.3f}, {self.centre[1]:+.3f})"


def grains_of(sim: Simulator) -> np.ndarray:
    """(G, 3) the grains' positions in ``sim``'s current world."""
    w = sim.world
    return w.particles()[w.material == GRANULAR]


def draw_area(sim: Simulator, rng: np.random.Generator) -> Area:
    """The target disc for ``sim``'s current rope_sweeping world (see the module docstring)."""
    grains = grains_of(sim)
    mid, centre = sim.world.tool_points()[:, :2].mean(0), grains[:, :2].mean(0)
    angle = math.atan2(centre[1] - mid[1], centre[0] - mid[0]) + math.radians(rng.uniform(-AREA_SPREAD_DEG,
                                                                                          AREA_SPREAD_DEG))
    return Area(centre + AREA_OFFSET * np.array([math.cos(angle), math.sin(angle)]), AREA_RADIUS)


def area_goal(seed: int, tolerance: float, share_margin: float = 0.0) -> tuple[Goal, Area]:
    """The area goal of rope_sweeping world ``seed`` on the test layout; the planner is asked for
    ``share_margin`` more of the grains inside than ``AREA_SHARE`` (a perceived cloud's count is noisy).

    Returns:
        (the Goal as the planner gets it: the disc filled with as many points as grains; the Area the
        judge uses).

    Raises:
        RuntimeError: no draw gave a reachable disc with less than ``AREA_MAX_START_SHARE`` of the
            grains inside at the start.
    """
    rng = np.random.default_rng([seed, AREA_SEED_STREAM])
    sim = Simulator("rope_sweeping", seed, layout=AREA_LAYOUT)
    grains = grains_of(sim)
    for _ in range(AREA_DRAWS):
        area = draw_area(sim, rng)
        start = area.share_inside(grains)
        if start < AREA_MAX_START_SHARE and area.within(COMMAND_LO, COMMAND_HI):
            z = float(grains[:, 2].mean())
            name = f"{area.label()}, {start * 100:.0f} % inside at the start"
            share = min(AREA_SHARE + share_margin, 1.0)
            return Goal(area=np.array([*area.centre, area.radius, share]), points=area.fill(len(grains), z),
                        name=name, tolerance=tolerance), area
    raise RuntimeError(f"rope_sweeping seed {seed}: no area of {AREA_DRAWS} draws lies within the grippers' "
                       f"reach with less than {AREA_MAX_START_SHARE * 100:.0f} % of the grains inside")

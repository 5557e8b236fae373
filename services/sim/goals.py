"""The closed-loop goals of the tasks, each made on the simulator's ground truth: box_pushing's pose
goals (`pf demo` and the closed-loop benchmark draw them alike: ``draw_goal``, ``box_goal``), and
the grains goals of rope_sweeping and cloth_gathering (where a scripted motion the planner never
sees leaves the grains: ``sweep_goal``, ``gather_goal``), named by their tasks' ``TaskSpec.goal``
(``services.common.tasks``). The ground-truth judge's rigid pose is
``services.common.geometry.rigid_pose``.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from typing import TYPE_CHECKING

import numpy as np
import torch

from services.common.geometry import PlanarPose, chamfer, footprint_yaw, pose_matrix, wrap
from services.common.messages import GRANULAR, Goal

if TYPE_CHECKING:
    from services.sim.simulator import Simulator

#: named goals for the rigid task: (distance m, direction deg, dyaw deg) of the box relative to its
#: start pose; the direction is measured from the pusher-to-box direction (0 = straight ahead)
NAMED_GOALS = {
    "short": (0.04, 0.0, 0.0),  # CI-sized
    "straight": (0.07, 0.0, 0.0),
    "left": (0.06, 25.0, 0.0),
    "right": (0.06, -25.0, 0.0),
    "turn": (0.06, 0.0, 12.0),
}
GOAL_SEED_OFFSET = 1_000_003  # goal draws never share a stream with dataset seeds
#: the drawn box goals, ``name: ((distance m), (direction deg), (turn deg))`` ranges: ``random`` is the
#: demo's and the benchmark's default; ``far`` the paper's harder ones, long pushes and large turns
#: that take the pusher round to another side of the box (``reapproach``) as the turn grows
DRAWN_GOALS = {
    "random": ((0.04, 0.08), (-30.0, 30.0), (-10.0, 10.0)),
    "far": ((0.10, 0.20), (-30.0, 30.0), (-60.0, 60.0)),
}
#: how much tighter than the verdict (m, degrees) the planner is asked to be on a box it sees through
#: perception: perception's box centre is off by up to 0.7 cm and its yaw by up to 2 deg (measured on
#: the demo layouts, ``tests/perception/test_with_sim.py`` checks the centre); a planner that stops at
#: the verdict's edge by its own estimate misses it by the truth
PERCEIVED_MARGIN_M = 0.007
PERCEIVED_MARGIN_DEG = 2.0
#: how much more of the grains than the verdict's share the planner is asked to bring inside an area goal's disc
#: when it sees them through perception: along scripted sweeps of the test layout the perceived share inside was
#: up to 9 points off the truth's, and in the closed loop the planner stopped at 92 % inside by perception's count
#: with 74 % by the truth's (seed 100: grains the rope hides are missing from the cloud, which keeps its 100 points
#: on the grains in view); 20 points asks it for every grain it sees, so it sweeps on until the verdict holds
PERCEIVED_MARGIN_SHARE = 0.20


def draw_goal(name: str, seed: int, push_heading: float = 0.0) -> tuple[str, tuple[float, float, float]]:
    """(label, (dx, dy, dyaw_rad)) for a named goal or `random` (seeded, unseen).

    `push_heading` is the direction (rad) from the pusher to the box; goals lie ahead of it,
    where a pusher can take the box. Drawn goals (``DRAWN_GOALS``): ``random`` 4-8 cm, within
    +-30 deg of straight ahead, turned by up to +-10 deg; ``far`` 10-20 cm, within +-30 deg,
    turned by up to +-60 deg; both drawn from a stream no dataset seed uses (``far-<seed>`` and
    ``random-<seed>`` share it: the same uniforms, scaled to their ranges).
    """
    if name in NAMED_GOALS:
        dist, direction, dyaw = NAMED_GOALS[name]
        label = name
    elif name in DRAWN_GOALS:
        rng = np.random.default_rng(seed + GOAL_SEED_OFFSET)
        dist, direction, dyaw = (rng.uniform(*bounds) for bounds in DRAWN_GOALS[name])
        label = f"{name}-{seed}"
    else:
        raise ValueError(f"goal must be one of {sorted(DRAWN_GOALS)} or {sorted(NAMED_GOALS)}, got {name!r}")
    heading = push_heading + math.radians(direction)
    return label, (dist * math.cos(heading), dist * math.sin(heading), math.radians(dyaw))


@dataclasses.dataclass(frozen=True)
class BoxGoal:
    """A pose goal for the box: where it starts, where it is to go, and how it was drawn.

    Attributes:
        label: the goal's name (``random-<seed>``, a named goal, or ``<cm>cm@<deg>deg``).
        start: the box's pose at the draw (its centroid, yaw 0: the reference of ``target``).
        target: where the box is to go, relative yaw (``start.compose(dx, dy, dyaw)``).
        offset: ``(dx m, dy m, dyaw rad)`` from the start.
        yaw: the goal's absolute yaw in the base frame (the box's footprint yaw plus the turn): what a
            Goal's ``object_pose`` carries.
    """

    label: str
    start: PlanarPose
    target: PlanarPose
    offset: tuple[float, float, float]
    yaw: float

    def pose(self) -> np.ndarray:
        """(4, 4) the Goal's ``object_pose`` row."""
        return pose_matrix(self.target.x, self.target.y, self.yaw)


def box_goal(box_points: np.ndarray, tool_points: np.ndarray, name: str | tuple[float, float, float],
             seed: int) -> BoxGoal:
    """The demo's goal for a box of (N, 3) ``box_points`` pushed by a tool of (M, 3) ``tool_points``.

    ``name`` is a `pf demo` goal name (``random``, ``straight``...: ``draw_goal`` from the
    pusher-to-box direction) or an explicit ``(distance m, direction deg, turn deg)`` relative to it.
    """
    xy = np.asarray(box_points)[:, :2].mean(0)
    tool_xy = np.asarray(tool_points)[:, :2].mean(0)
    heading = math.atan2(xy[1] - tool_xy[1], xy[0] - tool_xy[0])
    if isinstance(name, str):
        label, (dx, dy, dyaw) = draw_goal(name, seed, heading)
    else:
        dist, direction, turn = name
        label, dx, dy, dyaw = (f"{dist * 100:.0f}cm@{direction:.0f}deg", dist * math.cos(heading + math.radians(direction)),
                               dist * math.sin(heading + math.radians(direction)), math.radians(turn))
    start = PlanarPose(float(xy[0]), float(xy[1]), 0.0)
    pts = torch.from_numpy(np.ascontiguousarray(box_points))
    return BoxGoal(label, start, start.compose(dx, dy, dyaw), (dx, dy, dyaw),
                   wrap(float(footprint_yaw(pts)) + dyaw))


#: the rope_sweeping goal: where the grains end up after a scripted sweep the planner never sees,
#: both grippers moving together ``SWEEP_STEPS`` x ``SWEEP_STEP`` m in a straight line within
#: ``SWEEP_SPREAD_DEG`` of the direction from the grippers' midpoint to the pile (so the goal is
#: reachable by construction); a draw that moves the pile's centroid less than ``SWEEP_MIN_SHIFT``
#: is replaced by the next draw (a goal the start already meets tests nothing)
SWEEP_STEPS = 12
SWEEP_STEP = 0.015
SWEEP_SPREAD_DEG = 20.0
SWEEP_MIN_SHIFT = 0.03
SWEEP_DRAWS = 8
SWEEP_SEED_STREAM = 2_000_003  # goal draws use SeedSequence([seed, this]): no dataset draws from it


def _grains_goal(world, centre: np.ndarray, min_shift: float, tolerance: float, label: str,
                 max_shift: float = math.inf) -> tuple[Goal, np.ndarray] | None:
    """The grains of ``world`` as a goal (the Goal named ``label`` and their shift, and their (2,)
    centroid) when their centroid lies ``min_shift`` to ``max_shift`` from ``centre``; else None."""
    goal = world.particles()[world.material == GRANULAR]
    target = goal[:, :2].mean(0)
    shift = float(np.linalg.norm(target - centre))
    if not min_shift <= shift <= max_shift:
        return None
    return Goal(points=goal.astype(np.float32), name=f"{label} {shift * 100:.1f} cm)", tolerance=tolerance), target


def _scripted_start(task: str, seed: int) -> tuple[Simulator, np.ndarray, float]:
    """A private simulator of ``task``'s world ``seed`` for a scripted motion: (it, the grains' (2,)
    centroid, the direction from the tools' centroid to it, rad)."""
    from services.sim.simulator import Simulator  # mujoco: imported when a goal is made

    sim = Simulator(task, seed)
    w = sim.world
    centre = w.particles()[w.material == GRANULAR][:, :2].mean(0)
    tool = w.tool_points()[:, :2].mean(0)
    return sim, centre, math.atan2(centre[1] - tool[1], centre[0] - tool[0])


def _scripted_goal(task: str, seed: int, stream: int, draws: int, min_shift: float, tolerance: float,
                   motion: Callable[[Simulator, float, np.random.Generator], str],
                   max_shift: float = math.inf) -> tuple[Goal, np.ndarray] | None:
    """The first of ``draws`` scripted motions (``motion(sim, heading, rng) -> label`` on a fresh world
    ``seed``, its draws from ``SeedSequence([seed, stream])``) that moves the grains' centroid
    ``min_shift`` to ``max_shift``: where it leaves the grains, as a goal; None when none does."""
    rng = np.random.default_rng([seed, stream])
    for _ in range(draws):
        sim, centre, heading = _scripted_start(task, seed)
        label = motion(sim, heading, rng)
        found = _grains_goal(sim.world, centre, min_shift, tolerance, label, max_shift)
        if found is not None:
            return found
    return None


def sweep_goal(seed: int, tolerance: float) -> tuple[Goal, np.ndarray]:
    """The rope_sweeping goal for world ``seed`` (see ``SWEEP_STEPS``), made in a private simulator.

    Returns:
        (the Goal as the planner gets it: the grains' target cloud; the (2,) target centroid).

    Raises:
        RuntimeError: no draw moved the pile by ``SWEEP_MIN_SHIFT``.
    """
    def sweep(sim: Simulator, heading: float, rng: np.random.Generator) -> str:
        turn = rng.uniform(-SWEEP_SPREAD_DEG, SWEEP_SPREAD_DEG)
        angle = heading + math.radians(turn)
        step = SWEEP_STEP * np.array([math.cos(angle), math.sin(angle), 0.0])
        for _ in range(SWEEP_STEPS):
            for arm in sim.arms:
                sim.command(arm, "ee_delta", step)
            sim.step()
        return f"sweep {SWEEP_STEPS * SWEEP_STEP * 100:.0f}cm@{turn:+.0f}deg (pile"

    found = _scripted_goal("rope_sweeping", seed, SWEEP_SEED_STREAM, SWEEP_DRAWS, SWEEP_MIN_SHIFT, tolerance, sweep)
    if found is None:
        raise RuntimeError(f"rope_sweeping seed {seed}: no sweep of {SWEEP_DRAWS} draws moved the pile "
                           f"{SWEEP_MIN_SHIFT * 100:.0f} cm")
    return found


def grain_errors(grains: np.ndarray, goal: torch.Tensor, target: np.ndarray) -> tuple[float, float]:
    """How far grains (P, 3) are from a sweep goal: (centroid distance in xy to ``target`` (2,), Chamfer
    distance to the goal cloud (K, 3)), metres."""
    cd = float(chamfer(torch.from_numpy(np.ascontiguousarray(grains, np.float32))[None], goal[None])[0])
    return float(np.linalg.norm(grains[:, :2].mean(0) - target)), cd


#: the cloth_gathering goal: where the grains end up after a scripted lift the planner never sees:
#: the gripper (holding the cloth's edge where the world's seed grasped it) rises ``GATHER_LIFT``
#: (a draw, m) in steps of ``GATHER_STEP``, then moves ``GATHER_MOVE`` (a draw, m) level in a
#: direction drawn within ``GATHER_SPREAD_DEG`` of the one towards the grains' centroid, so the
#: grains slide and gather on the lifted cloth; a draw that moves their centroid less than
#: ``GATHER_MIN_SHIFT`` is replaced by the next draw
GATHER_LIFT = (0.07, 0.13)
GATHER_MOVE = (0.0, 0.05)
GATHER_STEP = 0.012
GATHER_SPREAD_DEG = 45.0
GATHER_MIN_SHIFT = 0.025
GATHER_DRAWS = 8
GATHER_SEED_STREAM = 2_000_011


def _straight(sim: Simulator, delta: np.ndarray, step: float) -> None:
    """Move every arm of ``sim`` by ``delta`` (3,) in equal steps of at most ``step`` per axis."""
    n = max(1, math.ceil(float(np.abs(delta).max()) / step - 1e-9))
    for _ in range(n):
        for arm in sim.arms:
            sim.command(arm, "ee_delta", delta / n)
        sim.step()


def gather_goal(seed: int, tolerance: float) -> tuple[Goal, np.ndarray]:
    """The cloth_gathering goal for world ``seed`` (see ``GATHER_LIFT``), made in a private simulator.

    Returns:
        (the Goal: the grains' target cloud; the (2,) target centroid).

    Raises:
        RuntimeError: no draw moved the grains' centroid by ``GATHER_MIN_SHIFT``.
    """
    def lift(sim: Simulator, heading: float, rng: np.random.Generator) -> str:
        up, move = rng.uniform(*GATHER_LIFT), rng.uniform(*GATHER_MOVE)
        turn = rng.uniform(-GATHER_SPREAD_DEG, GATHER_SPREAD_DEG)
        angle = heading + math.radians(turn)
        _straight(sim, np.array([0.0, 0.0, up]), GATHER_STEP)
        _straight(sim, np.array([move * math.cos(angle), move * math.sin(angle), 0.0]), GATHER_STEP)
        return f"lift {up * 100:.0f}cm, move {move * 100:.0f}cm@{turn:+.0f}deg (grains"

    found = _scripted_goal("cloth_gathering", seed, GATHER_SEED_STREAM, GATHER_DRAWS, GATHER_MIN_SHIFT, tolerance,
                           lift)
    if found is None:
        raise RuntimeError(f"cloth_gathering seed {seed}: no lift of {GATHER_DRAWS} draws moved the grains "
                           f"{GATHER_MIN_SHIFT * 100:.1f} cm")
    return found

#: cloth_gathering's far goals (``--goal far``, the paper's several-lift gathering): where the grains
#: end up after ``GATHER_FAR_LIFTS`` (a draw) lifts of the held edge, each up ``GATHER_FAR_LIFT`` (a
#: draw, m), then ``GATHER_FAR_DRAG`` (a draw, m) level away from the grains within
#: ``GATHER_SPREAD_DEG`` of the direction from them to the gripper (the cloth slides the grains
#: after it), then down again, all but the last; a draw that leaves the grains' centroid outside
#: ``GATHER_FAR_SHIFT`` of where it started is replaced by the next draw
GATHER_FAR_LIFTS = (2, 3)
GATHER_FAR_LIFT = (0.07, 0.11)
GATHER_FAR_DRAG = (0.02, 0.035)
GATHER_FAR_SHIFT = (0.06, 0.10)
GATHER_FAR_DRAWS = 6
GATHER_FAR_SEED_STREAM = 2_000_017


def gather_far_goal(seed: int, tolerance: float) -> tuple[Goal, np.ndarray]:
    """The cloth_gathering far goal for world ``seed`` (see ``GATHER_FAR_LIFTS``), made in a private
    simulator: (the Goal: the grains' target cloud; the (2,) target centroid).

    Raises:
        RuntimeError: no draw left the grains' centroid ``GATHER_FAR_SHIFT`` from its start.
    """
    def lifts(sim: Simulator, heading: float, rng: np.random.Generator) -> str:
        n = int(rng.integers(GATHER_FAR_LIFTS[0], GATHER_FAR_LIFTS[1] + 1))
        up, drag = rng.uniform(*GATHER_FAR_LIFT), rng.uniform(*GATHER_FAR_DRAG)
        turn = rng.uniform(-GATHER_SPREAD_DEG, GATHER_SPREAD_DEG)
        angle = heading + math.pi + math.radians(turn)
        for k in range(n):
            _straight(sim, np.array([0.0, 0.0, up]), GATHER_STEP)
            _straight(sim, np.array([drag * math.cos(angle), drag * math.sin(angle), 0.0]), GATHER_STEP)
            if k < n - 1:
                _straight(sim, np.array([0.0, 0.0, -up]), GATHER_STEP)
        return f"{n} lifts {up * 100:.0f}cm, drag {drag * 100:.0f}cm@{turn:+.0f}deg each (grains"

    lo, hi = GATHER_FAR_SHIFT
    found = _scripted_goal("cloth_gathering", seed, GATHER_FAR_SEED_STREAM, GATHER_FAR_DRAWS, lo, tolerance, lifts, hi)
    if found is None:
        raise RuntimeError(f"cloth_gathering seed {seed}: no {GATHER_FAR_DRAWS} draws of several lifts left the "
                           f"grains {lo * 100:.0f}-{hi * 100:.0f} cm from their start")
    return found


#: ``--goal far`` of the grains tasks that have one (box_pushing's far goals are ``DRAWN_GOALS["far"]``)
FAR_GRAIN_GOALS: dict[str, Callable[[int, float], tuple[Goal, np.ndarray]]] = {"cloth_gathering": gather_far_goal}

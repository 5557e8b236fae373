"""Random interaction policies like the paper's data: random pushes, grasp-and-move, two-gripper moves.

A policy first places its tools (`reset`, before the first recorded frame), then returns one per-arm
displacement per control period (`act`). Motions are planned as straight segments cut into steps
no longer than a speed limit, clipped to the workspace, and aimed at the objects so the tool is in
contact most of the time.

Legend: K arms, A = 3 * K action width, N object particles.
"""

from __future__ import annotations

import collections
import dataclasses
import logging

import numpy as np

from services.sim.world import WORKSPACE_HI, WORKSPACE_LO, World

log = logging.getLogger(__name__)

LIFT_Z = 0.10       # m, tool height when repositioning in the air
MAX_AIR_STEP = 0.08  # m per control period when not in contact


def _segment(start: np.ndarray, end: np.ndarray, step: float) -> list[np.ndarray]:
    """Displacements (each of length <= step) that move ``start`` to ``end``."""
    delta = end - start
    n = max(1, int(np.ceil(np.linalg.norm(delta) / step - 1e-9)))
    return [delta / n] * n


def _clip(p: np.ndarray) -> np.ndarray:
    return np.clip(p, WORKSPACE_LO, WORKSPACE_HI)


@dataclasses.dataclass
class PushPolicy:
    """Random straight pushes through random object particles, repositioning through the air between.

    Attributes:
        tool_radius: clearance the tool needs around each footprint point (m).
        footprint: (F, 2) tool outline points in its own frame (default: its origin); a push starts
            where every footprint point clears every particle.
        height: tool tip height while pushing (m).
        speed: (lo, hi) push speed in m per control period.
        length: (lo, hi) push length beyond the chosen contact point (m).
        yaw: tool yaw (fixed over the episode); pushes go along the tool's local x (a flat pusher's
            normal) within ``cone`` radians, either sign. None: any direction (cylinder).
        cone: half-angle of the allowed push directions around the yaw axis.
        aim: if set, push towards the objects' centroid through the chosen point, within this many
            radians (compact objects such as a box: pushes that graze it waste steps).
        keep_lo, keep_hi: xy box the pushed objects' centroid should stay in; pushes that would
            carry it out are redrawn (objects stay on the table).
    """

    tool_radius: float
    footprint: np.ndarray | None = None
    height: float = 0.004
    speed: tuple[float, float] = (0.005, 0.02)
    length: tuple[float, float] = (0.06, 0.16)
    yaw: float | None = None
    cone: float = 0.5
    aim: float | None = None
    keep_lo: tuple[float, float] = (0.30, -0.18)
    keep_hi: tuple[float, float] = (0.62, 0.18)

    def __post_init__(self) -> None:
        if self.tool_radius <= 0:
            raise ValueError(f"tool_radius must be > 0, got {self.tool_radius}")
        fp = np.zeros((1, 2)) if self.footprint is None else np.asarray(self.footprint, float)[:, :2]
        if self.yaw is not None:
            c, s = np.cos(self.yaw), np.sin(self.yaw)
            fp = fp @ np.array([[c, s], [-s, c]])
        self._footprint = fp
        self._queue: collections.deque = collections.deque()

    def _direction(self, rng: np.random.Generator, towards: np.ndarray) -> np.ndarray:
        if self.yaw is None and self.aim is not None and np.linalg.norm(towards[:2]) > 1e-6:
            a = np.arctan2(towards[1], towards[0]) + rng.uniform(-self.aim, self.aim)
        elif self.yaw is None:
            a = rng.uniform(0, 2 * np.pi)
        else:
            a = self.yaw + rng.uniform(-self.cone, self.cone) + (np.pi if rng.random() < 0.5 else 0.0)
        return np.array([np.cos(a), np.sin(a), 0.0])

    def _plan(self, points: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """A push: start (behind the objects, clear of them) and end point."""
        target = points[rng.integers(len(points))].astype(float)
        target[2] = self.height
        centroid = points.mean(0)
        for _ in range(20):
            d = self._direction(rng, centroid - target)
            length = rng.uniform(*self.length)
            after = centroid[:2] + d[:2] * length
            if np.any(after < self.keep_lo) or np.any(after > self.keep_hi):
                continue
            start = target.copy()
            for _ in range(60):  # back off until clear of every particle
                foot = self._footprint + start[:2]
                gap = np.linalg.norm(points[:, None, :2] - foot[None], axis=2).min()
                if gap > self.tool_radius + 0.012:
                    break
                start -= d * 0.01
            end = target + d * length
            if np.all(start[:2] > WORKSPACE_LO[:2]) and np.all(start[:2] < WORKSPACE_HI[:2]):
                return start, _clip(end)
        # no direction keeps the objects inside: push them back towards the middle
        d = np.array([*(np.add(self.keep_lo, self.keep_hi) / 2 - centroid[:2]), 0.0])
        d /= max(np.linalg.norm(d), 1e-9)
        start = target - d * (np.ptp(points[:, :2], axis=0).max() + self.tool_radius + 0.015)
        return _clip(start), _clip(target + d * self.length[0])

    def reset(self, world: World, rng: np.random.Generator) -> None:
        start, end = self._plan(world.particles(), rng)
        world.place_tool(0, start, yaw=self.yaw if self.yaw is not None else 0.0)
        self._queue = collections.deque(_segment(start, end, rng.uniform(*self.speed)))

    def act(self, world: World, rng: np.random.Generator) -> np.ndarray:
        if not self._queue:
            pos = world.tool_pos()[0]
            start, end = self._plan(world.particles(), rng)
            up, over = pos.copy(), start.copy()
            up[2] = over[2] = LIFT_Z
            moves = _segment(pos, up, MAX_AIR_STEP) + _segment(up, over, MAX_AIR_STEP)
            moves += _segment(over, start, MAX_AIR_STEP) + _segment(start, end, rng.uniform(*self.speed))
            self._queue.extend(moves)
        return self._queue.popleft().astype(np.float32)


@dataclasses.dataclass
class GraspMovePolicy:
    """One gripper holds a flex vertex and moves it through random waypoints.

    Attributes:
        flex: flex name; ``vertices``: candidate grasp vertex indices (one is drawn).
        reach: max horizontal distance of a waypoint from the grasp's start (m).
        z: (lo, hi) waypoint height (m).
        speed: (lo, hi) m per control period.
        lift_first: start with a vertical lift to a random height in ``z`` (cloth gathering).
    """

    flex: str
    vertices: tuple[int, ...]
    reach: float = 0.12
    z: tuple[float, float] = (0.02, 0.18)
    speed: tuple[float, float] = (0.01, 0.03)
    lift_first: bool = False

    def __post_init__(self) -> None:
        if not self.vertices:
            raise ValueError("vertices must not be empty")
        self._queue: collections.deque = collections.deque()
        self._origin = np.zeros(3)

    def reset(self, world: World, rng: np.random.Generator) -> None:
        world.grasp(0, self.flex, int(rng.choice(self.vertices)))
        self._origin = world.tool_pos()[0]
        if self.lift_first:
            top = self._origin + [0, 0, rng.uniform(*self.z)]
            self._queue.extend(_segment(self._origin, top, rng.uniform(*self.speed)))

    def act(self, world: World, rng: np.random.Generator) -> np.ndarray:
        if not self._queue:
            pos = world.tool_pos()[0]
            a, r = rng.uniform(0, 2 * np.pi), self.reach * np.sqrt(rng.random())
            goal = _clip(self._origin + [r * np.cos(a), r * np.sin(a), 0.0])
            goal[2] = rng.uniform(*self.z)
            self._queue.extend(_segment(pos, goal, rng.uniform(*self.speed)))
        return self._queue.popleft().astype(np.float32)


@dataclasses.dataclass
class BimanualRopePolicy:
    """Two grippers hold a rope's ends and drag it across the table towards a target region.

    Each waypoint moves the grippers' midpoint towards and past the centre of object ``target_id``
    (the box or the grains) along a direction near the one from the midpoint to it, and draws a new
    gripper spread within ``spread`` fractions of the rope length, so the rope is never stretched.

    Attributes:
        flex: rope flex name; ``ends``: its two end vertex indices.
        rope_length: rest length (m).
        target_id: object id of what the rope should push.
        z: (lo, hi) gripper height (m).
        speed: (lo, hi) m per control period.
    """

    flex: str
    ends: tuple[int, int]
    rope_length: float
    target_id: int
    z: tuple[float, float] = (0.008, 0.03)
    speed: tuple[float, float] = (0.008, 0.02)
    spread: tuple[float, float] = (0.6, 0.9)

    def __post_init__(self) -> None:
        if self.rope_length <= 0:
            raise ValueError(f"rope_length must be > 0, got {self.rope_length}")
        self._queue: collections.deque = collections.deque()

    def reset(self, world: World, rng: np.random.Generator) -> None:
        world.grasp(0, self.flex, self.ends[0])
        world.grasp(1, self.flex, self.ends[1])

    def _move_to(self, pos: np.ndarray, goal_mid: np.ndarray, side: np.ndarray, rng: np.random.Generator,
                 spread: tuple[float, float] | None = None) -> None:
        """Queue equal steps that bring the grippers at ``pos`` (2, 3) to either side of ``goal_mid`` (3,)
        along the unit ``side`` (3,), a new spread of the rope's length apart (drawn within ``spread``,
        default ``self.spread``), at new heights."""
        half = 0.5 * self.rope_length * rng.uniform(*(spread or self.spread))
        goals = np.stack([goal_mid + side * half, goal_mid - side * half])
        goals[:, 2] = rng.uniform(*self.z, size=2)
        goals = _clip(goals)
        speed = rng.uniform(*self.speed)
        n = max(1, int(np.ceil(np.linalg.norm(goals - pos, axis=1).max() / speed)))
        self._queue.extend([((goals - pos) / n).reshape(-1)] * n)

    def act(self, world: World, rng: np.random.Generator) -> np.ndarray:
        if not self._queue:
            pos = world.tool_pos()  # (2, 3)
            mid = pos.mean(0)
            target = world.particles()[world.object_id == self.target_id].mean(0)
            target[2] = mid[2]
            a = np.arctan2(*(target - mid)[1::-1]) + rng.uniform(-0.6, 0.6)
            d = np.array([np.cos(a), np.sin(a), 0.0])
            goal_mid = target + d * rng.uniform(0.04, 0.15)
            goal_mid = mid + (goal_mid - mid) * rng.uniform(0.4, 1.0)
            side = np.array([-d[1], d[0], 0.0])
            # keep the arms' order along the side axis so the rope never crosses itself
            if np.dot(pos[0] - pos[1], side) < 0:
                side = -side
            self._move_to(pos, goal_mid, side, rng)
        return self._queue.popleft().astype(np.float32)


@dataclasses.dataclass
class SweepRopePolicy(BimanualRopePolicy):
    """Two grippers sweep a held rope across the table, through the grains (rope_sweeping's data).

    Each sweep moves the rope about along its own normal (within ``turn`` rad), towards the side of
    it that holds more of object ``target_id``'s particles within the rope's span (the other side
    about one sweep in seven), ``reach`` metres, turning the rope by up to ``twist`` rad and drawing a new
    gripper spread within ``spread`` fractions of its length; the grippers stay low (``z``) so the
    whole rope touches the table. A rope that wandered more than ``leash`` from the grains' centroid
    sweeps back towards it. So the rope drives into the grains in most windows, from either layout:
    among them (train) or beside them (test). A share ``scoop`` of the sweeps (0 in the shipped data)
    draws the spread within ``scoop_spread`` instead: the grippers close while they drive, the rope's
    middle trails, and the rope carries the grains in its bend, as the planner's area sweeps do
    (``services/planner/sweeping.py``).

    Attributes:
        flex, ends, rope_length, z, speed: as ``BimanualRopePolicy``'s (lower and faster here).
        target_id: object id of what the rope should sweep.
        spread, reach, turn, twist, leash, scoop, scoop_spread: as above.
    """

    z: tuple[float, float] = (0.005, 0.012)
    speed: tuple[float, float] = (0.017, 0.02)
    spread: tuple[float, float] = (0.88, 0.97)
    reach: tuple[float, float] = (0.10, 0.18)
    turn: float = 0.5
    twist: float = 0.1
    leash: float = 0.12
    scoop: float = 0.0
    scoop_spread: tuple[float, float] = (0.55, 0.8)

    def __post_init__(self) -> None:
        super().__post_init__()
        if not 0 <= self.scoop <= 1:
            raise ValueError(f"scoop must be a share in [0, 1], got {self.scoop}")

    def _direction(self, pos: np.ndarray, grains: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """(3,) unit sweep direction in the table plane from tool positions (2, 3) and grains (G, 3)."""
        mid = pos.mean(0)
        to_centre = grains.mean(0) - mid
        to_centre[2] = 0.0
        if np.linalg.norm(to_centre) > self.leash:
            a = np.arctan2(to_centre[1], to_centre[0])
        else:
            axis = (pos[0] - pos[1])[:2]
            axis /= max(np.linalg.norm(axis), 1e-9)
            normal = np.array([-axis[1], axis[0]])
            rel = grains[:, :2] - mid[:2]
            span = np.abs(rel @ axis) < 0.5 * np.linalg.norm(pos[0, :2] - pos[1, :2])
            ahead = rel @ normal
            sign = 1.0 if (span & (ahead > 0)).sum() >= (span & (ahead < 0)).sum() else -1.0
            if rng.random() < 0.15:
                sign = -sign
            a = np.arctan2(sign * normal[1], sign * normal[0])
        a += rng.uniform(-self.turn, self.turn)
        return np.array([np.cos(a), np.sin(a), 0.0])

    def act(self, world: World, rng: np.random.Generator) -> np.ndarray:
        if not self._queue:
            pos = world.tool_pos()  # (2, 3)
            d = self._direction(pos, world.particles()[world.object_id == self.target_id], rng)
            goal_mid = pos.mean(0) + d * rng.uniform(*self.reach)
            # the rope turned by up to `twist`, keeping the arms' order along it so it never crosses itself
            axis = pos[0] - pos[1]
            axis[2] = 0.0
            axis /= max(np.linalg.norm(axis), 1e-9)
            c, s = np.cos(tw := rng.uniform(-self.twist, self.twist)), np.sin(tw)
            side = np.array([c * axis[0] - s * axis[1], s * axis[0] + c * axis[1], 0.0])
            # drawn only where scoops are asked for, so the shipped data's random stream is unchanged
            bend = self.scoop > 0 and rng.random() < self.scoop
            self._move_to(pos, goal_mid, side, rng, self.scoop_spread if bend else None)
        return self._queue.popleft().astype(np.float32)

"""The seven tasks: one scene builder each, randomised from a seed, plus its interaction policy.

Randomisation ranges (uniform unless noted) are documented in ``docs/dataset.md``. Particle counts
are fixed per task (so every episode of a task has the same N): box 150, rope 150, cloth 200,
grains one particle per grain (granular 150, cloth_gathering 80, rope_sweeping 100).

Granular piles take most of an episode's cost to settle, so the granular task draws one of
`PILE_VARIANTS` pile layouts (settled once per process and cached, see ``services.sim.episode``)
and moves the settled pile by a random planar rigid transform per episode.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping
from typing import Any

import mujoco
import numpy as np

from services.common.tasks import TaskSpec, get_task_spec, register
from services.sim import mjcf
from services.sim.dataset import CLOTH, GRANULAR, RIGID, ROPE
from services.sim.policies import BimanualRopePolicy, GraspMovePolicy, PushPolicy, SweepRopePolicy
from services.sim.world import SceneSpec, ToolSpec, Tracker, World, chain_linear, grid_bilinear

PILE_VARIANTS = 16
ROPE_SPACING = 0.015        # m between rope vertices (must exceed twice the radius)
#: two grippers holding a rope's ends stay at most this fraction of its length apart: pulling them
#: further would tear a real rope (or pull it out of the fingers); in MuJoCo the stiff edge constraints
#: fight the grasps and fling the grains it touches metres away in one step (`Simulator` enforces it)
ROPE_MAX_SPREAD = 0.98
#: scene layouts: ``train`` the scenes datasets are generated from, ``test`` the unseen scene the
#: closed loop is judged in (the paper's rope sweeping trains with the rope among the grains and tests
#: with the rope on one side, the grains on the other); a task with one layout uses it for both
LAYOUTS = ("train", "test")
OBJ_LO = np.array([0.36, -0.12])   # region where objects are spawned (m)
OBJ_HI = np.array([0.56, 0.12])


@dataclasses.dataclass(frozen=True)
class Task:
    """A task's scene: its builder and its policy factory. What else a task is (its materials, arms,
    planning, goals) is its row in ``services.common.tasks`` (``spec``); ``register_task`` adds both.

    Attributes:
        name: CLI name (the key of its ``TaskSpec``).
        build: rng -> SceneSpec.
        policy: (spec, rng) -> policy with ``reset(world, rng)`` and ``act(world, rng)``.
        prepare: optional (world, spec, rng) -> None run after settling (per-episode transforms).
        build_test: rng -> SceneSpec of the ``test`` layout, where it differs from ``build``'s (the
            ``train`` layout).
        variants: other data policies by name, (spec, rng) -> policy (``pf datagen --policy NAME``;
            ``policy`` is the default one, which the shipped data used).
    """

    name: str
    build: Callable[[np.random.Generator], SceneSpec]
    policy: Callable[[SceneSpec, np.random.Generator], object]
    prepare: Callable[[World, SceneSpec, np.random.Generator], None] | None = None
    build_test: Callable[[np.random.Generator], SceneSpec] | None = None
    variants: Mapping[str, Callable[[SceneSpec, np.random.Generator], object]] = dataclasses.field(
        default_factory=dict)

    def check_policy(self, variant: str) -> None:
        """Raise ValueError naming the known variants unless ``variant`` is one ("" the default policy)."""
        if variant and variant not in self.variants:
            known = ", ".join(self.variants) or "none"
            raise ValueError(f"task {self.name!r} has no policy {variant!r}; its variants: {known}")

    def make_policy(self, spec: SceneSpec, rng: np.random.Generator, variant: str = "") -> object:
        """The data policy ``variant`` ("" the default one) for scene ``spec``."""
        self.check_policy(variant)
        return self.variants[variant](spec, rng) if variant else self.policy(spec, rng)

    @property
    def spec(self) -> TaskSpec:
        return get_task_spec(self.name)

    @property
    def materials(self) -> tuple[int, ...]:
        """The objects' material codes (``TaskSpec.materials``)."""
        return self.spec.materials

    def scene(self, rng: np.random.Generator, layout: str = "train") -> SceneSpec:
        """The scene of ``layout`` (``LAYOUTS``) drawn from ``rng``."""
        if layout not in LAYOUTS:
            raise ValueError(f"unknown layout {layout!r}; known: {', '.join(LAYOUTS)}")
        return (self.build_test or self.build)(rng) if layout == "test" else self.build(rng)


# -- shared pieces ------------------------------------------------------------------------------------------------

def _rope_trackers(object_id: int, n_vert: int, n_points: int) -> Tracker:
    """Points evenly spaced along the rope centreline, interpolated between neighbouring vertices."""
    index, weight = chain_linear(n_vert, n_points)
    return Tracker(object_id, ROPE, "flex", name="rope", index=index, weight=weight)


def _cloth_tracker(object_id: int, n: int, n_points: int, rng: np.random.Generator) -> Tracker:
    """Points at random places of the cloth, bilinear in their grid cell (vertex index = i * n + j)."""
    index, weight = grid_bilinear(rng.uniform(0, n - 1, (n_points, 2)), n)
    return Tracker(object_id, CLOTH, "flex", name="cloth", index=index, weight=weight)


def _scatter(rng: np.random.Generator, n: int, radius: float, lo, hi, z: float, gap: float = 0.0015,
             layers: int = 1) -> np.ndarray:
    """(n, 3) non-overlapping sphere centres in an xy box, ``layers`` deep above height ``z``."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    pts: list[np.ndarray] = []
    for _ in range(200 * n):
        p = np.array([*rng.uniform(lo, hi), z + (2 * radius + gap) * rng.integers(layers) + rng.uniform(0, gap)])
        if not pts or np.linalg.norm(np.asarray(pts) - p, axis=1).min() > 2 * radius + gap:
            pts.append(p)
            if len(pts) == n:
                return np.asarray(pts)
    raise ValueError(f"could not place {n} grains of radius {radius} in {lo}..{hi} with {layers} layers")


def _pile(rng: np.random.Generator, n: int, radius: float, centres: np.ndarray, spread: float) -> np.ndarray:
    """(n, 3) non-overlapping centres heaped around ``centres`` (C, 2), to settle into piles."""
    pts: list[np.ndarray] = []
    for _ in range(400 * n):
        c = centres[rng.integers(len(centres))]
        r, a = spread * np.sqrt(rng.random()), rng.uniform(0, 2 * np.pi)
        p = np.array([c[0] + r * np.cos(a), c[1] + r * np.sin(a), radius + 0.001 + rng.uniform(0, 14 * radius)])
        if not pts or np.linalg.norm(np.asarray(pts) - p, axis=1).min() > 2.05 * radius:
            pts.append(p)
            if len(pts) == n:
                return np.asarray(pts)
    raise ValueError(f"could not heap {n} grains of radius {radius}")


def _xy(rng: np.random.Generator, margin: float = 0.0) -> np.ndarray:
    return rng.uniform(OBJ_LO + margin, OBJ_HI - margin)


def _yaw_dir(yaw: float) -> np.ndarray:
    return np.array([np.cos(yaw), np.sin(yaw), 0.0])


def planar_transform(world: World, yaw: float, shift: np.ndarray, centre: np.ndarray) -> None:
    """Rotate by ``yaw`` about the vertical through ``centre`` and shift by ``shift`` (xy) every body
    that moves on three world-axis slide joints (grains, flex vertices); velocities rotate too."""
    m, d = world.model, world.data
    c, s = np.cos(yaw), np.sin(yaw)
    R = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
    for b in range(1, m.nbody):
        if m.body_jntnum[b] != 3 or m.body_mocapid[b] >= 0:
            continue
        j = m.body_jntadr[b]
        if not np.all(m.jnt_type[j:j + 3] == 2):
            continue
        qa, va = m.jnt_qposadr[j], m.jnt_dofadr[j]
        p0 = m.body_pos[b] if m.body_parentid[b] == 0 else d.xpos[m.body_parentid[b]]
        p = p0 + d.qpos[qa:qa + 3]
        new = R @ (p - [centre[0], centre[1], 0]) + [centre[0] + shift[0], centre[1] + shift[1], 0]
        d.qpos[qa:qa + 3] = new - p0
        d.qvel[va:va + 3] = R @ d.qvel[va:va + 3]
    mujoco.mj_forward(m, d)


# -- pushing tasks ------------------------------------------------------------------------------------------------

def build_box_pushing(rng: np.random.Generator) -> SceneSpec:
    half = np.array([rng.uniform(0.025, 0.05), rng.uniform(0.025, 0.05), rng.uniform(0.02, 0.035)])
    pos = np.array([*_xy(rng, 0.03), half[2]])
    r = rng.uniform(0.01, 0.015)
    xml = (mjcf.header("Newton", "implicitfast")
           + mjcf.box_body("box", pos, rng.uniform(0, 2 * np.pi), half, rng.uniform(0.1, 0.4), rng.uniform(0.3, 0.7))
           + mjcf.cylinder_pusher("pusher", r, 0.04) + mjcf.finish([]))
    return SceneSpec("box_pushing", xml, [{"id": 1, "name": "box", "material": RIGID}],
                     [Tracker(1, RIGID, "body", name="box", local=mjcf.box_surface_points(half, 150, rng))],
                     [ToolSpec("pusher", 0, "cylinder", mjcf.cylinder_points(r))], settle_s=0.05,
                     meta={"tool_radius": r})


def build_rope(rng: np.random.Generator) -> SceneSpec:
    n = int(round(rng.uniform(0.3, 0.45) / ROPE_SPACING)) + 1
    radius = rng.uniform(0.004, 0.006)
    r = rng.uniform(0.01, 0.015)
    xml = (mjcf.header("Newton", "discrete")
           + mjcf.rope_flex("rope", [*_xy(rng), radius + 0.0005], rng.uniform(0, np.pi), n, ROPE_SPACING, radius,
                            rng.uniform(0.02, 0.06), 10 ** rng.uniform(4, 5), rng.uniform(0.4, 0.8))
           + mjcf.cylinder_pusher("pusher", r, 0.04) + mjcf.finish([]))
    return SceneSpec("rope", xml, [{"id": 1, "name": "rope", "material": ROPE}], [_rope_trackers(1, n, 150)],
                     [ToolSpec("pusher", 0, "cylinder", mjcf.cylinder_points(r))], settle_s=0.1,
                     meta={"tool_radius": r, "rope_vertices": n})


def build_granular(rng: np.random.Generator) -> SceneSpec:
    variant = int(rng.integers(PILE_VARIANTS))
    # Everything that shapes the settled pile comes from the variant alone, so a cached settled state
    # is the same whichever seed settled it first.
    vr = np.random.default_rng(10_000 + variant)
    radius = vr.uniform(0.0035, 0.0045)
    centres = np.asarray([_xy(vr, 0.04) for _ in range(vr.integers(1, 4))])
    grains = _pile(vr, 150, radius, centres, spread=vr.uniform(0.03, 0.045) / np.sqrt(len(centres)))
    half_w = rng.uniform(0.035, 0.06)
    xml = (mjcf.header("Newton", "implicitfast")
           + mjcf.grain_bodies("g", grains, radius, 0.002, vr.uniform(0.4, 0.8))
           + mjcf.flat_pusher("pusher", half_w, 0.005, 0.03) + mjcf.finish([]))
    return SceneSpec("granular", xml, [{"id": 1, "name": "grains", "material": GRANULAR}],
                     [Tracker(1, GRANULAR, "bodies", bodies=tuple(f"g{i}" for i in range(len(grains))))],
                     [ToolSpec("pusher", 0, "flat", mjcf.flat_points(half_w))], settle_s=0.6,
                     meta={"tool_radius": 0.006, "settle_key": f"granular/v{variant}", "yaw": rng.uniform(0, np.pi)})


def prepare_granular(world: World, spec: SceneSpec, rng: np.random.Generator) -> None:
    pts = world.particles()
    centre = pts[:, :2].mean(0)
    planar_transform(world, rng.uniform(0, 2 * np.pi), _xy(rng, 0.03) - centre, centre)


def _push_policy(spec: SceneSpec, rng: np.random.Generator) -> PushPolicy:
    tool = spec.tools[0]
    return PushPolicy(tool_radius=spec.meta["tool_radius"], footprint=tool.points[:, :2] if tool.kind == "flat" else None,
                      yaw=spec.meta.get("yaw"), aim=0.8 if spec.task == "box_pushing" else None)


# -- grasping tasks -----------------------------------------------------------------------------------------------

CLOTH_N = 12


def _cloth_xml(rng: np.random.Generator, side: float, young=(3e5, 8e5)) -> tuple[str, np.ndarray, float]:
    centre = np.array([*_xy(rng, 0.02), 0.0012])
    yaw = rng.uniform(0, np.pi)
    frag = mjcf.cloth_flex("cloth", centre, yaw, CLOTH_N, side / (CLOTH_N - 1), rng.uniform(0.03, 0.08),
                           rng.uniform(*young), rng.uniform(0.6, 1.0))
    return frag, centre, yaw


def build_cloth(rng: np.random.Generator) -> SceneSpec:
    side = rng.uniform(0.2, 0.3)
    frag, _, _ = _cloth_xml(rng, side)
    n = CLOTH_N
    xml = (mjcf.header("Newton", "discrete") + frag + mjcf.gripper("gripper")
           + mjcf.finish([mjcf.connect("grasp0", "gripper", "cloth_0")]))
    corners = (0, n - 1, (n - 1) * n, n * n - 1)
    return SceneSpec("cloth", xml, [{"id": 1, "name": "cloth", "material": CLOTH}],
                     [_cloth_tracker(1, n, 200, rng)],
                     [ToolSpec("gripper", 0, "gripper", mjcf.gripper_points(), grasp="grasp0")], settle_s=0.05,
                     meta={"grasp_vertices": corners, "side": side})


def build_cloth_gathering(rng: np.random.Generator) -> SceneSpec:
    side = rng.uniform(0.24, 0.3)
    frag, centre, yaw = _cloth_xml(rng, side, young=(5e5, 1e6))  # stiffer: it lifts the grains too
    n = CLOTH_N
    radius = rng.uniform(0.004, 0.005)
    # grains scattered over the cloth's middle (in the cloth's frame, then rotated by its yaw)
    local = _scatter(rng, 80, radius, [-0.3 * side] * 2, [0.3 * side] * 2, 0.0)
    c, s = np.cos(yaw), np.sin(yaw)
    grains = np.stack([centre[0] + c * local[:, 0] - s * local[:, 1], centre[1] + s * local[:, 0] + c * local[:, 1],
                       np.full(len(local), 0.0025 + radius + 0.0005)], 1)
    xml = (mjcf.header("Newton", "discrete") + frag + mjcf.grain_bodies("g", grains, radius, 0.001, rng.uniform(0.4, 0.8))
           + mjcf.gripper("gripper") + mjcf.finish([mjcf.connect("grasp0", "gripper", "cloth_0")]))
    edge = tuple(int(i * n + j) for i in range(n) for j in range(n) if i in (0, n - 1) or j in (0, n - 1))
    return SceneSpec("cloth_gathering", xml,
                     [{"id": 1, "name": "cloth", "material": CLOTH}, {"id": 2, "name": "grains", "material": GRANULAR}],
                     [_cloth_tracker(1, n, 200, rng), Tracker(2, GRANULAR, "bodies", bodies=tuple(
                         f"g{i}" for i in range(len(grains))))],
                     [ToolSpec("gripper", 0, "gripper", mjcf.gripper_points(), grasp="grasp0")], settle_s=0.15,
                     meta={"grasp_vertices": edge, "side": side})


def _cloth_policy(spec: SceneSpec, rng: np.random.Generator) -> GraspMovePolicy:
    return GraspMovePolicy("cloth", spec.meta["grasp_vertices"], reach=0.5 * spec.meta["side"])


def _gather_policy(spec: SceneSpec, rng: np.random.Generator) -> GraspMovePolicy:
    return GraspMovePolicy("cloth", spec.meta["grasp_vertices"], reach=0.06, z=(0.04, 0.16), lift_first=True)


# -- two-gripper rope tasks ---------------------------------------------------------------------------------------

def _held_rope(rng: np.random.Generator) -> tuple[str, int, float, np.ndarray, float, float]:
    n = int(round(rng.uniform(0.32, 0.42) / ROPE_SPACING)) + 1
    radius = rng.uniform(0.004, 0.006)
    yaw = rng.uniform(-0.4, 0.4) + np.pi / 2     # rope across the table, pushing away from or towards the robot
    centre = np.array([*_xy(rng, 0.02), radius + 0.0005])
    frag = mjcf.rope_flex("rope", centre, yaw, n, ROPE_SPACING, radius, rng.uniform(0.02, 0.05),
                          10 ** rng.uniform(4, 5), rng.uniform(0.4, 0.8))
    return frag, n, radius, centre, yaw, (n - 1) * ROPE_SPACING


def _two_grippers(n: int) -> tuple[str, list[str], list[ToolSpec]]:
    xml = mjcf.gripper("gripper0") + mjcf.gripper("gripper1")
    eqs = [mjcf.connect("grasp0", "gripper0", "rope_0"), mjcf.connect("grasp1", "gripper1", f"rope_{n - 1}")]
    tools = [ToolSpec("gripper0", 0, "gripper", mjcf.gripper_points(), grasp="grasp0"),
             ToolSpec("gripper1", 1, "gripper", mjcf.gripper_points(), grasp="grasp1")]
    return xml, eqs, tools


def build_rope_maneuver(rng: np.random.Generator) -> SceneSpec:
    frag, n, _, centre, yaw, length = _held_rope(rng)
    normal = _yaw_dir(yaw + np.pi / 2) * (1 if rng.random() < 0.5 else -1)
    half = np.array([rng.uniform(0.025, 0.04), rng.uniform(0.025, 0.04), rng.uniform(0.02, 0.03)])
    box_pos = centre + normal * rng.uniform(0.07, 0.11)
    box_pos[2] = half[2]
    grip_xml, eqs, tools = _two_grippers(n)
    xml = (mjcf.header("Newton", "discrete") + frag
           + mjcf.box_body("box", box_pos, rng.uniform(0, 2 * np.pi), half, rng.uniform(0.05, 0.2), rng.uniform(0.3, 0.6))
           + grip_xml + mjcf.finish(eqs))
    return SceneSpec("rope_maneuver", xml,
                     [{"id": 1, "name": "rope", "material": ROPE}, {"id": 2, "name": "box", "material": RIGID}],
                     [_rope_trackers(1, n, 150), Tracker(2, RIGID, "body", name="box",
                                                         local=mjcf.box_surface_points(half, 150, rng))],
                     tools, settle_s=0.1, meta={"rope_vertices": n, "length": length, "target_id": 2,
                                                "max_spread": ROPE_MAX_SPREAD * length})


#: rope_sweeping's train layout, drawn per scene: no grains in a band this wide (m, each side of the
#: centreline beyond the rope's and grain's radii), then grains in a strip this deep (m) beyond it,
SWEEP_TRAIN_GAP = (0.003, 0.03)
SWEEP_TRAIN_DEPTH = (0.052, 0.15)
#: along a span of this share of the rope's length, each side holding a share of the grains in this range;
SWEEP_TRAIN_SPAN = (0.6, 1.1)
SWEEP_TRAIN_SIDE_SHARE = (0.3, 0.7)
#: the strip is at least this large (m^2): 100 grains of 1 cm fit there without jamming the scatter
SWEEP_TRAIN_AREA = 0.0185


def _sweeping_scene(rng: np.random.Generator, frag: str, n: int, centre: np.ndarray, length: float,
                    radius: float, local: np.ndarray, along: np.ndarray, normal: np.ndarray) -> SceneSpec:
    """The rope_sweeping scene: the held rope ``frag`` and grains at ``local`` (G, 2: along the rope,
    along ``normal``) around its ``centre``."""
    grains = centre + local[:, :1] * along + local[:, 1:2] * normal
    grains[:, 2] = radius + 0.0005
    grip_xml, eqs, tools = _two_grippers(n)
    xml = (mjcf.header("Newton", "discrete") + frag + mjcf.grain_bodies("g", grains, radius, 0.002, rng.uniform(0.4, 0.8))
           + grip_xml + mjcf.finish(eqs))
    return SceneSpec("rope_sweeping", xml,
                     [{"id": 1, "name": "rope", "material": ROPE}, {"id": 2, "name": "grains", "material": GRANULAR}],
                     [_rope_trackers(1, n, 150), Tracker(2, GRANULAR, "bodies", bodies=tuple(
                         f"g{i}" for i in range(len(grains))))],
                     tools, settle_s=0.1, meta={"rope_vertices": n, "length": length, "target_id": 2,
                                                "max_spread": ROPE_MAX_SPREAD * length})


def build_rope_sweeping(rng: np.random.Generator) -> SceneSpec:
    """The train layout (the paper's training scenes): the rope among the grains, grains on both sides
    of it, so that a sweep in any direction across the rope moves some. How wide the empty band along
    the rope is, how deep and long the strips of grains beyond it are and how the two sides share them
    are drawn per scene (``SWEEP_TRAIN_*``): dense strips against the rope and sparse fields a few
    centimetres off it, so the rope meets grains both at once and after crossing bare table."""
    frag, n, rope_radius, centre, yaw, length = _held_rope(rng)
    normal = _yaw_dir(yaw + np.pi / 2)
    radius = rng.uniform(0.004, 0.005)
    gap = rope_radius + radius + rng.uniform(*SWEEP_TRAIN_GAP)
    half_span = 0.5 * rng.uniform(*SWEEP_TRAIN_SPAN) * length
    lo, hi = SWEEP_TRAIN_DEPTH
    depth = rng.uniform(max(lo, SWEEP_TRAIN_AREA / (2 * half_span)), hi)
    # both sides of the rope: scatter on one side of the band, then flip a share across it
    local = _scatter(rng, 100, radius, [-half_span, 0.0], [half_span, depth], 0.0)
    side = np.where(rng.random(len(local)) < rng.uniform(*SWEEP_TRAIN_SIDE_SHARE), -1.0, 1.0)
    local = np.stack([local[:, 0], side * (local[:, 1] + gap)], 1)
    # the flip can bring two grains of opposite sides together only across the band, which is wider than a grain
    return _sweeping_scene(rng, frag, n, centre, length, radius, local, _yaw_dir(yaw), normal)


def build_rope_sweeping_test(rng: np.random.Generator) -> SceneSpec:
    """The test layout (the paper's unseen scene, and every rope_sweeping world before layouts): the
    rope on one side, the grains in a patch on the other, 4-16 cm in front of it."""
    frag, n, _, centre, yaw, length = _held_rope(rng)
    normal = _yaw_dir(yaw + np.pi / 2) * (1 if rng.random() < 0.5 else -1)
    radius = rng.uniform(0.004, 0.005)
    local = _scatter(rng, 100, radius, [-0.35 * length, 0.04], [0.35 * length, 0.16], 0.0)
    return _sweeping_scene(rng, frag, n, centre, length, radius, local[:, :2], _yaw_dir(yaw), normal)


def _bimanual_policy(spec: SceneSpec, rng: np.random.Generator) -> BimanualRopePolicy:
    n = spec.meta["rope_vertices"]
    return BimanualRopePolicy("rope", (0, n - 1), spec.meta["length"], spec.meta["target_id"])


def _sweep_policy(spec: SceneSpec, rng: np.random.Generator, scoop: float = 0.0) -> SweepRopePolicy:
    n = spec.meta["rope_vertices"]
    return SweepRopePolicy("rope", (0, n - 1), spec.meta["length"], spec.meta["target_id"], scoop=scoop)


def _scoop_policy(spec: SceneSpec, rng: np.random.Generator) -> SweepRopePolicy:
    """rope_sweeping's ``scoop`` data: half the sweeps with the rope bent (``SweepRopePolicy.scoop``)."""
    return _sweep_policy(spec, rng, scoop=0.5)


#: the scenes, one per row of the task table and in its order (``services.common.tasks.TASKS``; a test keeps
#: the two equal)
TASKS: dict[str, Task] = {t.name: t for t in (
    Task("rope", build_rope, _push_policy),
    Task("granular", build_granular, _push_policy, prepare_granular),
    Task("cloth", build_cloth, _cloth_policy),
    Task("box_pushing", build_box_pushing, _push_policy),
    Task("cloth_gathering", build_cloth_gathering, _gather_policy),
    Task("rope_maneuver", build_rope_maneuver, _bimanual_policy),
    Task("rope_sweeping", build_rope_sweeping, _sweep_policy, build_test=build_rope_sweeping_test,
         variants={"scoop": _scoop_policy}),
)}


def register_task(spec: TaskSpec, build: Callable[[np.random.Generator], SceneSpec],
                  policy: Callable[[SceneSpec, np.random.Generator], object], **scene: Any) -> Task:
    """Add a task in one call, at run time: its row (``services.common.tasks.register``) and its scene
    (``Task(spec.name, build, policy, **scene)``; ``scene`` takes ``prepare``, ``build_test`` and
    ``variants``).
    It lives in this process only (``pf datagen --workers 1``); a task that ships is added to both
    tables instead (``docs/adding-a-task.md``)."""
    register(spec)
    TASKS[spec.name] = task = Task(spec.name, build, policy, **scene)
    return task


def get_task(name: str) -> Task:
    """The task called ``name``; ValueError listing the known tasks otherwise."""
    try:
        return TASKS[name]
    except KeyError:
        raise ValueError(f"unknown task {name!r}; known: {', '.join(TASKS)}") from None

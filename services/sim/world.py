"""A compiled MuJoCo scene driven one control period at a time, with particle read-out.

A task builder (``services.sim.tasks``) produces a `SceneSpec`: the MJCF text, the objects, how to
read each object's particles, and the tools (mocap bodies standing in for the robot's end
effectors). `World` compiles it, moves the tools by per-arm displacements and reads particles with
a fixed correspondence.

Legend: N object particles, M tool points, K arms, V flex vertices, A = 3 * K action width.
"""

from __future__ import annotations

import dataclasses
import logging

import mujoco
import numpy as np

log = logging.getLogger(__name__)

TIMESTEP = 0.004          # s; 4 ms matched 2 ms within 2% of object displacement
CONTROL_PERIOD = 0.1      # s; one frame, one world-model step
SUBSTEPS = round(CONTROL_PERIOD / TIMESTEP)
TABLE_HALF = np.array([0.40, 0.35])       # table top half-extent (m) around TABLE_CENTER
TABLE_CENTER = np.array([0.45, 0.0])      # table centre in the base frame (robot base at origin)
WORKSPACE_LO = np.array([0.15, -0.32, 0.0])   # tool workspace (m), base frame
WORKSPACE_HI = np.array([0.78, 0.32, 0.30])


@dataclasses.dataclass
class ToolSpec:
    """One end effector: a mocap body and the points that represent its shape.

    Attributes:
        body: mocap body name in the MJCF.
        arm: arm index (column block of the action).
        kind: "cylinder", "flat" or "gripper".
        points: (m, 3) points in the mocap body's frame.
        grasp: name of the `connect` equality that makes this tool hold a flex vertex, or "".
    """

    body: str
    arm: int
    kind: str
    points: np.ndarray
    grasp: str = ""


@dataclasses.dataclass
class Tracker:
    """How to read one object's particles from the simulation state.

    kind "body": ``local`` (P, 3) points fixed in body ``name``.
    kind "flex": P points interpolated from vertices of flex ``name``: ``index`` (P, k) vertex
    indices and ``weight`` (P, k) barycentric weights.
    kind "bodies": one particle per body centre, body names in ``bodies``.
    """

    object_id: int
    material: int
    kind: str
    name: str = ""
    local: np.ndarray | None = None
    index: np.ndarray | None = None
    weight: np.ndarray | None = None
    bodies: tuple[str, ...] = ()


@dataclasses.dataclass
class _DenseTracker:
    """How `World.surface_points` reads one object: box geoms with local face grids, flex weights, or bodies."""

    kind: str
    geoms: list = dataclasses.field(default_factory=list)
    index: np.ndarray | None = None
    weight: np.ndarray | None = None


SURFACE_SPACING = 0.003  # m between dense ground-truth points on a rigid box face
CLOTH_GRID = 64  # dense ground-truth points per side of a cloth
ROPE_POINTS = 400  # dense ground-truth points along a rope


def grid_bilinear(uv: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Points at grid coordinates ``uv`` (P, 2) in [0, n - 1] of an n x n vertex grid (vertex
    index = i * n + j) as (P, 4) vertex indices and (P, 4) bilinear weights of their cell."""
    ij = np.minimum(np.floor(uv).astype(int), n - 2)
    f = uv - ij
    i, j = ij[:, 0], ij[:, 1]
    index = np.stack([i * n + j, (i + 1) * n + j, i * n + j + 1, (i + 1) * n + j + 1], 1)
    weight = np.stack([(1 - f[:, 0]) * (1 - f[:, 1]), f[:, 0] * (1 - f[:, 1]), (1 - f[:, 0]) * f[:, 1],
                       f[:, 0] * f[:, 1]], 1)
    return index, weight


def chain_linear(n_vert: int, n_points: int) -> tuple[np.ndarray, np.ndarray]:
    """``n_points`` evenly spaced along a chain of ``n_vert`` vertices (a rope's centreline), as
    (P, 2) indices of neighbouring vertices and (P, 2) linear weights."""
    s = np.linspace(0, n_vert - 1, n_points)
    i0 = np.minimum(np.floor(s).astype(int), n_vert - 2)
    w1 = s - i0
    return np.stack([i0, i0 + 1], 1), np.stack([1 - w1, w1], 1)


def box_face_grid(half, spacing: float) -> np.ndarray:
    """(P, 3) points on a regular grid (about ``spacing`` apart) on all six faces of a box, box frame.

    Each face gets ``ceil(side / spacing)`` cells per side, one point per cell centre, so the
    points tile the surface evenly and reach within half a cell of every edge.
    """
    half = np.asarray(half, float)
    pts = []
    for axis in range(3):
        a, b = [k for k in range(3) if k != axis]
        na, nb = (max(1, int(np.ceil(2 * half[k] / spacing))) for k in (a, b))
        ga = (np.arange(na) + 0.5) / na * 2 - 1
        gb = (np.arange(nb) + 0.5) / nb * 2 - 1
        grid = np.stack(np.meshgrid(ga, gb, indexing="ij"), -1).reshape(-1, 2)
        for sign in (1.0, -1.0):
            face = np.empty((len(grid), 3))
            face[:, axis] = sign * half[axis]
            face[:, a] = grid[:, 0] * half[a]
            face[:, b] = grid[:, 1] * half[b]
            pts.append(face)
    return np.concatenate(pts)


@dataclasses.dataclass
class SceneSpec:
    """Everything a World needs; produced by a task builder from a seed.

    Attributes:
        task: task name.
        xml: MJCF text.
        objects: list of {"id", "name", "material"}.
        trackers: particle read-out per object.
        tools: end effectors, arm order.
        settle_s: seconds to simulate before recording (tools held still).
        meta: builder facts the policy uses (object centres, rope end vertices, sizes...).
    """

    task: str
    xml: str
    objects: list[dict]
    trackers: list[Tracker]
    tools: list[ToolSpec]
    settle_s: float = 0.2
    meta: dict = dataclasses.field(default_factory=dict)

    @property
    def n_arms(self) -> int:
        return 1 + max(t.arm for t in self.tools)


def quat_yaw(yaw: float) -> np.ndarray:
    """Quaternion (w, x, y, z) of a rotation by ``yaw`` about z."""
    return np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])


class World:
    """A compiled scene stepped one control period at a time.

    Args:
        spec: the scene.

    Attributes:
        model, data: the MuJoCo model and data.
        material: (N,) uint8 and ``object_id``: (N,) uint16 per particle.
        tool_arm: (M,) uint8 arm index per tool point.
        mocap_ids: (K,) mocap index of each arm's tool; ``grasp_ids``: its `connect` equality or -1.
    """

    def __init__(self, spec: SceneSpec):
        self.spec = spec
        self.model = mujoco.MjModel.from_xml_string(spec.xml)
        self.data = mujoco.MjData(self.model)
        m = self.model
        self.mocap_ids = np.array([m.body_mocapid[m.body(t.body).id] for t in spec.tools])
        self.grasp_ids = [m.equality(t.grasp).id if t.grasp else -1 for t in spec.tools]
        self._flex_adr = {mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_FLEX, i): int(m.flex_vertadr[i]) for i in range(m.nflex)}
        self._body_ids = {tr.object_id: np.array([m.body(b).id for b in tr.bodies]) for tr in spec.trackers
                          if tr.kind == "bodies"}
        self.material = np.concatenate([np.full(self._count(tr), tr.material, np.uint8) for tr in spec.trackers])
        self.object_id = np.concatenate([np.full(self._count(tr), tr.object_id, np.uint16) for tr in spec.trackers])
        self.tool_arm = np.concatenate([np.full(len(t.points), t.arm, np.uint8) for t in spec.tools])
        mujoco.mj_forward(self.model, self.data)
        self.time_steps = 0
        self._surface: list[_DenseTracker] | None = None

    @staticmethod
    def _count(tr: Tracker) -> int:
        if tr.kind == "body":
            return len(tr.local)
        if tr.kind == "flex":
            return len(tr.index)
        return len(tr.bodies)

    @property
    def n_arms(self) -> int:
        return self.spec.n_arms

    # -- tools -------------------------------------------------------------------------------------------------
    def tool_pos(self) -> np.ndarray:
        """(K, 3) tool positions."""
        return self.data.mocap_pos[self.mocap_ids].copy()

    def place_tool(self, arm: int, pos: np.ndarray, yaw: float | None = None) -> None:
        """Teleport arm ``arm``'s tool (used before recording starts)."""
        k = self.mocap_ids[arm]
        self.data.mocap_pos[k] = pos
        if yaw is not None:
            self.data.mocap_quat[k] = quat_yaw(yaw)
        mujoco.mj_forward(self.model, self.data)

    def grasp(self, arm: int, flex: str, vertex: int) -> None:
        """Make arm ``arm``'s gripper hold flex vertex ``vertex``: the gripper moves onto the vertex
        and a `connect` equality with zero offset ties them."""
        eq = self.grasp_ids[arm]
        if eq < 0:
            raise ValueError(f"arm {arm} has no grasp constraint")
        m, d = self.model, self.data
        vid = self._flex_adr[flex] + vertex
        d.mocap_pos[self.mocap_ids[arm]] = d.flexvert_xpos[vid]
        m.eq_obj2id[eq] = m.flex_vertbodyid[vid]
        m.eq_data[eq, :6] = 0.0
        d.eq_active[eq] = 1
        mujoco.mj_forward(m, d)

    def ee_pose(self) -> np.ndarray:
        """(K, 7) xyz + quaternion (w, x, y, z) per arm."""
        return np.concatenate([self.data.mocap_pos[self.mocap_ids], self.data.mocap_quat[self.mocap_ids]], axis=1)

    def tool_points(self) -> np.ndarray:
        """(M, 3) tool points in the base frame."""
        out = []
        for t, k in zip(self.spec.tools, self.mocap_ids):
            R = np.empty(9)
            mujoco.mju_quat2Mat(R, self.data.mocap_quat[k])
            out.append(t.points @ R.reshape(3, 3).T + self.data.mocap_pos[k])
        return np.concatenate(out).astype(np.float32)

    # -- stepping ----------------------------------------------------------------------------------------------
    def step(self, action: np.ndarray) -> None:
        """Advance one control period, moving each tool by its displacement linearly over the substeps.

        Args:
            action: (A,) displacement per arm, arm a in columns 3a:3a+3.
        """
        delta = np.asarray(action, float).reshape(self.n_arms, 3)
        start = self.data.mocap_pos[self.mocap_ids].copy()
        for s in range(SUBSTEPS):
            self.data.mocap_pos[self.mocap_ids] = start + delta * ((s + 1) / SUBSTEPS)
            mujoco.mj_step(self.model, self.data)
        self.time_steps += 1

    def settle(self, seconds: float) -> None:
        """Simulate ``seconds`` with the tools held still."""
        for _ in range(round(seconds / TIMESTEP)):
            mujoco.mj_step(self.model, self.data)

    # -- state -------------------------------------------------------------------------------------------------
    _STATE = mujoco.mjtState.mjSTATE_INTEGRATION

    def get_state(self) -> np.ndarray:
        """Full integration state (positions, velocities, mocap, equality activity, plastic state)."""
        out = np.empty(mujoco.mj_stateSize(self.model, self._STATE))
        mujoco.mj_getState(self.model, self.data, out, self._STATE)
        return out

    def set_state(self, state: np.ndarray) -> None:
        mujoco.mj_setState(self.model, self.data, np.asarray(state, float), self._STATE)
        mujoco.mj_forward(self.model, self.data)

    # -- read-out ----------------------------------------------------------------------------------------------
    def particles(self) -> np.ndarray:
        """(N, 3) object particles, fixed order (trackers in spec order)."""
        d = self.data
        out = []
        for tr in self.spec.trackers:
            if tr.kind == "body":
                bid = self.model.body(tr.name).id
                out.append(tr.local @ d.xmat[bid].reshape(3, 3).T + d.xpos[bid])
            elif tr.kind == "flex":
                verts = d.flexvert_xpos[self._flex_adr[tr.name]:]
                out.append(np.einsum("pk,pkc->pc", tr.weight, verts[tr.index]))
            else:
                out.append(d.xpos[self._body_ids[tr.object_id]])
        return np.concatenate(out).astype(np.float32)

    def surface_points(self) -> tuple[np.ndarray, np.ndarray]:
        """Dense ground truth for judging perception: many more points than the tracked particles.

        Per object, by tracker kind: a rigid body's box geoms, a regular grid of spacing
        ``SURFACE_SPACING`` on every face (world frame, from the geoms' poses); a cloth (a flex
        read with 4-vertex weights), a ``CLOTH_GRID`` x ``CLOTH_GRID`` bilinear grid over the whole
        sheet; a rope (2-vertex weights), ``ROPE_POINTS`` points along its centreline; grains, one
        point per grain centre (the particles already are the whole object).

        Returns:
            ``(points (D, 3) f4, object_id (D,) u2)``; the layout is fixed for a world.
        """
        if self._surface is None:
            self._surface = [self._dense_tracker(tr) for tr in self.spec.trackers]
        d = self.data
        out = []
        for tr, dense in zip(self.spec.trackers, self._surface):
            if dense.kind == "geoms":
                for gid, local in dense.geoms:
                    out.append(local @ d.geom_xmat[gid].reshape(3, 3).T + d.geom_xpos[gid])
            elif dense.kind == "flex":
                verts = d.flexvert_xpos[self._flex_adr[tr.name]:]
                out.append(np.einsum("pk,pkc->pc", dense.weight, verts[dense.index]))
            else:
                out.append(d.xpos[self._body_ids[tr.object_id]])
        ids = np.concatenate([np.full(len(o), tr.object_id, np.uint16) for o, tr in zip(out, self._surface_owner())])
        return np.concatenate(out).astype(np.float32), ids

    def _surface_owner(self) -> list[Tracker]:
        """The tracker each block of `surface_points` belongs to, in output order."""
        owners = []
        for tr, dense in zip(self.spec.trackers, self._surface):
            owners.extend([tr] * (len(dense.geoms) if dense.kind == "geoms" else 1))
        return owners

    def _dense_tracker(self, tr: Tracker) -> _DenseTracker:
        m = self.model
        if tr.kind == "body":
            bid = m.body(tr.name).id
            geoms = [(g, box_face_grid(m.geom_size[g], SURFACE_SPACING))
                     for g in range(m.body_geomadr[bid], m.body_geomadr[bid] + m.body_geomnum[bid])
                     if m.geom_type[g] == mujoco.mjtGeom.mjGEOM_BOX]
            if not geoms:
                raise ValueError(f"body {tr.name!r} has no box geom to sample a dense surface from")
            return _DenseTracker("geoms", geoms=geoms)
        if tr.kind == "flex":
            fid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_FLEX, tr.name)
            nvert = int(m.flex_vertnum[fid])
            if tr.index.shape[1] == 4:  # cloth: vertex index = i * n + j on an n x n grid
                n = int(round(np.sqrt(nvert)))
                g = np.linspace(0, n - 1, CLOTH_GRID)
                index, weight = grid_bilinear(np.stack(np.meshgrid(g, g, indexing="ij"), -1).reshape(-1, 2), n)
            else:  # rope: along the centreline through consecutive vertices
                index, weight = chain_linear(nvert, ROPE_POINTS)
            return _DenseTracker("flex", index=index, weight=weight)
        return _DenseTracker("bodies")

    def penetration(self) -> float:
        """Deepest contact penetration now (m, >= 0)."""
        n = self.data.ncon
        return float(max(0.0, -self.data.contact.dist[:n].min())) if n else 0.0

    def edge_strain(self) -> float:
        """Largest |length / rest length - 1| over all flex edges (0 without flexes)."""
        m = self.model
        if m.nflexedge == 0:
            return 0.0
        return float(np.abs(self.data.flexedge_length / m.flexedge_length0 - 1.0).max())

"""The live simulated world behind `pf sim`: one task's World, its arms and their pending motions.

`Simulator` is transport-free (the service wraps it in Zenoh): `reset`/`load` build a world from a
seed, `command(arm, RobotCommand)` queues end-effector motion, `step()` advances one control
period applying each arm's queued motion, `snapshot()` reads ground-truth particles. Every method
is called under the caller's lock; bad input raises `ValueError` with a message fit for a reply.

Legend: N object particles, M tool points, K arms.
"""

from __future__ import annotations

import dataclasses
import logging

import mujoco
import numpy as np

from services.common.messages import ObjectInfo, ParticleSnapshot
from services.common.reach import FENCE_HI, FENCE_LO
from services.sim.episode import make_world
from services.sim.tasks import TASKS
from services.sim.world import CONTROL_PERIOD, WORKSPACE_HI, WORKSPACE_LO

log = logging.getLogger(__name__)

ARM_NAMES = ("left", "right")   # arm index 0, 1 (the launcher's names)
#: the simulated arm's own safety boundary (base frame, m), as an xArm-6 controller in reduced mode
#: enforces one whatever it is sent: the robot bridge's default fence. Commands from the bus move
#: the tool only inside it and inside the world's workspace, at most ``max_step`` per period, so
#: a peer that bypasses the bridge still cannot take the arm past it.
ARM_LIMIT_LO = np.array(FENCE_LO)
ARM_LIMIT_HI = np.array(FENCE_HI)
COMMAND_LO = np.maximum(ARM_LIMIT_LO, WORKSPACE_LO)
COMMAND_HI = np.minimum(ARM_LIMIT_HI, WORKSPACE_HI)
NAMED_STATES = {
    "initial": "the start of the current seed's episode (tools placed, grasps made)",
    "demo": "box_pushing only: the box at the table centre, square to the robot, pusher 8 cm in front",
}


@dataclasses.dataclass
class ArmMotion:
    """What one arm does next: a displacement for the next period, or a target to approach."""

    delta: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(3))
    target: np.ndarray | None = None
    speed: float = 0.1          # m/s towards `target`


class Simulator:
    """One task's world with per-arm motion queues.

    Args:
        task: task name.
        seed: episode seed of the first world.
        max_step: the longest tool displacement per control period (m); longer ones are clipped.
        layout: the scene layout (``services.sim.tasks.LAYOUTS``); the world the robot works in is
            the ``test`` one (rope_sweeping: the rope on one side, the grains on the other), datasets
            are generated from ``train``.

    Two grippers holding a rope's ends are kept at most the scene's ``max_spread`` apart (a command
    that would pull them further moves their midpoint as asked and shortens their spread), as the
    rope would stop a real pair of arms or slip out of their fingers.
    """

    def __init__(self, task: str, seed: int = 0, max_step: float = 0.05, board: bool = False,
                 layout: str = "test"):
        if max_step <= 0:
            raise ValueError(f"max_step must be > 0, got {max_step}")
        self.max_step = max_step
        self.board = board
        self.layout = layout
        self.frame = 0
        self.load(task, seed)

    # -- worlds ------------------------------------------------------------------------------------------------
    def load(self, task: str, seed: int = 0, state: str | None = None) -> None:
        if task not in TASKS:
            raise ValueError(f"unknown task {task!r}; known: {', '.join(TASKS)}")
        if state is not None and state not in NAMED_STATES:
            raise ValueError(f"unknown state {state!r}; known: {', '.join(NAMED_STATES)}")
        if state == "demo" and task != "box_pushing":
            raise ValueError("state 'demo' exists for box_pushing only")
        world, _, _ = make_world(task, seed, board=self.board, layout=self.layout)
        if state == "demo":
            _demo_layout(world)
        self.world, self.task, self.seed, self.state_name = world, task, int(seed), state or "initial"
        self.motions = [ArmMotion() for _ in range(world.n_arms)]
        self.frame = 0
        self.spread_limited = 0
        log.info("loaded %s seed %d (%s): %d particles, %d arm(s)", task, seed, self.state_name,
                 len(world.material), world.n_arms)

    def reset(self, seed: int | None = None, state: str | None = None) -> None:
        self.load(self.task, self.seed if seed is None else seed, state)

    @property
    def arms(self) -> list[str]:
        return list(ARM_NAMES[: self.world.n_arms])

    def arm_index(self, arm: str) -> int:
        if arm not in self.arms:
            raise ValueError(f"task {self.task} has arms {self.arms}, not {arm!r}")
        return self.arms.index(arm)

    # -- robot -------------------------------------------------------------------------------------------------
    def command(self, arm: str, kind: str, value: np.ndarray, speed: float | None = None) -> None:
        """Apply a RobotCommand's kind/value to arm ``arm`` (queued for the next steps)."""
        i = self.arm_index(arm)
        value = np.asarray(value, float)
        motion = self.motions[i]
        if kind == "ee_delta":
            if value.size == 6 and np.any(value[3:]):
                self._rotate(i, value[3:])
            motion.delta = motion.delta + value[:3]
            motion.target = None
        elif kind == "ee_target":
            motion.target = np.clip(value[:3], COMMAND_LO, COMMAND_HI)
            motion.delta = np.zeros(3)
            motion.speed = float(speed) if speed else 0.1
        elif kind == "stop":
            self.motions[i] = ArmMotion()
        elif kind == "gripper":
            self._gripper(i, float(value[0]))
        else:
            raise ValueError(f"the simulated tool has no joints: {kind!r} is not supported (use ee_delta/ee_target)")

    def _rotate(self, i: int, rotvec: np.ndarray) -> None:
        k = self.world.mocap_ids[i]
        dq = np.empty(4)
        mujoco.mju_axisAngle2Quat(dq, rotvec / max(np.linalg.norm(rotvec), 1e-12), float(np.linalg.norm(rotvec)))
        q = np.empty(4)
        mujoco.mju_mulQuat(q, dq, self.world.data.mocap_quat[k])
        self.world.data.mocap_quat[k] = q / np.linalg.norm(q)

    def _gripper(self, i: int, closed: float) -> None:
        w = self.world
        eq = w.grasp_ids[i]
        if eq < 0:
            raise ValueError(f"arm {self.arms[i]} holds a pusher, not a gripper")
        if closed < 0.5:
            w.data.eq_active[eq] = 0
            return
        if w.data.eq_active[eq]:
            return
        pos = w.tool_pos()[i]
        dist = np.linalg.norm(w.data.flexvert_xpos - pos, axis=1)
        v = int(dist.argmin())
        if dist[v] > 0.02:
            raise ValueError(f"nothing to grasp within 2 cm of the {self.arms[i]} gripper")
        flex = int(np.searchsorted(w.model.flex_vertadr, v, side="right") - 1)
        name = mujoco.mj_id2name(w.model, mujoco.mjtObj.mjOBJ_FLEX, flex)
        w.grasp(i, name, v - int(w.model.flex_vertadr[flex]))

    def _next_action(self) -> np.ndarray:
        """(3 K,) displacement per arm for the coming period; consumes the queued deltas."""
        pos = self.world.tool_pos()
        out = np.zeros((self.world.n_arms, 3))
        for i, m in enumerate(self.motions):
            if m.target is not None:
                d = m.target - pos[i]
                n = np.linalg.norm(d)
                step = m.speed * CONTROL_PERIOD
                out[i] = d if n <= step else d * (step / n)
                if n <= step:
                    m.target = None
            else:
                out[i] = m.delta
                m.delta = np.zeros(3)
            n = np.linalg.norm(out[i])
            if n > self.max_step:
                out[i] *= self.max_step / n
            # inside the arm's boundary; a tool already outside it (placed there by a scene) may only move back in
            lo = np.minimum(COMMAND_LO, pos[i])
            hi = np.maximum(COMMAND_HI, pos[i])
            out[i] = np.clip(pos[i] + out[i], lo, hi) - pos[i]
        return self._within_spread(pos, out).reshape(-1)

    def _within_spread(self, pos: np.ndarray, out: np.ndarray) -> np.ndarray:
        """(K, 3) displacements ``out`` from tool positions ``pos`` with the two grippers holding a
        rope no further apart than the scene's ``max_spread`` (in xy; the midpoint moves as asked), or
        than they are now if that is further (a rope starts straight: its ends may only come closer).
        The straight path between two such positions stays within it too (the norm is convex)."""
        limit = self.world.spec.meta.get("max_spread")
        w = self.world
        if limit is None or len(out) != 2 or not all(g >= 0 and w.data.eq_active[g] for g in w.grasp_ids):
            return out
        end = pos + out
        sep = end[0, :2] - end[1, :2]
        dist = float(np.linalg.norm(sep))
        limit = max(limit, float(np.linalg.norm(pos[0, :2] - pos[1, :2])))
        if dist <= limit + 1e-9:
            return out
        mid = end[:, :2].mean(0)
        end[0, :2], end[1, :2] = mid + sep * (limit / dist / 2), mid - sep * (limit / dist / 2)
        self.spread_limited += 1
        if self.spread_limited in (1, 10, 100, 1000):
            log.info("grippers held %.0f cm apart at most (the rope is %.0f cm): %d command(s) shortened",
                     limit * 100, self.world.spec.meta["length"] * 100, self.spread_limited)
        return end - pos

    def step(self) -> np.ndarray:
        """Advance one control period; returns the (3 K,) action applied."""
        action = self._next_action()
        self.world.step(action)
        self.frame += 1
        return action

    def moving(self, i: int) -> bool:
        m = self.motions[i]
        return m.target is not None or bool(np.any(m.delta))

    def gripper(self, i: int) -> float:
        eq = self.world.grasp_ids[i]
        return float(self.world.data.eq_active[eq]) if eq >= 0 else 0.0

    @property
    def sim_time(self) -> float:
        return self.frame * CONTROL_PERIOD

    def snapshot(self, scene: str, seq: int | None = None, stamp: float = 0.0) -> ParticleSnapshot:
        """The current world as the ground-truth ParticleSnapshot (source ``sim-truth``) the sim
        service publishes and the in-process closed loop plans on; ``seq`` defaults to the frame."""
        w = self.world
        return ParticleSnapshot(seq=self.frame if seq is None else seq, scene=scene, points=w.particles(),
                                material=w.material, object_id=w.object_id,
                                objects=[ObjectInfo(**o) for o in w.spec.objects], ee_points=w.tool_points(),
                                ee_arm=w.tool_arm, source="sim-truth", stamp=stamp)


def _demo_layout(world) -> None:
    """Box at the table centre, yaw 0, resting; pusher 8 cm in front of it (towards +x)."""
    m, d = world.model, world.data
    j = m.body("box").jntadr[0]
    qa, va = m.jnt_qposadr[j], m.jnt_dofadr[j]
    half = m.geom_size[m.body("box").geomadr[0]]
    d.qpos[qa:qa + 7] = [0.46, 0.0, half[2], 1, 0, 0, 0]
    d.qvel[va:va + 6] = 0
    world.place_tool(0, np.array([0.46 + half[0] + 0.08, 0.0, 0.004]), yaw=0.0)
    world.settle(0.1)

"""Every message of the wire contract (SPEC section 4) as a typed dataclass.

Each class has `encode() -> bytes` and `Cls.decode(bytes)`; decoding validates required fields,
dtypes, shapes (named dimensions agree across fields), finiteness and a size limit, and raises
`WireError("bad_request", ...)` on any fault. Arrays are little-endian, C order. Decoded arrays
are read-only views of the payload.

Positions (points, poses, translations) are bounded by `MAX_COORD_M` on decode.

Dimension legend: N object particles, M end-effector points, B samples, H horizon, A action
width, K goal points, P goal objects, H x W image size.
"""

from __future__ import annotations

import math
from enum import StrEnum

import numpy as np

from services.common.codec import ERROR_CODES, WireError, bad_request  # noqa: F401 (re-exported)
from services.common.schema import Message, array, message, nested, registry, scalar

#: the material codes (uint8) of the wire contract, the one table every service reads; never reuse a code
MATERIALS = {0: "end_effector", 1: "rigid", 2: "granular", 3: "rope", 4: "cloth"}
MATERIAL_CODES = {name: code for code, name in MATERIALS.items()}
END_EFFECTOR, RIGID, GRANULAR, ROPE, CLOTH = (MATERIAL_CODES[n] for n in ("end_effector", "rigid", "granular",
                                                                          "rope", "cloth"))
SOURCES = {"perception", "sim-truth", "replay"}
# Positions beyond this (metres) are refused on decode. Generous on purpose (the round-trip tests
# draw coordinates up to 1e6); what it stops is float32 overflow in squared distances (|x| ~ 1e19+).
MAX_COORD_M = 1e6


@message(envelope=False)
class ObjectInfo(Message):
    """One object of a scene: its id (as in `object_id`), name and material code."""

    id: int = scalar(int)
    name: str = scalar(str)
    material: int = scalar(int)
    present: bool = scalar(bool, True)  # False: not seen in this frame; it has no points

    def _validate(self) -> None:
        if not 0 <= self.id < 65536:
            raise ValueError(f"object id must fit uint16, got {self.id}")
        if not 0 <= self.material < 256:
            raise ValueError(f"material code must fit uint8, got {self.material}")


@message(max_bytes=64 << 20)
class StereoFrame(Message):
    """A stereo pair, rectified unless `rectified` is False (then K, D, R, T allow rectifying)."""

    seq: int = scalar(int)
    cam: str = scalar(str, "")
    left: np.ndarray = array("|u1", ("H", "W", 3))  # (H, W, 3) RGB
    right: np.ndarray = array("|u1", ("H", "W", 3))
    K: np.ndarray = array("<f8", (3, 3))
    baseline: float = scalar(float)  # metres
    T_base_cam: np.ndarray = array("<f8", (4, 4), bound=MAX_COORD_M)
    rectified: bool = scalar(bool, True)
    D: np.ndarray | None = array("<f8", (None,), optional=True)
    K_right: np.ndarray | None = array("<f8", (3, 3), optional=True)
    D_right: np.ndarray | None = array("<f8", (None,), optional=True)
    R: np.ndarray | None = array("<f8", (3, 3), optional=True)  # right camera w.r.t. left
    T: np.ndarray | None = array("<f8", (3,), optional=True, bound=MAX_COORD_M)
    depth: np.ndarray | None = array("<f4", ("H", "W"), optional=True, finite=False)  # sim truth
    segmentation: np.ndarray | None = array("<i4", ("H", "W"), optional=True)  # sim truth, -1 bg

    def _validate(self) -> None:
        if not self.baseline > 0:
            raise ValueError(f"baseline must be positive metres, got {self.baseline}")
        if not self.rectified and (self.D is None or self.R is None or self.T is None):
            raise ValueError("an unrectified frame needs D, R and T")


@message()
class ParticleSnapshot(Message):
    """Per-object particles of one scene at one instant, in the `base` frame."""

    seq: int = scalar(int)
    scene: str = scalar(str)
    points: np.ndarray = array("<f4", ("N", 3), bound=MAX_COORD_M)
    material: np.ndarray = array("|u1", ("N",))
    object_id: np.ndarray = array("<u2", ("N",))
    objects: list[ObjectInfo] = nested(ObjectInfo, many=True)
    ee_points: np.ndarray = array("<f4", ("M", 3), bound=MAX_COORD_M)
    ee_arm: np.ndarray | None = array("|u1", ("M",), optional=True)  # arm index per tool point
    source: str = scalar(str, choices=SOURCES)

    def _validate(self) -> None:
        known = {o.id for o in self.objects}
        if len(known) != len(self.objects):
            raise ValueError("objects have duplicate ids")
        ids = np.unique(np.asarray(self.object_id))
        unknown = set(ids.tolist()) - known
        if unknown:
            raise ValueError(f"object_id values {sorted(unknown)} are not in objects")
        absent = {o.id for o in self.objects if not o.present}
        if absent & set(ids.tolist()):
            raise ValueError(f"objects {sorted(absent & set(ids.tolist()))} are absent but have points")

    @property
    def ee_arm_or_zero(self) -> np.ndarray:
        """`ee_arm`, or all zeros (one arm) when not given. (M,)"""
        if self.ee_arm is not None:
            return np.asarray(self.ee_arm)
        return np.zeros(len(self.ee_points), dtype=np.uint8)


class RolloutReturn(StrEnum):
    """What a rollout service sends back (``RolloutRequest.return_``)."""

    TRAJECTORY = "trajectory"  # (B, H, N, 3) the particles after each step
    FINAL = "final"  # (B, 1, N, 3) after the last step only
    COST = "cost"  # (B,) the task cost, computed by the service against the request's goal


RETURN_KINDS = {k.value for k in RolloutReturn}


@message()
class RolloutRequest(Message):
    """B action sequences to roll out from one state with a world model."""

    state: ParticleSnapshot = nested(ParticleSnapshot)
    actions: np.ndarray = array("<f4", ("B", "H", "A"))  # per-step end-effector displacement
    return_: str = scalar(str, "final", choices=RETURN_KINDS, wire="return")
    goal: np.ndarray | None = array("<f4", ("K", 3), optional=True, bound=MAX_COORD_M)
    cost_weights: dict | None = scalar(dict, optional=True)  # {"chamfer": w, "hausdorff": w}
    timeout: float | None = scalar(float, optional=True)  # s the caller waits; later the work is dropped

    def _validate(self) -> None:
        if self.timeout is not None and not (math.isfinite(self.timeout) and self.timeout > 0):
            raise ValueError(f"timeout must be a positive number of seconds, got {self.timeout}")
        if self.return_ == "cost" and self.goal is None:
            raise ValueError("return='cost' needs a goal")
        if self.goal is not None and len(self.goal) == 0:
            raise ValueError(f"goal: needs K >= 1 points, got shape {np.shape(self.goal)}")
        b, h, a = np.shape(self.actions)
        if b == 0 or h == 0:
            raise ValueError(f"actions must have B >= 1 and H >= 1, got shape {np.shape(self.actions)}")


@message(max_bytes=256 << 20)
class RolloutReply(Message):
    """Predicted object particles (final or per step) or costs, for each of B samples."""

    model: str = scalar(str)
    # (B, N, 3) or (B, H, N, 3)
    states: np.ndarray | None = array("<f4", None, optional=True, bound=MAX_COORD_M)
    costs: np.ndarray | None = array("<f4", ("B",), optional=True)
    compute_s: float = scalar(float)
    batch_requests: int = scalar(int, 1)  # how many requests shared the forward pass

    def _validate(self) -> None:
        if self.states is None and self.costs is None:
            raise ValueError("a reply carries states or costs")
        if self.states is not None and (np.ndim(self.states) not in (3, 4) or np.shape(self.states)[-1] != 3):
            raise ValueError(f"states must be (B, N, 3) or (B, H, N, 3), got {np.shape(self.states)}")


@message()
class ModelCard(Message):
    """What a served world model is and accepts."""

    name: str = scalar(str)
    kind: str = scalar(str)  # "particleformer" | "particleformer-cd" | "gbnd" | ...
    materials: list = scalar(list)  # material codes the model knows
    action_dim: int = scalar(int)
    n_arms: int = scalar(int, 1)
    max_batch: int = scalar(int)
    max_horizon: int = scalar(int)
    max_particles: int = scalar(int)
    device: str = scalar(str)
    checkpoint: str = scalar(str, "")
    config: dict = scalar(dict, factory=dict)
    metrics: dict = scalar(dict, factory=dict)


#: the longest goal name (characters): a name is for people, and every status report carries it
MAX_GOAL_NAME = 200


@message()
class Goal(Message):
    """A target cloud, target poses per object, or a target area on the table, with a tolerance.

    ``area`` is ``(x, y, radius, share)``: a disc in the table plane (metres) that at least ``share``
    of the goal materials' particles are to lie inside (in xy); ``points`` beside it is only what a
    viewer draws of it.
    """

    scene: str = scalar(str, "")
    name: str = scalar(str, "")
    points: np.ndarray | None = array("<f4", ("K", 3), optional=True, bound=MAX_COORD_M)
    object_ids: np.ndarray | None = array("<u2", ("P",), optional=True)
    object_pose: np.ndarray | None = array("<f8", ("P", 4, 4), optional=True, bound=MAX_COORD_M)
    area: np.ndarray | None = array("<f8", (4,), optional=True, bound=MAX_COORD_M)
    tolerance: float = scalar(float, 0.02)  # metres (position) or cost units (cloud)
    yaw_tolerance: float = scalar(float, np.deg2rad(10.0))  # radians

    def _validate(self) -> None:
        if len(self.name) > MAX_GOAL_NAME:
            raise ValueError(f"name: at most {MAX_GOAL_NAME} characters, got {len(self.name)}")
        if self.points is None and self.object_pose is None and self.area is None:
            raise ValueError("a goal needs points, object_pose or area")
        if self.area is not None and (np.shape(self.area) != (4,) or not (self.area[2] > 0 and 0 < self.area[3] <= 1)):
            raise ValueError(f"area: (x, y, radius > 0, 0 < share <= 1), got {np.asarray(self.area).tolist()}")
        if (self.object_pose is None) != (self.object_ids is None):
            raise ValueError("object_pose and object_ids come together")
        if self.points is not None and len(self.points) == 0:
            raise ValueError(f"points: needs K >= 1 points, got shape {np.shape(self.points)}")
        if self.object_pose is not None and len(self.object_pose) == 0:
            raise ValueError(f"object_pose: needs P >= 1 poses, got shape {np.shape(self.object_pose)}")
        if not self.tolerance > 0:
            raise ValueError(f"tolerance must be positive, got {self.tolerance}")


class PlannerState(StrEnum):
    """The planner's states (``services/planner/controller.py`` says when each is entered)."""

    IDLE = "idle"
    PLANNING = "planning"
    HOLDING = "holding"
    REACHED = "reached"
    FAILED = "failed"
    STOPPED = "stopped"


PLANNER_STATES = {s.value for s in PlannerState}


@message()
class Plan(Message):
    """The planner's best action sequence at one control step and what the model predicts."""

    seq: int = scalar(int)
    scene: str = scalar(str)
    model: str = scalar(str)
    state: str = scalar(str, choices=PLANNER_STATES)
    actions: np.ndarray = array("<f4", ("H", "A"))
    cost: float = scalar(float)
    iteration: int = scalar(int, 0)
    snapshot_seq: int = scalar(int, -1)
    predicted: np.ndarray | None = array("<f4", ("N", 3), optional=True, bound=MAX_COORD_M)


@message()
class RobotState(Message):
    """One arm's state; SI units (m, rad), quaternion (w, x, y, z)."""

    arm: str = scalar(str, "")
    joints: np.ndarray = array("<f4", (6,))
    ee_pose: np.ndarray = array("<f4", (7,), bound=MAX_COORD_M)  # xyz + quat(w, x, y, z)
    gripper: float = scalar(float, 0.0)  # 0 open .. 1 closed
    mode: str = scalar(str, "")
    error: int = scalar(int, 0)  # vendor code, 0 = none
    error_message: str = scalar(str, "")
    connected: bool = scalar(bool, True)


COMMAND_KINDS = {"ee_delta": (3, 6), "ee_target": (3, 7), "joints": (6,), "gripper": (1,), "stop": (0,)}


@message()
class RobotCommand(Message):
    """A motion command for one arm. `value` length depends on `kind` (see COMMAND_KINDS).

    The sender's `stamp` is required on the wire and, with `seq`, must rise from one accepted
    command to the next (the bridge refuses stale, unstamped and replayed commands, `unsafe`).
    """

    STAMP_REQUIRED = True
    kind: str = scalar(str, choices=set(COMMAND_KINDS))
    value: np.ndarray = array("<f8", (None,), bound=MAX_COORD_M)
    speed: float | None = scalar(float, optional=True)  # m/s (ee) or rad/s (joints)
    seq: int = scalar(int, 0)

    def _validate(self) -> None:
        n = np.shape(self.value)[0] if np.ndim(self.value) == 1 else -1
        if n not in COMMAND_KINDS[self.kind]:
            raise ValueError(f"{self.kind} needs a value of length {COMMAND_KINDS[self.kind]}, got {n}")
        if self.speed is not None and not self.speed > 0:
            raise ValueError(f"speed must be positive, got {self.speed}")


@message()
class CommandAck(Message):
    """The bridge's answer to a RobotCommand: what was really applied, or why not."""

    accepted: bool = scalar(bool)
    applied: RobotCommand | None = nested(RobotCommand, optional=True)
    reason: str = scalar(str, "")


SIM_COMMANDS = {"reset", "load", "pause", "resume", "step", "rate", "status"}


@message()
class SimControl(Message):
    """A request to the simulator's control queryable."""

    command: str = scalar(str, choices=SIM_COMMANDS)
    task: str | None = scalar(str, optional=True)
    seed: int | None = scalar(int, optional=True)
    state: str | None = scalar(str, optional=True)  # a named initial state
    steps: int = scalar(int, 1)
    real_time_factor: float | None = scalar(float, optional=True)

    def _validate(self) -> None:
        if self.command == "load" and not self.task:
            raise ValueError("load needs a task")
        if self.steps < 1:
            raise ValueError(f"steps must be >= 1, got {self.steps}")
        if self.command == "rate" and not (self.real_time_factor and self.real_time_factor > 0):
            raise ValueError("rate needs a positive real_time_factor")


@message()
class SimStatus(Message):
    """The simulator's state, the reply to every SimControl."""

    scene: str = scalar(str)
    task: str = scalar(str)
    frame: int = scalar(int)
    sim_time: float = scalar(float)
    paused: bool = scalar(bool)
    real_time_factor: float = scalar(float)
    seed: int = scalar(int, 0)
    arms: list = scalar(list, factory=list)
    info: dict = scalar(dict, factory=dict)


@message()
class Stats(Message):
    """A service's counters and timings (published on `keys.service_stats`)."""

    service: str = scalar(str)
    instance: str = scalar(str)
    counters: dict = scalar(dict, factory=dict)  # name -> int
    timings: dict = scalar(dict, factory=dict)  # name -> seconds (median of a recent window)
    info: dict = scalar(dict, factory=dict)


@message(envelope=False)
class ErrorReply(Message):
    """The payload of `reply_err`: `{"v": 1, "code": ..., "message": ...}`."""

    code: str = scalar(str, choices=ERROR_CODES)
    message: str = scalar(str)

    def encode(self) -> bytes:  # the envelope has "v" but no stamp
        import msgpack

        return msgpack.packb({"v": 1, "code": self.code, "message": self.message})

    @classmethod
    def decode(cls, payload) -> ErrorReply:
        from services.common import codec

        return cls.from_wire(codec.unpack(payload, cls.MAX_BYTES))


def message_types() -> dict[str, type[Message]]:
    """Every message class by its wire name."""
    return registry()


__all__ = [
    "MATERIALS",
    "MATERIAL_CODES",
    "MAX_COORD_M",
    "CommandAck",
    "ErrorReply",
    "Goal",
    "Message",
    "ModelCard",
    "ObjectInfo",
    "ParticleSnapshot",
    "Plan",
    "RobotCommand",
    "RobotState",
    "RolloutReply",
    "RolloutRequest",
    "SimControl",
    "SimStatus",
    "StereoFrame",
    "Stats",
    "WireError",
    "bad_request",
    "message_types",
]

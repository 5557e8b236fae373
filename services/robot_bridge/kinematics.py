"""xArm-6 kinematics: forward kinematics and damped-least-squares IK steps.

The chain comes from `xarm6.urdf` (authored in this package from UFACTORY's published kinematic
parameters) and is evaluated by pytorch-kinematics in float64. The robot bridge uses it for the
pose in RobotState and, above all, to check that an end-effector step is reachable without
leaving the joint limits before anything is sent to an arm.

Frames: `base` is the robot base, z up (SPEC section 2). The end effector is the flange
(link6) moved by `tcp_offset` along the flange's own axes.

Shapes: (6,) joint vector q in radians; (3,) positions in metres; (4,) quaternions (w, x, y, z);
(6, 6) geometric Jacobian, rows (vx, vy, vz, wx, wy, wz).
"""

from __future__ import annotations

import importlib.util
import logging
import math
import sys
from dataclasses import dataclass, field
from importlib import resources

import numpy as np
import torch

log = logging.getLogger(__name__)

#: parts of pytorch-kinematics' package that this module never calls: its MJCF loader (the package
#: imports it only if it can, so MuJoCo comes with it) and the plotting helpers of its IK module
PK_OPTIONAL = "pytorch_kinematics.mjcf"
PK_PLOTTING = ("matplotlib.pyplot", "matplotlib.cm")


def _import_pytorch_kinematics():
    """pytorch-kinematics without MuJoCo and pyplot: 40 MB and half a second of every bridge start.

    The package's ``__init__`` imports its MJCF loader inside ``try/except ImportError``, so a
    ``None`` in ``sys.modules`` for the loader's name skips it (the entry is removed after, so an
    explicit ``import pytorch_kinematics.mjcf`` still works). Its IK module does ``from matplotlib
    import pyplot, cm`` for plots; those two are registered as ``importlib.util.LazyLoader``
    modules, executed only if something uses them.
    """
    for name in PK_PLOTTING:
        if name not in sys.modules:
            spec = importlib.util.find_spec(name)  # imports the matplotlib package itself (small)
            spec.loader = importlib.util.LazyLoader(spec.loader)
            module = importlib.util.module_from_spec(spec)
            sys.modules[name] = module
            spec.loader.exec_module(module)
            parent, _, child = name.rpartition(".")
            setattr(sys.modules[parent], child, module)  # so `from matplotlib import pyplot` does not load it
    blocked = PK_OPTIONAL not in sys.modules
    if blocked:
        sys.modules[PK_OPTIONAL] = None
    try:
        import pytorch_kinematics
    finally:
        if blocked and sys.modules.get(PK_OPTIONAL, 0) is None:
            del sys.modules[PK_OPTIONAL]
    return pytorch_kinematics


pk = _import_pytorch_kinematics()

URDF_NAME = "xarm6.urdf"
END_LINK = "link6"
N_JOINTS = 6


@dataclass
class KinematicsConfig:
    """Kinematics and IK solver parameters.

    Attributes:
        tcp_offset: end-effector point in the flange frame, metres (a pusher's tip, say).
        damping: DLS damping lambda (metres / radians mixed; 0.05 keeps steps bounded near
            the wrist singularity of the zero pose). It is scaled down with the error, as in
            Levenberg-Marquardt, so the last iterations converge fast.
        max_iterations: Newton-DLS iterations per IK step.
        tolerance_m: position error under which the solution counts as reached.
        orientation_tolerance_rad: orientation error under which the solution counts as reached.
    """

    tcp_offset: tuple[float, float, float] = (0.0, 0.0, 0.0)
    damping: float = 0.05
    max_iterations: int = 30
    tolerance_m: float = 1e-5
    orientation_tolerance_rad: float = 1e-4

    def __post_init__(self) -> None:
        if len(self.tcp_offset) != 3 or not np.all(np.isfinite(self.tcp_offset)):
            raise ValueError(f"tcp_offset must be 3 finite numbers, got {self.tcp_offset!r}")
        if not self.damping > 0:
            raise ValueError(f"damping must be > 0, got {self.damping!r}")
        if self.max_iterations < 1:
            raise ValueError(f"max_iterations must be >= 1, got {self.max_iterations!r}")
        if not self.tolerance_m > 0:
            raise ValueError(f"tolerance_m must be > 0, got {self.tolerance_m!r}")
        if not self.orientation_tolerance_rad > 0:
            raise ValueError(
                f"orientation_tolerance_rad must be > 0, got {self.orientation_tolerance_rad!r}")


@dataclass
class IKResult:
    """Outcome of one IK step.

    Attributes:
        ok: True when the target was reached within tolerance and inside the joint limits.
        joints: (6,) joint target (the last iterate when not ok).
        position: (3,) end-effector position that `joints` reaches.
        error_m: remaining position error, metres.
        reason: "" when ok, else "joint_limit" or "no_ik_solution".
        detail: human-readable explanation of a failure.
    """

    ok: bool
    joints: np.ndarray
    position: np.ndarray
    error_m: float
    reason: str = ""
    detail: str = ""


@dataclass
class Pose:
    """An end-effector pose in `base`: position (3,) metres, rotation (3, 3)."""

    position: np.ndarray
    rotation: np.ndarray = field(repr=False)

    @property
    def quat(self) -> np.ndarray:
        """(4,) quaternion (w, x, y, z), w >= 0."""
        return matrix_to_quat(self.rotation)

    def as_xyz_quat(self) -> np.ndarray:
        """(7,) xyz + quat(w, x, y, z), the RobotState `ee_pose` layout."""
        return np.concatenate([self.position, self.quat])


def matrix_to_quat(rotation: np.ndarray) -> np.ndarray:
    """(3, 3) rotation -> (4,) unit quaternion (w, x, y, z) with w >= 0."""
    q = pk.matrix_to_quaternion(torch.as_tensor(rotation, dtype=torch.float64)).numpy()
    return q if q[0] >= 0 else -q


def quat_to_matrix(quat: np.ndarray) -> np.ndarray:
    """(4,) quaternion (w, x, y, z), normalised here -> (3, 3) rotation."""
    q = np.asarray(quat, dtype=np.float64)
    norm = np.linalg.norm(q)
    if not np.isfinite(norm) or norm < 1e-9:
        raise ValueError(f"quaternion must be finite and non-zero, got {quat!r}")
    return pk.quaternion_to_matrix(torch.as_tensor(q / norm)).numpy()


def rotation_error(current: np.ndarray, target: np.ndarray) -> np.ndarray:
    """(3,) axis-angle vector taking `current` (3, 3) to `target` (3, 3), in `base`."""
    r = target @ current.T
    cos = float(np.clip((np.trace(r) - 1.0) / 2.0, -1.0, 1.0))
    axis = np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]])  # 2 sin(a) u
    angle = math.acos(cos)
    if angle < 1e-6:
        return axis / 2.0
    if math.pi - angle < 1e-3:  # near a half turn sin(a) vanishes: take u from R + I
        m = (r + np.eye(3)) / 2.0
        u = m[:, int(np.argmax(np.diag(m)))]
        u = u / np.linalg.norm(u)
        return angle * (u if float(u @ axis) >= 0.0 else -u)
    return axis * (angle / (2.0 * math.sin(angle)))


class XArm6Kinematics:
    """Forward kinematics, Jacobian and DLS IK steps of the xArm-6.

    Args:
        config: solver parameters and TCP offset.
    """

    def __init__(self, config: KinematicsConfig | None = None) -> None:
        self.config = config or KinematicsConfig()
        urdf = resources.files(__package__).joinpath(URDF_NAME).read_text()
        self.chain = pk.build_serial_chain_from_urdf(urdf, END_LINK).to(dtype=torch.float64)
        self.joint_names = self.chain.get_joint_parameter_names()
        lower, upper = self.chain.get_joint_limits()
        self.lower = np.asarray(lower, dtype=np.float64)  # (6,)
        self.upper = np.asarray(upper, dtype=np.float64)  # (6,)
        self._tcp = torch.as_tensor(self.config.tcp_offset, dtype=torch.float64)  # (3,)

    # --- forward kinematics -----------------------------------------------------------------
    def fk_matrix(self, joints: np.ndarray) -> np.ndarray:
        """Batched TCP transforms.

        Args:
            joints: (B, 6) or (6,) joint angles, radians.

        Returns:
            (B, 4, 4) or (4, 4) TCP poses in `base`.
        """
        q = torch.as_tensor(np.asarray(joints, dtype=np.float64))
        single = q.ndim == 1
        m = self.chain.forward_kinematics(q.reshape(-1, N_JOINTS)).get_matrix()  # (B, 4, 4)
        m = m.clone()
        m[:, :3, 3] = m[:, :3, 3] + m[:, :3, :3] @ self._tcp
        out = m.numpy()
        return out[0] if single else out

    def fk(self, joints: np.ndarray) -> Pose:
        """TCP pose for one joint vector (6,)."""
        m = self.fk_matrix(np.asarray(joints, dtype=np.float64).reshape(N_JOINTS))
        return Pose(position=m[:3, 3].copy(), rotation=m[:3, :3].copy())

    def jacobian(self, joints: np.ndarray) -> tuple[np.ndarray, Pose]:
        """Geometric Jacobian at the TCP, in `base`.

        Args:
            joints: (6,) joint angles.

        Returns:
            (6, 6) Jacobian (rows vx, vy, vz, wx, wy, wz) and the TCP pose.
        """
        q = torch.as_tensor(np.asarray(joints, dtype=np.float64).reshape(1, N_JOINTS))
        jac, m = self.chain.jacobian(q, locations=self._tcp.reshape(1, 3), ret_eef_pose=True)
        m = m[0].numpy()
        return jac[0].numpy(), Pose(position=m[:3, 3].copy(), rotation=m[:3, :3].copy())

    # --- limits -----------------------------------------------------------------------------
    def within_limits(self, joints: np.ndarray, margin: float = 0.0) -> bool:
        """True when every joint lies inside [lower + margin, upper - margin]."""
        q = np.asarray(joints, dtype=np.float64)
        return bool(np.all(q >= self.lower + margin) and np.all(q <= self.upper - margin))

    def narrow_limits(self, lower: np.ndarray, upper: np.ndarray) -> None:
        """Tighten the joint limits to the intersection with (lower, upper) (6,), rad: an arm
        whose controller allows less than `xarm6.urdf` (the xArm-6 by serial)."""
        self.lower = np.maximum(self.lower, np.asarray(lower, dtype=np.float64))
        self.upper = np.minimum(self.upper, np.asarray(upper, dtype=np.float64))

    def limit_violations(self, joints: np.ndarray, margin: float = 0.0) -> list[str]:
        """Readable list of the joints outside [lower + margin, upper - margin]."""
        q = np.asarray(joints, dtype=np.float64)
        out = []
        for i, name in enumerate(self.joint_names):
            lo, hi = self.lower[i] + margin, self.upper[i] - margin
            if not lo <= q[i] <= hi:
                out.append(f"{name}={q[i]:.4f} rad outside [{lo:.4f}, {hi:.4f}]")
        return out

    # --- inverse kinematics -----------------------------------------------------------------
    def ik(self, seed: np.ndarray, position: np.ndarray, rotation: np.ndarray | None = None,
           margin: float = 0.0) -> IKResult:
        """Damped-least-squares IK from `seed` to a TCP target.

        Each iteration solves dq = J^T (J J^T + lambda^2 I)^-1 e with e the stacked position
        and orientation error; the orientation target defaults to the seed's orientation, so a
        translation-only step keeps the tool attitude.

        Args:
            seed: (6,) current joints (the solution stays on this seed's branch).
            position: (3,) TCP target in `base`, metres.
            rotation: (3, 3) TCP target orientation, or None to hold the seed's.
            margin: joint-limit margin, radians; a solution closer to a limit is refused.

        Returns:
            IKResult; `reason` is "joint_limit" when the solution (or the way to it) leaves
            the limits, "no_ik_solution" when the target is not reached.
        """
        cfg = self.config
        q = np.asarray(seed, dtype=np.float64).reshape(N_JOINTS).copy()
        target_p = np.asarray(position, dtype=np.float64).reshape(3)
        if rotation is None:
            rotation = self.fk(q).rotation
        err_p = np.inf
        err_r = np.inf
        pose = self.fk(q)
        for _ in range(cfg.max_iterations):
            jac, pose = self.jacobian(q)
            e_p = target_p - pose.position  # (3,)
            e_r = rotation_error(pose.rotation, rotation)  # (3,)
            err_p, err_r = float(np.linalg.norm(e_p)), float(np.linalg.norm(e_r))
            if err_p < cfg.tolerance_m and err_r < cfg.orientation_tolerance_rad:
                break
            e = np.concatenate([e_p, e_r])  # (6,)
            lam2 = cfg.damping ** 2 * min(1.0, float(np.linalg.norm(e)) / 0.05) + 1e-8
            dq = jac.T @ np.linalg.solve(jac @ jac.T + lam2 * np.eye(6), e)  # (6,)
            q = q + dq
        else:
            pose = self.fk(q)
            err_p = float(np.linalg.norm(target_p - pose.position))
            err_r = float(np.linalg.norm(rotation_error(pose.rotation, rotation)))
        violations = self.limit_violations(q, margin)
        if violations:
            return IKResult(False, q, pose.position, err_p, "joint_limit", "; ".join(violations))
        if err_p >= cfg.tolerance_m * 10 or err_r >= cfg.orientation_tolerance_rad * 10:
            return IKResult(False, q, pose.position, err_p, "no_ik_solution",
                            f"target not reached: position error {err_p:.2e} m, "
                            f"orientation error {err_r:.2e} rad")
        return IKResult(True, q, pose.position, err_p)

    def ik_step(self, joints: np.ndarray, delta: np.ndarray, margin: float = 0.0) -> IKResult:
        """Joint target for a translation-only TCP step from `joints`.

        Args:
            joints: (6,) current joints.
            delta: (3,) TCP displacement in `base`, metres.
            margin: joint-limit margin, radians.
        """
        start = self.fk(joints)
        return self.ik(joints, start.position + np.asarray(delta, dtype=np.float64), None, margin)


def rotvec_matrix(rotvec: np.ndarray) -> np.ndarray:
    """The rotation of a rotation vector (axis times angle, rad): Rodrigues' formula."""
    angle = float(np.linalg.norm(rotvec))
    if angle < 1e-12:
        return np.eye(3)
    k = np.asarray(rotvec, float) / angle
    K = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + math.sin(angle) * K + (1 - math.cos(angle)) * K @ K

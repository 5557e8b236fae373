"""Hand-eye calibration of the camera pose ``T_base_cam`` from views of a ChArUco board on the arm.

Eye-to-hand: the camera is fixed and the board rides on the tool. Each view pairs the tool's pose
in the robot base, ``T_base_tool`` (the arm's RobotState), with the board's pose in the camera,
``T_cam_board`` (ChArUco corners, then PnP). The board's mount on the tool, ``T_tool_board``, is
unknown. For every view, ``T_base_cam @ T_cam_board = T_base_tool @ T_tool_board``, and OpenCV's
``calibrateHandEye`` solves this for both unknowns. It needs rotations of the tool about at least
two axes between views. The residual says how well one camera pose and one mount explain every
view: the board's pose seen through the camera against the pose that arm and mount predict, in
mm and degrees.

The board is `services.common.charuco`'s (the simulator renders the same one on its tool).
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import cv2
import numpy as np
import yaml

from services.common.charuco import BOARD, MARKER_M, SQUARE_M, board

class HandEyeError(ValueError):
    """The views cannot give a calibration (too few, the board not seen, no rotation)."""


def rigid(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, np.asarray(t, float).reshape(3)
    return T


def quat_wxyz_to_matrix(q: np.ndarray) -> np.ndarray:
    w, x, y, z = np.asarray(q, float) / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def pose_matrix(pose7: np.ndarray) -> np.ndarray:
    """(4, 4) from xyz + quaternion (w, x, y, z), the RobotState ``ee_pose``."""
    pose7 = np.asarray(pose7, float)
    return rigid(quat_wxyz_to_matrix(pose7[3:7]), pose7[:3])


def rotation_deg(R: np.ndarray) -> float:
    """The angle of a rotation matrix, degrees."""
    return math.degrees(math.acos(float(np.clip((np.trace(R) - 1) / 2, -1.0, 1.0))))


def detect_board(image: np.ndarray, K: np.ndarray, dist: np.ndarray | None = None,
                 min_corners: int = 8) -> tuple[np.ndarray, int, float] | None:
    """``(T_cam_board, corners seen, reprojection error in px)`` from one image, or None when fewer
    than ``min_corners`` ChArUco corners are found.

    The board frame: origin at its first inner corner, x along the squares across, y down, z into
    the board (OpenCV's ChArUco convention).
    """
    grey = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
    b = board()
    corners, ids, _, _ = cv2.aruco.CharucoDetector(b).detectBoard(grey)
    if ids is None or len(ids) < min_corners:
        return None
    obj = b.getChessboardCorners()[ids.ravel()].astype(np.float64)
    img = corners.reshape(-1, 2).astype(np.float64)
    dist = np.zeros(5) if dist is None else np.asarray(dist, float)
    ok, rvec, tvec = cv2.solvePnP(obj, img, np.asarray(K, float), dist, flags=cv2.SOLVEPNP_IPPE)
    if not ok:
        return None
    rvec, tvec = cv2.solvePnPRefineLM(obj, img, np.asarray(K, float), dist, rvec, tvec)
    projected, _ = cv2.projectPoints(obj, rvec, tvec, np.asarray(K, float), dist)
    error = float(np.sqrt(np.mean(np.sum((projected.reshape(-1, 2) - img) ** 2, axis=1))))
    return rigid(cv2.Rodrigues(rvec)[0], tvec), len(ids), error


@dataclasses.dataclass
class HandEyeResult:
    """A calibration and how well it explains its views.

    Attributes:
        T_base_cam: (4, 4) the left camera in the robot base (OpenCV axes: x right, y down, z forward).
        T_tool_board: (4, 4) the board's mount on the tool, solved with it.
        residual_mm, residual_deg: per view, the board seen through the camera against the board
            predicted by the arm and the mount.
        views: the views used.
    """

    T_base_cam: np.ndarray
    T_tool_board: np.ndarray
    residual_mm: np.ndarray
    residual_deg: np.ndarray
    views: int

    def summary(self) -> str:
        return (f"{self.views} views; residual median {np.median(self.residual_mm):.2f} mm / "
                f"{np.median(self.residual_deg):.2f} deg, max {self.residual_mm.max():.2f} mm / "
                f"{self.residual_deg.max():.2f} deg")


def solve_eye_to_hand(T_base_tool: list[np.ndarray], T_cam_board: list[np.ndarray],
                      method: int = cv2.CALIB_HAND_EYE_PARK) -> HandEyeResult:
    """``T_base_cam`` (and the board's mount) from paired views, with the residual of each view.

    OpenCV solves eye-in-hand (camera on the gripper); eye-to-hand is the same problem with the
    base and the gripper swapped: the inverse tool poses in, the camera's pose in the base out.

    Raises:
        HandEyeError: fewer than 3 views, or the tool's rotations between views are too small.
    """
    if len(T_base_tool) != len(T_cam_board) or len(T_base_tool) < 3:
        raise HandEyeError(f"need at least 3 paired views, got {len(T_base_tool)} and {len(T_cam_board)}")
    spread = max(rotation_deg(a[:3, :3].T @ b[:3, :3]) for a in T_base_tool for b in T_base_tool)
    if spread < 5.0:
        raise HandEyeError(f"the tool turned at most {spread:.1f} deg between views: hand-eye calibration "
                           "needs rotations about two axes (10-30 deg)")
    inv = [np.linalg.inv(T) for T in T_base_tool]  # tool <- base
    R_cam2base, t_cam2base = cv2.calibrateHandEye([T[:3, :3] for T in inv], [T[:3, 3] for T in inv],
                                                  [T[:3, :3] for T in T_cam_board], [T[:3, 3] for T in T_cam_board],
                                                  method=method)
    T_base_cam = rigid(R_cam2base, t_cam2base)
    mounts = [np.linalg.inv(Tt) @ T_base_cam @ Tc for Tt, Tc in zip(T_base_tool, T_cam_board)]
    T_tool_board = _mean_rigid(mounts)
    mm, deg = [], []
    for Tt, Tc in zip(T_base_tool, T_cam_board):
        seen, predicted = T_base_cam @ Tc, Tt @ T_tool_board
        mm.append(1000 * float(np.linalg.norm(seen[:3, 3] - predicted[:3, 3])))
        deg.append(rotation_deg(seen[:3, :3].T @ predicted[:3, :3]))
    return HandEyeResult(T_base_cam, T_tool_board, np.array(mm), np.array(deg), len(T_base_tool))


def _mean_rigid(Ts: list[np.ndarray]) -> np.ndarray:
    """The rigid transform nearest the mean of several (rotation projected back with an SVD)."""
    R = np.mean([T[:3, :3] for T in Ts], axis=0)
    u, _, vt = np.linalg.svd(R)
    R = u @ np.diag([1.0, 1.0, np.sign(np.linalg.det(u @ vt))]) @ vt
    return rigid(R, np.mean([T[:3, 3] for T in Ts], axis=0))


def pose_error(T: np.ndarray, T_true: np.ndarray) -> tuple[float, float]:
    """(position error in mm, rotation error in degrees) of ``T`` against ``T_true``."""
    return 1000 * float(np.linalg.norm(T[:3, 3] - T_true[:3, 3])), rotation_deg(T[:3, :3].T @ T_true[:3, :3])


def write_extrinsics(path: str | Path, result: HandEyeResult, note: str = "") -> Path:
    """``extrinsics.yaml`` as `pf perception --extrinsics` reads it, with the residual beside it."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    data = {"T_base_cam": np.round(result.T_base_cam, 7).tolist(),
            "calibration": {"method": "ChArUco hand-eye (eye-to-hand), OpenCV calibrateHandEye (Park)",
                            "board": {"squares": list(BOARD), "square_m": SQUARE_M, "marker_m": MARKER_M,
                                      "dictionary": "DICT_4X4_50"},
                            "views": result.views,
                            "residual_mm": {"median": round(float(np.median(result.residual_mm)), 3),
                                            "max": round(float(result.residual_mm.max()), 3)},
                            "residual_deg": {"median": round(float(np.median(result.residual_deg)), 3),
                                             "max": round(float(result.residual_deg.max()), 3)},
                            "T_tool_board": np.round(result.T_tool_board, 7).tolist(), "note": note}}
    path.write_text(yaml.safe_dump(data, sort_keys=False, default_flow_style=None))
    return path

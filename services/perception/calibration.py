"""Stereo calibration: the project's YAML format and readers for the formats cameras ship with.

The project's own format (`save_calibration` / `load_calibration`)::

    format: pf-stereo-calibration/1
    size: [1280, 720]                 # width, height in pixels of the raw images
    left:  {K: [[fx,0,cx],[0,fy,cy],[0,0,1]], D: [k1, k2, p1, p2, k3]}
    right: {K: ..., D: ...}
    stereo: {R: 3x3, T: [tx, ty, tz], baseline: 0.12}   # metres
    T_base_cam: 4x4                   # left camera (OpenCV axes: x right, y down, z forward) -> base

`R`, `T` follow OpenCV's `stereoCalibrate`: a point X_l in the left camera frame is
X_r = R @ X_l + T in the right camera frame, so a right camera to the right of the left one
has T ~ [-baseline, 0, 0].

Readers: the ZED-2i factory file `SN<serial>.conf` (`read_zed_conf`), OpenCV FileStorage YAML
(`read_opencv_yaml`), and a pair of ROS `camera_info` YAML files (`read_ros_camera_info`).
`load_calibration(path)` picks the reader from the file's content.
"""

from __future__ import annotations

import configparser
import logging
from dataclasses import dataclass, field, replace
from pathlib import Path

import cv2
import numpy as np
import yaml

log = logging.getLogger(__name__)

FORMAT = "pf-stereo-calibration/1"


class CalibrationError(ValueError):
    """A calibration file is missing, unreadable or inconsistent."""


@dataclass(frozen=True)
class StereoCalibration:
    """Intrinsics of both cameras, their relative pose and the left camera's pose in `base`.

    Attributes:
        size: (width, height) of the raw images in pixels.
        K_left, K_right: (3, 3) camera matrices.
        D_left, D_right: (5,) or more OpenCV distortion coefficients (k1 k2 p1 p2 k3 ...).
        R: (3, 3) rotation left camera -> right camera.
        T: (3,) translation left camera -> right camera, metres.
        T_base_cam: (4, 4) left camera frame (OpenCV axes) -> base frame.
    """

    size: tuple[int, int]
    K_left: np.ndarray
    D_left: np.ndarray
    K_right: np.ndarray
    D_right: np.ndarray
    R: np.ndarray = field(default_factory=lambda: np.eye(3))
    T: np.ndarray = field(default_factory=lambda: np.array([-0.12, 0.0, 0.0]))
    T_base_cam: np.ndarray = field(default_factory=lambda: np.eye(4))

    def __post_init__(self) -> None:
        w, h = (int(v) for v in self.size)
        if w <= 0 or h <= 0:
            raise CalibrationError(f"size must be positive (width, height), got {self.size}")
        object.__setattr__(self, "size", (w, h))
        for name, shape in (("K_left", (3, 3)), ("K_right", (3, 3)), ("R", (3, 3)),
                            ("T", (3,)), ("T_base_cam", (4, 4))):
            value = np.asarray(getattr(self, name), dtype=np.float64)
            if value.shape != shape:
                value = value.reshape(-1)
                if value.size != int(np.prod(shape)):
                    raise CalibrationError(f"{name} must have shape {shape}, got {value.shape}")
                value = value.reshape(shape)
            if not np.all(np.isfinite(value)):
                raise CalibrationError(f"{name} has non-finite entries: {value.tolist()}")
            object.__setattr__(self, name, value)
        for name in ("D_left", "D_right"):
            value = np.asarray(getattr(self, name), dtype=np.float64).reshape(-1)
            if value.size not in (0, 4, 5, 8, 12, 14):
                raise CalibrationError(f"{name} must have 0, 4, 5, 8, 12 or 14 entries, got {value.size}")
            object.__setattr__(self, name, value)
        for name in ("K_left", "K_right"):
            K = getattr(self, name)
            if K[0, 0] <= 0 or K[1, 1] <= 0:
                raise CalibrationError(f"{name} focal lengths must be positive, got {K[0, 0]}, {K[1, 1]}")
        if not np.allclose(self.R @ self.R.T, np.eye(3), atol=1e-5):
            raise CalibrationError(f"R is not a rotation matrix: {self.R.tolist()}")
        if self.baseline <= 0:
            raise CalibrationError(f"T must be non-zero (baseline), got {self.T.tolist()}")
        if not np.allclose(self.T_base_cam[3], [0, 0, 0, 1]):
            raise CalibrationError(f"T_base_cam last row must be [0 0 0 1], got {self.T_base_cam[3].tolist()}")

    @property
    def baseline(self) -> float:
        """Distance between the optical centres, metres."""
        return float(np.linalg.norm(self.T))

    def with_extrinsics(self, T_base_cam: np.ndarray) -> StereoCalibration:
        """Same intrinsics with a new left-camera pose in `base`."""
        return replace(self, T_base_cam=np.asarray(T_base_cam, dtype=np.float64))

    @classmethod
    def rectified(cls, K: np.ndarray, baseline: float, size: tuple[int, int],
                  T_base_cam: np.ndarray | None = None) -> StereoCalibration:
        """An already rectified, distortion-free pair (the simulator's camera)."""
        return cls(size=size, K_left=K, D_left=np.zeros(5), K_right=K, D_right=np.zeros(5),
                   R=np.eye(3), T=np.array([-float(baseline), 0.0, 0.0]),
                   T_base_cam=np.eye(4) if T_base_cam is None else T_base_cam)

    def to_dict(self) -> dict:
        """The project's YAML structure (plain lists)."""
        return {
            "format": FORMAT,
            "size": list(self.size),
            "left": {"K": self.K_left.tolist(), "D": self.D_left.tolist()},
            "right": {"K": self.K_right.tolist(), "D": self.D_right.tolist()},
            "stereo": {"R": self.R.tolist(), "T": self.T.tolist(), "baseline": self.baseline},
            "T_base_cam": self.T_base_cam.tolist(),
        }

    @classmethod
    def from_dict(cls, data: dict) -> StereoCalibration:
        """Parse the project's YAML structure; `baseline` must agree with |T| when both are given."""
        try:
            if data.get("format", FORMAT) != FORMAT:
                raise CalibrationError(f"format must be {FORMAT!r}, got {data.get('format')!r}")
            stereo = data.get("stereo", {})
            T = stereo.get("T")
            baseline = stereo.get("baseline")
            if T is None:
                if baseline is None:
                    raise CalibrationError("stereo needs T or baseline")
                T = [-float(baseline), 0.0, 0.0]
            calib = cls(
                size=tuple(data["size"]),
                K_left=data["left"]["K"], D_left=data["left"].get("D", []),
                K_right=data["right"]["K"], D_right=data["right"].get("D", []),
                R=stereo.get("R", np.eye(3).tolist()), T=T,
                T_base_cam=data.get("T_base_cam", np.eye(4).tolist()),
            )
        except (KeyError, TypeError) as exc:
            raise CalibrationError(f"calibration is missing or has a malformed field: {exc!r}") from exc
        if baseline is not None and abs(calib.baseline - float(baseline)) > 1e-4:
            raise CalibrationError(f"stereo.baseline {baseline} disagrees with |T| = {calib.baseline:.6f}")
        return calib


def save_calibration(calib: StereoCalibration, path: str | Path) -> None:
    """Write the project's YAML format."""
    Path(path).write_text(yaml.safe_dump(calib.to_dict(), sort_keys=False))


def load_calibration(path: str | Path, T_base_cam: np.ndarray | None = None) -> StereoCalibration:
    """Read any supported format, chosen from the file's content.

    Args:
        path: the project's YAML, a ZED `SN*.conf`, an OpenCV FileStorage YAML, or the left ROS
            `camera_info` YAML (the right one is found beside it, see `read_ros_camera_info`).
        T_base_cam: (4, 4) overrides the camera pose (the ZED and ROS files carry none).
    """
    path = Path(path)
    if not path.is_file():
        raise CalibrationError(f"calibration file not found: {path}")
    text = path.read_text(errors="replace")
    head = text.lstrip()
    if head.startswith("%YAML") or "!!opencv-matrix" in text:
        calib = read_opencv_yaml(path)
    elif head.startswith("[") or "[STEREO]" in text:
        calib = read_zed_conf(path)
    else:
        data = yaml.safe_load(text)
        if not isinstance(data, dict):
            raise CalibrationError(f"{path}: not a calibration mapping")
        if "left" in data and "right" in data:
            calib = StereoCalibration.from_dict(data)
        elif any(k in data for k in ("camera_matrix", "K", "k")):
            calib = read_ros_camera_info(path)
        else:
            raise CalibrationError(f"{path}: unrecognised calibration format (keys {sorted(data)[:8]})")
    return calib if T_base_cam is None else calib.with_extrinsics(T_base_cam)


# ---------------------------------------------------------------- ZED factory file

ZED_RESOLUTIONS = {"2K": (2208, 1242), "FHD": (1920, 1080), "HD": (1280, 720), "VGA": (672, 376)}


def read_zed_conf(path: str | Path, resolution: str = "HD") -> StereoCalibration:
    """Read a ZED factory calibration `SN<serial>.conf` for one resolution.

    The INI file has `[LEFT_CAM_<RES>]` / `[RIGHT_CAM_<RES>]` with `fx fy cx cy k1 k2 p1 p2 k3`
    and `[STEREO]` with `Baseline` (mm) and per resolution `TY_ TZ_` (mm) and the rotation
    vector `RX_ CV_ RZ_` (radians, about x, y, z) of the right camera.
    """
    if resolution not in ZED_RESOLUTIONS:
        raise CalibrationError(f"resolution must be one of {sorted(ZED_RESOLUTIONS)}, got {resolution!r}")
    parser = configparser.ConfigParser()
    try:
        parser.read_string(Path(path).read_text())
    except (OSError, configparser.Error) as exc:
        raise CalibrationError(f"{path}: unreadable ZED calibration: {exc}") from exc

    def section(name: str) -> configparser.SectionProxy:
        if name not in parser:
            raise CalibrationError(f"{path}: missing section [{name}]")
        return parser[name]

    def number(sec: configparser.SectionProxy, key: str, default: float | None = None) -> float:
        if key not in sec:
            if default is None:
                raise CalibrationError(f"{path}: [{sec.name}] missing {key}")
            return default
        try:
            return float(sec[key])
        except ValueError as exc:
            raise CalibrationError(f"{path}: [{sec.name}] {key}={sec[key]!r} is not a number") from exc

    cams = []
    for side in ("LEFT", "RIGHT"):
        sec = section(f"{side}_CAM_{resolution}")
        K = np.array([[number(sec, "fx"), 0, number(sec, "cx")],
                      [0, number(sec, "fy"), number(sec, "cy")], [0, 0, 1]])
        D = np.array([number(sec, k, 0.0) for k in ("k1", "k2", "p1", "p2", "k3")])
        cams.append((K, D))
    st = section("STEREO")
    mm = 1e-3
    T = np.array([-number(st, "Baseline"), number(st, f"TY_{resolution}", 0.0),
                  number(st, f"TZ_{resolution}", 0.0)]) * mm
    rvec = np.array([number(st, f"RX_{resolution}", 0.0), number(st, f"CV_{resolution}", 0.0),
                     number(st, f"RZ_{resolution}", 0.0)])
    R, _ = cv2.Rodrigues(rvec)
    return StereoCalibration(size=ZED_RESOLUTIONS[resolution], K_left=cams[0][0], D_left=cams[0][1],
                             K_right=cams[1][0], D_right=cams[1][1], R=R, T=T)


# ---------------------------------------------------------------- OpenCV FileStorage

_CV_ALIASES = {
    "K_left": ("K1", "M1", "cameraMatrix1", "camera_matrix_left", "left_camera_matrix"),
    "D_left": ("D1", "distCoeffs1", "dist_coeffs_left", "left_distortion"),
    "K_right": ("K2", "M2", "cameraMatrix2", "camera_matrix_right", "right_camera_matrix"),
    "D_right": ("D2", "distCoeffs2", "dist_coeffs_right", "right_distortion"),
    "R": ("R",),
    "T": ("T",),
    "T_base_cam": ("T_base_cam",),
}


def read_opencv_yaml(path: str | Path) -> StereoCalibration:
    """Read an OpenCV FileStorage YAML as written by `stereoCalibrate` tools.

    Matrices are looked up under common names (`K1`/`M1`/`cameraMatrix1`, `D1`, `K2`, `D2`, `R`,
    `T`, optional `T_base_cam`); the size under `image_width`/`image_height`, `width`/`height`
    or `imageSize`/`size` ([w, h]). `T` is in the file's units; a norm above 1 is taken as mm.
    """
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    if not fs.isOpened():
        raise CalibrationError(f"{path}: OpenCV cannot open it as FileStorage")
    try:
        values: dict[str, np.ndarray] = {}
        for name, aliases in _CV_ALIASES.items():
            for alias in aliases:
                node = fs.getNode(alias)
                if not node.empty():
                    values[name] = node.mat() if node.isMap() else _node_array(node)
                    break
        size = _opencv_size(fs)
    finally:
        fs.release()
    missing = [n for n in ("K_left", "K_right", "T") if n not in values or values[n] is None]
    if missing:
        raise CalibrationError(f"{path}: missing {missing} (looked for {[_CV_ALIASES[m] for m in missing]})")
    if size is None:
        raise CalibrationError(f"{path}: missing image size (image_width/image_height or imageSize)")
    T = values["T"].reshape(-1).astype(np.float64)
    if np.linalg.norm(T) > 1.0:
        T = T * 1e-3  # millimetres: stereo rigs here have baselines well under a metre
    return StereoCalibration(size=size, K_left=values["K_left"], D_left=values.get("D_left", np.zeros(5)),
                             K_right=values["K_right"], D_right=values.get("D_right", np.zeros(5)),
                             R=values.get("R", np.eye(3)), T=T,
                             T_base_cam=values.get("T_base_cam", np.eye(4)))


def _node_array(node: cv2.FileNode) -> np.ndarray | None:
    if node.isSeq():
        return np.array([node.at(i).real() for i in range(node.size())])
    if node.isReal() or node.isInt():
        return np.array([node.real()])
    return None


def _opencv_size(fs: cv2.FileStorage) -> tuple[int, int] | None:
    for wk, hk in (("image_width", "image_height"), ("width", "height")):
        w, h = fs.getNode(wk), fs.getNode(hk)
        if not w.empty() and not h.empty():
            return int(w.real()), int(h.real())
    for key in ("imageSize", "image_size", "size"):
        node = fs.getNode(key)
        if not node.empty():
            arr = node.mat() if node.isMap() else _node_array(node)
            if arr is not None and arr.size == 2:
                return int(arr.reshape(-1)[0]), int(arr.reshape(-1)[1])
    return None


# ---------------------------------------------------------------- ROS camera_info

def _ros_matrix(data: dict, names: tuple[str, ...], shape: tuple[int, int] | None) -> np.ndarray | None:
    for name in names:
        if name in data:
            value = data[name]
            if isinstance(value, dict):
                value = value.get("data")
            arr = np.asarray(value, dtype=np.float64).reshape(-1)
            return arr.reshape(shape) if shape else arr
    return None


def _read_ros_one(path: Path) -> dict:
    try:
        data = yaml.safe_load(path.read_text())
    except (OSError, yaml.YAMLError) as exc:
        raise CalibrationError(f"{path}: unreadable camera_info YAML: {exc}") from exc
    if not isinstance(data, dict):
        raise CalibrationError(f"{path}: camera_info must be a mapping")
    K = _ros_matrix(data, ("camera_matrix", "K", "k"), (3, 3))
    if K is None:
        raise CalibrationError(f"{path}: camera_info has no camera_matrix / K")
    D = _ros_matrix(data, ("distortion_coefficients", "D", "d"), None)
    Rr = _ros_matrix(data, ("rectification_matrix", "R", "r"), (3, 3))
    P = _ros_matrix(data, ("projection_matrix", "P", "p"), (3, 4))
    w = data.get("image_width", data.get("width"))
    h = data.get("image_height", data.get("height"))
    if P is None or w is None or h is None:
        raise CalibrationError(f"{path}: camera_info needs projection_matrix and image size")
    model = data.get("distortion_model", "plumb_bob")
    if model not in ("plumb_bob", "rational_polynomial"):
        raise CalibrationError(f"{path}: distortion_model {model!r} is not supported")
    return {"K": K, "D": np.zeros(5) if D is None else D, "R": np.eye(3) if Rr is None else Rr,
            "P": P, "size": (int(w), int(h))}


def read_ros_camera_info(left: str | Path, right: str | Path | None = None) -> StereoCalibration:
    """Read a stereo pair from two ROS `camera_info` YAML files (ROS 1 or ROS 2 field names).

    Args:
        left: the left camera's file.
        right: the right camera's file; by default the left path with `left` replaced by `right`.

    The relative pose comes from the rectification rotations and the right projection matrix:
    with rectified frames offset by t = [P_r[0,3] / P_r[0,0], 0, 0], R = R_r^T R_l, T = R_r^T t.
    """
    left = Path(left)
    if right is None:
        if "left" not in left.name:
            raise CalibrationError(f"{left}: cannot guess the right camera_info file; pass it explicitly")
        right = left.with_name(left.name.replace("left", "right"))
    right = Path(right)
    if not right.is_file():
        raise CalibrationError(f"right camera_info not found: {right}")
    lc, rc = _read_ros_one(left), _read_ros_one(right)
    if lc["size"] != rc["size"]:
        raise CalibrationError(f"left size {lc['size']} != right size {rc['size']}")
    t = np.array([rc["P"][0, 3] / rc["P"][0, 0], rc["P"][1, 3] / rc["P"][1, 1], 0.0])
    R = rc["R"].T @ lc["R"]
    T = rc["R"].T @ t
    return StereoCalibration(size=lc["size"], K_left=lc["K"], D_left=lc["D"], K_right=rc["K"],
                             D_right=rc["D"], R=R, T=T)

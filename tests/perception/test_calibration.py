"""Calibration readers on hand-written files of each format, and the project's YAML round trip."""

from __future__ import annotations

import numpy as np
import pytest

from services.perception.calibration import (CalibrationError, StereoCalibration, load_calibration,
                                             read_ros_camera_info, read_zed_conf, save_calibration)

ZED_CONF = """\
[LEFT_CAM_2K]
fx=1067.03
fy=1066.91
cx=1122.43
cy=619.466
k1=-0.0568
k2=0.0290
p1=0.0002
p2=-0.0003
k3=-0.0117

[LEFT_CAM_HD]
fx=533.515
fy=533.455
cx=640.215
cy=361.733
k1=-0.0568
k2=0.0290
p1=0.0002
p2=-0.0003
k3=-0.0117

[RIGHT_CAM_HD]
fx=532.81
fy=532.77
cx=651.42
cy=356.21
k1=-0.0551
k2=0.0275
p1=0.0001
p2=0.0002
k3=-0.0110

[STEREO]
Baseline=119.93
TY_HD=-0.081
TZ_HD=0.196
CV_HD=0.0021
RX_HD=-0.0013
RZ_HD=0.0004

[MISC]
Sensor_ID=1
"""

OPENCV_YAML = """\
%YAML:1.0
---
image_width: 1280
image_height: 720
M1: !!opencv-matrix
   rows: 3
   cols: 3
   dt: d
   data: [ 700.0, 0., 640.0, 0., 701.0, 360.0, 0., 0., 1. ]
D1: !!opencv-matrix
   rows: 1
   cols: 5
   dt: d
   data: [ -0.1, 0.02, 0., 0., 0. ]
M2: !!opencv-matrix
   rows: 3
   cols: 3
   dt: d
   data: [ 702.0, 0., 645.0, 0., 703.0, 358.0, 0., 0., 1. ]
D2: !!opencv-matrix
   rows: 1
   cols: 5
   dt: d
   data: [ -0.09, 0.018, 0., 0., 0. ]
R: !!opencv-matrix
   rows: 3
   cols: 3
   dt: d
   data: [ 1., 0., 0., 0., 1., 0., 0., 0., 1. ]
T: !!opencv-matrix
   rows: 3
   cols: 1
   dt: d
   data: [ -119.5, 0.3, -0.2 ]
"""

ROS_LEFT = """\
image_width: 1280
image_height: 720
camera_name: zed_left
camera_matrix:
  rows: 3
  cols: 3
  data: [700.0, 0.0, 640.0, 0.0, 700.0, 360.0, 0.0, 0.0, 1.0]
distortion_model: plumb_bob
distortion_coefficients:
  rows: 1
  cols: 5
  data: [-0.05, 0.01, 0.0, 0.0, 0.0]
rectification_matrix:
  rows: 3
  cols: 3
  data: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
projection_matrix:
  rows: 3
  cols: 4
  data: [690.0, 0.0, 640.0, 0.0, 0.0, 690.0, 360.0, 0.0, 0.0, 0.0, 1.0, 0.0]
"""

# ROS 2 message field names (`ros2 topic echo --once .../camera_info > right.yaml`)
ROS_RIGHT = """\
height: 720
width: 1280
distortion_model: plumb_bob
d: [-0.04, 0.01, 0.0, 0.0, 0.0]
k: [701.0, 0.0, 642.0, 0.0, 701.0, 359.0, 0.0, 0.0, 1.0]
r: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
p: [690.0, 0.0, 640.0, -82.8, 0.0, 690.0, 360.0, 0.0, 0.0, 0.0, 1.0, 0.0]
"""


def test_zed_conf_hd(tmp_path):
    path = tmp_path / "SN12345.conf"
    path.write_text(ZED_CONF)
    calib = load_calibration(path)
    assert calib.size == (1280, 720)
    assert calib.K_left[0, 0] == pytest.approx(533.515)
    assert calib.K_right[0, 2] == pytest.approx(651.42)
    assert calib.D_left.tolist() == pytest.approx([-0.0568, 0.0290, 0.0002, -0.0003, -0.0117])
    assert calib.T.tolist() == pytest.approx([-0.11993, -0.000081, 0.000196])
    assert calib.baseline == pytest.approx(0.11993, abs=1e-6)
    # rotation vector (RX, CV, RZ) about x, y, z
    assert calib.R[0, 2] == pytest.approx(0.0021, abs=1e-5)
    assert np.allclose(calib.R @ calib.R.T, np.eye(3))


def test_zed_conf_missing_resolution(tmp_path):
    path = tmp_path / "SN1.conf"
    path.write_text(ZED_CONF)
    with pytest.raises(CalibrationError, match="RIGHT_CAM_2K"):
        read_zed_conf(path, "2K")
    with pytest.raises(CalibrationError, match="resolution"):
        read_zed_conf(path, "4K")


def test_opencv_yaml_mm_baseline(tmp_path):
    path = tmp_path / "stereo.yml"
    path.write_text(OPENCV_YAML)
    calib = load_calibration(path)
    assert calib.size == (1280, 720)
    assert calib.K_left[1, 1] == 701.0
    assert calib.K_right[0, 2] == 645.0
    assert calib.D_right[0] == pytest.approx(-0.09)
    assert calib.T.tolist() == pytest.approx([-0.1195, 0.0003, -0.0002])


def test_opencv_yaml_without_size_is_rejected(tmp_path):
    path = tmp_path / "stereo.yml"
    path.write_text(OPENCV_YAML.replace("image_width: 1280\nimage_height: 720\n", ""))
    with pytest.raises(CalibrationError, match="image size"):
        load_calibration(path)


def test_ros_camera_info_pair(tmp_path):
    (tmp_path / "left.yaml").write_text(ROS_LEFT)
    (tmp_path / "right.yaml").write_text(ROS_RIGHT)
    calib = read_ros_camera_info(tmp_path / "left.yaml")
    assert calib.size == (1280, 720)
    assert calib.K_right[0, 2] == 642.0
    assert calib.T.tolist() == pytest.approx([-0.12, 0.0, 0.0])  # -82.8 / 690
    assert np.allclose(calib.R, np.eye(3))
    assert load_calibration(tmp_path / "left.yaml").baseline == pytest.approx(0.12)


def test_ros_camera_info_size_mismatch(tmp_path):
    (tmp_path / "left.yaml").write_text(ROS_LEFT)
    (tmp_path / "right.yaml").write_text(ROS_RIGHT.replace("width: 1280", "width: 640"))
    with pytest.raises(CalibrationError, match="size"):
        read_ros_camera_info(tmp_path / "left.yaml")


def test_project_yaml_round_trip(tmp_path):
    (tmp_path / "SN1.conf").write_text(ZED_CONF)
    T = np.eye(4)
    T[:3, 3] = [0.5, -0.2, 0.8]
    calib = load_calibration(tmp_path / "SN1.conf", T_base_cam=T)
    save_calibration(calib, tmp_path / "calib.yaml")
    back = load_calibration(tmp_path / "calib.yaml")
    assert back.size == calib.size
    for name in ("K_left", "D_left", "K_right", "D_right", "R", "T", "T_base_cam"):
        assert np.allclose(getattr(back, name), getattr(calib, name)), name


def test_project_yaml_inconsistent_baseline(tmp_path):
    calib = StereoCalibration.rectified(np.diag([500.0, 500.0, 1.0]), 0.12, (640, 360))
    data = calib.to_dict()
    data["stereo"]["baseline"] = 0.2
    with pytest.raises(CalibrationError, match="baseline"):
        StereoCalibration.from_dict(data)


@pytest.mark.parametrize("field,value,match", [
    ("size", (0, 360), "size"),
    ("K_left", np.diag([-1.0, 1.0, 1.0]), "focal"),
    ("R", np.diag([1.0, 2.0, 1.0]), "rotation"),
    ("T", np.zeros(3), "baseline"),
    ("D_left", np.zeros(3), "D_left"),
])
def test_invalid_fields_are_named(field, value, match):
    kwargs = dict(size=(640, 360), K_left=np.diag([500.0, 500.0, 1.0]), D_left=np.zeros(5),
                  K_right=np.diag([500.0, 500.0, 1.0]), D_right=np.zeros(5))
    kwargs[field] = value
    with pytest.raises(CalibrationError, match=match):
        StereoCalibration(**kwargs)


def test_missing_and_unknown_files(tmp_path):
    with pytest.raises(CalibrationError, match="not found"):
        load_calibration(tmp_path / "nope.yaml")
    (tmp_path / "x.yaml").write_text("foo: 1\n")
    with pytest.raises(CalibrationError, match="unrecognised"):
        load_calibration(tmp_path / "x.yaml")

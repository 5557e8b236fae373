"""Sources: replay folders, a ZED-2i side-by-side stream (a real video through cv2.VideoCapture),
and StereoFrame conversion."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from services.common.messages import StereoFrame
from services.perception.calibration import CalibrationError, StereoCalibration
from services.perception.sources import (BadFrame, ReplaySource, ZedUvcSource, frame_from_stereo,
                                         write_replay)
from tests.perception.test_calibration import ZED_CONF


def _pair(h=72, w=128, seed=0):
    rng = np.random.default_rng(seed)
    return (rng.integers(0, 255, (h, w, 3), np.uint8), rng.integers(0, 255, (h, w, 3), np.uint8))


def test_replay_round_trip_and_bad_frames(tmp_path):
    calib = StereoCalibration.rectified(np.diag([100.0, 100.0, 1.0]), 0.12, (128, 72))
    pairs = [_pair(seed=i) for i in range(3)]
    folder = write_replay(tmp_path / "r", pairs, calib)
    (tmp_path / "r" / "extrinsics.yaml").write_text("T_base_cam: [[1,0,0,0.5],[0,1,0,0],[0,0,1,0.7],[0,0,0,1]]\n")
    (folder / "right" / "000001.png").unlink()
    src = ReplaySource(folder, rate=0)
    assert len(src) == 3
    frames = list(src.frames())
    assert np.array_equal(frames[0].left, pairs[0][0]) and np.array_equal(frames[2].right, pairs[2][1])
    assert isinstance(frames[1], BadFrame) and frames[1].kind == "undecodable"
    assert frames[0].calib.T_base_cam[:3, 3].tolist() == [0.5, 0.0, 0.7]


def test_replay_without_calibration_fails_fast(tmp_path):
    (tmp_path / "left").mkdir()
    with pytest.raises(CalibrationError, match="no calibration"):
        ReplaySource(tmp_path)


def _sbs_video(path, frames):
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"FFV1"), 10, (2560, 720))
    assert writer.isOpened()
    for left, right in frames:
        writer.write(cv2.cvtColor(np.concatenate([left, right], axis=1), cv2.COLOR_RGB2BGR))
    writer.release()


def test_zed_side_by_side_is_split_with_factory_calibration(tmp_path):
    conf = tmp_path / "SN1234.conf"
    conf.write_text(ZED_CONF)
    left = np.zeros((720, 1280, 3), np.uint8)
    left[:, :, 0] = 200  # red left eye
    right = np.zeros((720, 1280, 3), np.uint8)
    right[:, :, 2] = 200  # blue right eye
    _sbs_video(tmp_path / "zed.avi", [(left, right)] * 2)
    T = np.eye(4)
    T[2, 3] = 0.8
    src = ZedUvcSource(str(tmp_path / "zed.avi"), conf, T_base_cam=T)
    frames = list(src.frames())
    src.close()
    assert len(frames) == 2
    f = frames[0]
    assert f.left.shape == (720, 1280, 3) and f.right.shape == (720, 1280, 3)
    assert f.left[..., 0].mean() > 190 and f.left[..., 2].mean() < 10
    assert f.right[..., 2].mean() > 190 and f.right[..., 0].mean() < 10
    assert f.calib.K_left[0, 0] == pytest.approx(533.515) and f.calib.T_base_cam[2, 3] == 0.8


def test_zed_wrong_size_and_missing_calibration_are_bad_frames(tmp_path):
    small = tmp_path / "small.avi"
    writer = cv2.VideoWriter(str(small), cv2.VideoWriter_fourcc(*"FFV1"), 10, (1280, 720))
    writer.write(np.zeros((720, 1280, 3), np.uint8))
    writer.release()
    with pytest.raises(BadFrame, match="wrong_size"):
        ZedUvcSource(str(small), None).read()
    _sbs_video(tmp_path / "ok.avi", [_pair(720, 1280)])
    items = list(ZedUvcSource(str(tmp_path / "ok.avi"), None).frames())
    assert len(items) == 1 and isinstance(items[0], BadFrame) and items[0].kind == "no_calibration"
    with pytest.raises(ConnectionError):
        ZedUvcSource(str(tmp_path / "missing.avi"))


def test_unrectified_stereo_frame_carries_its_calibration():
    left, right = _pair(36, 64)
    msg = StereoFrame(seq=3, left=left, right=right, K=np.diag([50.0, 50.0, 1.0]), baseline=0.12,
                      T_base_cam=np.eye(4), rectified=False, D=np.array([-0.1, 0.01, 0, 0, 0.0]),
                      R=np.eye(3), T=np.array([-0.12, 0.0, 0.0]))
    frame = frame_from_stereo(StereoFrame.decode(msg.encode()))
    assert frame.calib.D_left[0] == pytest.approx(-0.1) and frame.calib.size == (64, 36)
    bad = StereoFrame(seq=4, left=left, right=right, K=np.diag([50.0, 50.0, 1.0]), baseline=0.12,
                      T_base_cam=np.eye(4), rectified=False, D=np.zeros(5), R=np.eye(3), T=np.zeros(3))
    with pytest.raises(BadFrame, match="no_calibration"):
        frame_from_stereo(bad)

"""xArm-6 kinematics against an independent modified-DH chain, and the DLS IK steps."""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.robot_bridge.kinematics import (
    KinematicsConfig,
    XArm6Kinematics,
    matrix_to_quat,
    quat_to_matrix,
)

# UFACTORY's published modified (Craig) D-H table of the xArm-6, in mm / rad:
# row i = (alpha_{i-1}, a_{i-1}, d_i, theta_offset_i). The elbow offset folds the J2-J3 link
# (53.5 mm, 284.5 mm) into one length a2 = 289.48866 mm at angle T2 = atan(284.5 / 53.5).
_T2 = math.atan2(284.5, 53.5)  # 1.3849179 rad
_DH = [
    (0.0, 0.0, 267.0, 0.0),
    (-math.pi / 2, 0.0, 0.0, -_T2),
    (0.0, 289.48866, 0.0, _T2),
    (-math.pi / 2, 77.5, 342.5, 0.0),
    (math.pi / 2, 0.0, 0.0, 0.0),
    (-math.pi / 2, 76.0, 97.0, 0.0),
]


def _dh_flange(q: np.ndarray) -> np.ndarray:
    """Flange transform (4, 4), metres, by the modified-DH product Rx(alpha) Tx(a) Rz(theta) Tz(d)."""
    t = np.eye(4)
    for (alpha, a, d, offset), qi in zip(_DH, q):
        ca, sa = math.cos(alpha), math.sin(alpha)
        th = qi + offset
        ct, st = math.cos(th), math.sin(th)
        step = np.array([
            [ct, -st, 0.0, a / 1000.0],
            [st * ca, ct * ca, -sa, -sa * d / 1000.0],
            [st * sa, ct * sa, ca, ca * d / 1000.0],
            [0.0, 0.0, 0.0, 1.0],
        ])
        t = t @ step
    return t


@pytest.fixture(scope="module")
def kin() -> XArm6Kinematics:
    return XArm6Kinematics()


def _random_joints(kin: XArm6Kinematics, rng: np.random.Generator, n: int) -> np.ndarray:
    return rng.uniform(kin.lower, kin.upper, size=(n, 6))


def test_zero_pose_flange(kin):
    pose = kin.fk(np.zeros(6))
    np.testing.assert_allclose(pose.position, [0.207, 0.0, 0.112], atol=1e-6)
    # tool axis points straight down at the zero pose
    np.testing.assert_allclose(pose.rotation[:, 2], [0.0, 0.0, -1.0], atol=1e-6)


def test_fk_matches_modified_dh(kin):
    rng = np.random.default_rng(7)
    q = _random_joints(kin, rng, 200)
    ours = kin.fk_matrix(q)  # (B, 4, 4)
    for i in range(len(q)):
        ref = _dh_flange(q[i])
        assert np.abs(ours[i, :3, 3] - ref[:3, 3]).max() < 1e-5, (q[i], ours[i], ref)
        assert np.abs(ours[i, :3, :3] - ref[:3, :3]).max() < 1e-5


def test_tcp_offset_moves_along_tool_axis():
    kin = XArm6Kinematics(KinematicsConfig(tcp_offset=(0.0, 0.0, 0.1)))
    np.testing.assert_allclose(kin.fk(np.zeros(6)).position, [0.207, 0.0, 0.012], atol=1e-6)


def test_jacobian_matches_finite_differences(kin):
    q = np.array([0.3, -0.4, -0.9, 0.2, 1.1, -0.5])
    jac, pose = kin.jacobian(q)
    eps = 1e-6
    for j in range(6):
        dq = np.zeros(6)
        dq[j] = eps
        dp = (kin.fk(q + dq).position - kin.fk(q - dq).position) / (2 * eps)
        np.testing.assert_allclose(jac[:3, j], dp, atol=1e-6)


def test_ik_step_reaches_target_and_keeps_orientation(kin):
    q = np.array([0.0, -0.3, -0.8, 0.0, 1.1, 0.0])
    start = kin.fk(q)
    res = kin.ik_step(q, np.array([0.01, -0.015, 0.005]))
    assert res.ok, res.detail
    end = kin.fk(res.joints)
    np.testing.assert_allclose(end.position - start.position, [0.01, -0.015, 0.005], atol=1e-4)
    np.testing.assert_allclose(end.rotation, start.rotation, atol=1e-3)


def test_ik_step_rejects_leaving_joint_limits(kin):
    # joint 3 sits 0.01 rad under its upper limit (0.19198). With the orientation held, the
    # joint velocity of a TCP step is J^-1 [dx; 0], so stepping along row 3 of J^-1 drives
    # joint 3 up and past the limit.
    q = np.array([0.0, 0.3, 0.182, 0.0, 0.9, 0.0])
    jac, _ = kin.jacobian(q)
    row = np.linalg.inv(jac)[2, :3]
    toward = 0.02 * row / np.linalg.norm(row)
    res = kin.ik_step(q, toward)
    assert not res.ok and res.reason == "joint_limit" and "joint3" in res.detail, res
    # the opposite step moves joint 3 away from its limit and is fine
    res = kin.ik_step(q, -toward)
    assert res.ok, res.detail
    assert res.joints[2] < q[2]
    # a margin wider than the distance to the limit refuses even a zero step
    res = kin.ik_step(q, np.zeros(3), margin=0.05)
    assert not res.ok and res.reason == "joint_limit" and "joint3" in res.detail


def test_ik_unreachable_target(kin):
    res = kin.ik(np.zeros(6), np.array([2.0, 0.0, 0.2]))
    assert not res.ok and res.reason in {"no_ik_solution", "joint_limit"}


def test_quaternion_roundtrip():
    rng = np.random.default_rng(1)
    for _ in range(20):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        q = q if q[0] >= 0 else -q
        np.testing.assert_allclose(matrix_to_quat(quat_to_matrix(q)), q, atol=1e-9)


def test_config_validation():
    with pytest.raises(ValueError, match="damping"):
        KinematicsConfig(damping=0.0)
    with pytest.raises(ValueError, match="tcp_offset"):
        KinematicsConfig(tcp_offset=(0.0, float("nan"), 0.0))

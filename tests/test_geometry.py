"""Rotation conversions of manyhands.geometry: one Euler convention, R = Rx(a) Ry(b) Rz(c)."""

import mujoco
import numpy as np
import pytest

from manyhands.geometry import euler_xyz_to_mat, euler_xyz_to_quat, mat_to_euler_xyz, mat_to_quat, quat_to_mat


def _axis(axis: int, angle: float) -> np.ndarray:
    rot = np.eye(3)
    i, j = (axis + 1) % 3, (axis + 2) % 3  # cyclic, so Ry has +sin at [0, 2]
    c, s = np.cos(angle), np.sin(angle)
    rot[i, i], rot[i, j], rot[j, i], rot[j, j] = c, -s, s, c
    return rot


def test_euler_matrix_is_the_x_then_y_then_z_hinge_chain():
    rng = np.random.default_rng(0)
    for a, b, c in rng.uniform(-3, 3, (20, 3)):
        expected = _axis(0, a) @ _axis(1, b) @ _axis(2, c)
        np.testing.assert_allclose(euler_xyz_to_mat([a, b, c]), expected, atol=1e-12)


def test_euler_round_trips_and_batches():
    rng = np.random.default_rng(1)
    angles = rng.uniform([-np.pi, -np.pi / 2, -np.pi], [np.pi, np.pi / 2, np.pi], (50, 3))
    rots = euler_xyz_to_mat(angles)
    assert rots.shape == (50, 3, 3)
    np.testing.assert_allclose(mat_to_euler_xyz(rots), angles, atol=1e-9)
    np.testing.assert_allclose(mat_to_euler_xyz(rots[7]), angles[7], atol=1e-9)


def test_euler_near_gimbal_lock_still_reproduces_the_rotation():
    rot = euler_xyz_to_mat([0.3, np.pi / 2 - 1e-9, -0.2])
    np.testing.assert_allclose(euler_xyz_to_mat(mat_to_euler_xyz(rot)), rot, atol=1e-7)


@pytest.mark.parametrize("angles", [[0.0, 0.0, 0.0], [0.4, -1.2, 2.9], [-3.0, 0.7, -0.1]])
def test_euler_quaternion_matches_mujoco(angles):
    quat = euler_xyz_to_quat(angles)
    assert quat[0] >= 0 and np.isclose(np.linalg.norm(quat), 1.0)
    np.testing.assert_allclose(quat_to_mat(quat), euler_xyz_to_mat(angles), atol=1e-12)
    expected = np.empty(4)
    mujoco.mju_euler2Quat(expected, np.asarray(angles, dtype=float), "xyz")  # lower case: intrinsic (moving) axes
    expected *= np.sign(expected[0]) or 1.0
    np.testing.assert_allclose(quat, expected, atol=1e-12)
    back = mat_to_quat(euler_xyz_to_mat(angles))
    np.testing.assert_allclose(back * np.sign(back @ quat), quat, atol=1e-9)  # up to q ~ -q

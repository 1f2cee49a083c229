"""Rotation conversions shared by every layer (MuJoCo's w-x-y-z quaternion order)."""

from __future__ import annotations

import mujoco
import numpy as np


def mat_to_quat(rot: np.ndarray) -> np.ndarray:
    """Rotation matrix (3, 3) -> unit quaternion (w-x-y-z)."""
    out = np.empty(4)
    mujoco.mju_mat2Quat(out, np.ascontiguousarray(rot, dtype=float).ravel())
    return out


def quat_to_mat(quat: np.ndarray) -> np.ndarray:
    """Quaternion (w-x-y-z, normalized here) -> rotation matrix (3, 3)."""
    quat = np.asarray(quat, dtype=float)
    out = np.empty(9)
    mujoco.mju_quat2Mat(out, quat / np.linalg.norm(quat))
    return out.reshape(3, 3)


# Euler angles: the flying root's hinges chain x, then y, then z (intrinsic), so a
# triple (a, b, c) is the rotation R = Rx(a) Ry(b) Rz(c). Every Euler conversion in
# the project uses this one convention; b is returned in [-pi/2, pi/2].


def euler_xyz_to_mat(angles: np.ndarray) -> np.ndarray:
    """Angles (..., 3) -> rotation matrices (..., 3, 3) ``Rx(a) Ry(b) Rz(c)`` (the root hinges' chain order)."""
    a, b, c = np.moveaxis(np.asarray(angles, dtype=float), -1, 0)
    ca, sa, cb, sb, cc, sc = np.cos(a), np.sin(a), np.cos(b), np.sin(b), np.cos(c), np.sin(c)
    # The product Rx(a) Ry(b) Rz(c) written out.
    rows = [
        [cb * cc, -cb * sc, sb],
        [ca * sc + sa * sb * cc, ca * cc - sa * sb * sc, -sa * cb],
        [sa * sc - ca * sb * cc, sa * cc + ca * sb * sc, ca * cb],
    ]
    return np.stack([np.stack(row, axis=-1) for row in rows], axis=-2)


def mat_to_euler_xyz(rot: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) -> angles (..., 3) with ``R = Rx(a) Ry(b) Rz(c)``, b in [-pi/2, pi/2]."""
    rot = np.asarray(rot, dtype=float)
    a = np.arctan2(-rot[..., 1, 2], rot[..., 2, 2])
    # atan2 rather than asin(R[0, 2]): accurate near b = +-pi/2 and never out of domain.
    b = np.arctan2(rot[..., 0, 2], np.hypot(rot[..., 0, 0], rot[..., 0, 1]))
    c = np.arctan2(-rot[..., 0, 1], rot[..., 0, 0])
    return np.stack([a, b, c], axis=-1)


def euler_xyz_to_quat(angles: np.ndarray) -> np.ndarray:
    """Angles (..., 3) -> unit quaternions (..., 4, w-x-y-z) of ``Rx(a) Ry(b) Rz(c)``, w >= 0."""
    half = 0.5 * np.asarray(angles, dtype=float)
    ca, cb, cc = np.cos(half[..., 0]), np.cos(half[..., 1]), np.cos(half[..., 2])
    sa, sb, sc = np.sin(half[..., 0]), np.sin(half[..., 1]), np.sin(half[..., 2])
    # q = qx(a) * qy(b) * qz(c), Hamilton product.
    quat = np.stack([
        ca * cb * cc - sa * sb * sc,
        sa * cb * cc + ca * sb * sc,
        ca * sb * cc - sa * cb * sc,
        ca * cb * sc + sa * sb * cc,
    ], axis=-1)
    return np.where(quat[..., :1] < 0, -quat, quat)  # q and -q are one rotation


# Quaternion algebra through MuJoCo's own routines (the same rounding as the simulator's).


def quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product ``a * b`` of two w-x-y-z quaternions (apply b, then a)."""
    out = np.empty(4)
    mujoco.mju_mulQuat(out, np.asarray(a, dtype=float), np.asarray(b, dtype=float))
    return out


def quat_conj(quat: np.ndarray) -> np.ndarray:
    """Conjugate of a w-x-y-z quaternion (the inverse rotation for a unit one)."""
    q = np.asarray(quat, dtype=float)
    return np.array([q[0], -q[1], -q[2], -q[3]])


def quat_rotate(quat: np.ndarray, vec: np.ndarray) -> np.ndarray:
    """Vector (3,) rotated by a unit w-x-y-z quaternion."""
    out = np.empty(3)
    mujoco.mju_rotVecQuat(out, np.asarray(vec, dtype=float), np.asarray(quat, dtype=float))
    return out


def axis_angle_quat(axis: np.ndarray, angle: float) -> np.ndarray:
    """Quaternion (w-x-y-z) of a rotation by ``angle`` (rad) about the unit vector ``axis``."""
    out = np.empty(4)
    mujoco.mju_axisAngle2Quat(out, np.asarray(axis, dtype=float), float(angle))
    return out

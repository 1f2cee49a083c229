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

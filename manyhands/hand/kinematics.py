"""Batched forward kinematics of the parametric hand (numpy, vectorized over frames)."""

from __future__ import annotations

import numpy as np

from manyhands.errors import UserError
from manyhands.hand.shape import RestSkeleton, rest_skeleton
from manyhands.hand.skeleton import FINGER_LANDMARKS, N_JOINTS, N_LANDMARKS


def _axis_rotations(angles: np.ndarray, axis: int) -> np.ndarray:
    """Rotation matrices (..., 3, 3) about one coordinate axis (0 x, 1 y, 2 z)."""
    c, s = np.cos(angles), np.sin(angles)
    out = np.zeros(angles.shape + (3, 3))
    i, j = [(1, 2), (2, 0), (0, 1)][axis]
    out[..., axis, axis] = 1.0
    out[..., i, i] = c
    out[..., j, j] = c
    out[..., i, j] = -s
    out[..., j, i] = s
    return out


def joint_rotations(pose: np.ndarray) -> np.ndarray:
    """Local rotation of every joint: pose (..., 15, 3) [abd, flex, twist] -> (..., 15, 3, 3).

    R = Rz(abd) @ Ry(flex) @ Rx(twist), the order MuJoCo chains three hinges in a body.
    """
    pose = np.asarray(pose, dtype=float)
    return (
        _axis_rotations(pose[..., 0], 2)
        @ _axis_rotations(pose[..., 1], 1)
        @ _axis_rotations(pose[..., 2], 0)
    )


def forward_kinematics(
    skeleton: RestSkeleton | np.ndarray,
    pose: np.ndarray,
    wrist_pos: np.ndarray | None = None,
    wrist_rot: np.ndarray | None = None,
    return_frames: bool = False,
):
    """Keypoints of the hand: (shape or skeleton, pose (T,15,3), wrist) -> (T, 21, 3).

    ``skeleton`` is a :class:`RestSkeleton` or a shape vector ``betas``. ``wrist_pos``
    (T, 3) and ``wrist_rot`` (T, 3, 3) place the wrist frame in the world (default:
    origin, identity). Leading batch dimensions of ``pose`` are kept. With
    ``return_frames`` also returns joint world rotations (T, 15, 3, 3).
    """
    if not isinstance(skeleton, RestSkeleton):
        skeleton = rest_skeleton(skeleton)
    pose = np.asarray(pose, dtype=float)
    if pose.shape[-2:] != (N_JOINTS, 3):
        raise UserError(f"pose must end in (15, 3), got {pose.shape}")
    batch = pose.shape[:-2]
    local = joint_rotations(pose)
    wrist_rot = np.broadcast_to(np.eye(3) if wrist_rot is None else wrist_rot, batch + (3, 3))
    wrist_pos = np.broadcast_to(np.zeros(3) if wrist_pos is None else wrist_pos, batch + (3,))

    keypoints = np.empty(batch + (N_LANDMARKS, 3))
    frames = np.empty(batch + (N_JOINTS, 3, 3))
    keypoints[..., 0, :] = wrist_pos
    lengths = skeleton.segment_lengths
    for f, chain in enumerate(FINGER_LANDMARKS):
        rot = wrist_rot @ skeleton.base_rotations[f]
        pos = wrist_pos + np.einsum("...ij,j->...i", wrist_rot, skeleton.base_offsets[f])
        keypoints[..., chain[0], :] = pos
        for k in range(3):
            rot = rot @ local[..., 3 * f + k, :, :]
            frames[..., 3 * f + k, :, :] = rot
            pos = pos + rot[..., :, 0] * lengths[f, k]
            keypoints[..., chain[k + 1], :] = pos
    if return_frames:
        return keypoints, frames
    return keypoints

"""The observation vector's parts and bounds (finite, so the space is a proper box), and its sources; see ``ManyHandsEnv``."""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import mujoco
import numpy as np

from manyhands.geometry import axis_angle_quat, quat_mul
from manyhands.robots.base import RobotHand

# Positions stay within this of the table centre (m), velocities below these (m/s, rad/s).
WORLD_BOUND = 3.0
MAX_LINEAR_SPEED = 20.0
MAX_ANGULAR_SPEED = 100.0

Part = tuple[str, np.ndarray, np.ndarray]  # name, lower bounds, upper bounds


def shared_parts(model: mujoco.MjModel, hand: RobotHand) -> list[Part]:
    """The parts every task observes, in order: robot joints, palm position and velocity, object pose."""
    m = model
    # Joint positions: their ranges (a little slack: limits are soft), else +-2 pi
    # (root hinges) or the workspace size (root slides).
    ids = [m.joint(n).id for n in hand.root_joints + hand.all_finger_joints]
    limited = m.jnt_limited[ids].astype(bool)
    free_bound = np.where(m.jnt_type[ids] == int(mujoco.mjtJoint.mjJNT_SLIDE), 2.0, 2 * math.pi)
    q_lo = np.where(limited, m.jnt_range[ids, 0] - 0.1, -free_bound)
    q_hi = np.where(limited, m.jnt_range[ids, 1] + 0.1, free_bound)
    room = np.full(3, WORLD_BOUND)
    speed = np.r_[np.full(3, MAX_LINEAR_SPEED), np.full(3, MAX_ANGULAR_SPEED)]
    return [
        ("robot_qpos", q_lo, q_hi),
        ("palm_pos", -room, room),
        ("palm_vel", -speed, speed),
        ("object_pos", -room, room),
        ("object_quat", -np.ones(4), np.ones(4)),
    ]


def layout(parts: list[Part]) -> tuple[dict[str, slice], np.ndarray, np.ndarray]:
    """Slices of the parts in the concatenated vector, and its lower and upper bounds (float32)."""
    slices, start = {}, 0
    for name, lo, _ in parts:
        slices[name] = slice(start, start + len(lo))
        start += len(lo)
    low = np.concatenate([p[1] for p in parts]).astype(np.float32)
    high = np.concatenate([p[2] for p in parts]).astype(np.float32)
    return slices, low, high


def noisy_pose(pos: np.ndarray, quat: np.ndarray, rng: np.random.Generator, pos_std: float,
               rot_std: float) -> np.ndarray:
    """An observed pose (7,: position, quaternion): Gaussian noise on the position, a random rotation (rad) on the quaternion."""
    pose = np.empty(7)
    pose[:3] = pos
    pose[3:] = quat
    if pos_std > 0:
        pose[:3] += rng.normal(0.0, pos_std, 3)
    if rot_std > 0:
        rotvec = rng.normal(0.0, rot_std, 3)
        angle = float(np.linalg.norm(rotvec))
        dq = axis_angle_quat(rotvec / angle if angle > 0 else np.array([1.0, 0, 0]), angle)
        pose[3:] = quat_mul(dq, pose[3:])
    return pose


def runs(ids: Sequence[int]) -> list[slice]:
    """``ids`` as slices of consecutive indices, in order (each a view of an array, where a list of ids gathers)."""
    out: list[slice] = []
    for i in (int(k) for k in ids):
        if out and out[-1].stop == i:
            out[-1] = slice(out[-1].start, i + 1)
        else:
            out.append(slice(i, i + 1))
    return out


def tile(slices: dict[str, slice], parts: list[tuple[str, list[np.ndarray]]]) -> tuple[list[np.ndarray], int]:
    """The arrays of ``parts`` (name, arrays) in order, checked to fill their slices of the layout exactly; their length.

    Concatenated, they are the observation's first parts (all of it when the parts cover the layout).
    """
    start, sources = 0, []
    for name, arrays in parts:
        size = sum(len(a) for a in arrays)
        if slices[name] != slice(start, start + size):
            raise RuntimeError(f"observation part {name!r}: its sources do not fill {slices[name]}")
        start += size
        sources += arrays
    return sources, start


class Sources:
    """The observation as one concatenation of arrays that always hold its parts, in order (views of data, buffers).

    Built once per env (MjData's arrays stay where they are); each call returns a new
    float32 observation. ``fill`` (the task's ``_fill_task_obs``) writes the parts that
    come after ``parts`` into a float64 buffer, for a task that names no views of them;
    ``quat`` is the object quaternion's source, whose sign the observation drops.
    """

    def __init__(self, slices: dict[str, slice], parts: list[tuple[str, list[np.ndarray]]], quat: np.ndarray,
                 size: int, fill: Callable[[np.ndarray], None] | None = None) -> None:
        sources, end = tile(slices, parts)
        if fill is None and end != size:
            raise RuntimeError(f"the observation's sources fill {end} of its {size} entries")
        self._sources, self._size, self._fill = tuple(sources), size, fill
        self._buffer = np.zeros(size)
        self._head = self._buffer[:end]
        self._quat, self._quat_part = quat, slices["object_quat"]

    def __call__(self) -> np.ndarray:
        """The observation now (float32)."""
        if self._fill is not None:
            np.concatenate(self._sources, out=self._head)
            self._fill(self._buffer)
            obs = self._buffer.astype(np.float32)
        else:  # straight into the float32 observation
            obs = np.empty(self._size, np.float32)
            np.concatenate(self._sources, out=obs, casting="same_kind")
        if not self._quat.item(0) >= 0:  # q and -q are one rotation: report the one with w >= 0
            part = obs[self._quat_part]
            np.negative(part, out=part)
        return obs

"""The observation vector's parts and bounds (finite, so the space is a proper box); see ``ManyHandsEnv``."""

from __future__ import annotations

import math

import mujoco
import numpy as np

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

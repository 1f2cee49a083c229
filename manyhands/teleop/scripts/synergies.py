"""Hand-pose synergies of the scripted operator (human hand model angles, radians).

Index order follows :data:`manyhands.hand.skeleton.JOINT_NAMES` (thumb CMC, MCP,
IP, then MCP/PIP/DIP of index..little), each joint ``(abd, flex, twist)``.
"""

from __future__ import annotations

import numpy as np

from manyhands.hand.limits import clip_pose
from manyhands.hand.skeleton import N_JOINTS

# Power-grasp closing targets of the four fingers: MCP / PIP / DIP flexion. The feasibility
# run had 1.5 / 1.6 / 0.84 (docs/feasibility.md); with the knuckles flexed fully and the distal joints less,
# the proximal phalanges wrap the object and the tips do not squeeze it out
# towards the wrist (the thumb alone cannot hold four curling fingertips).
FINGER_CLOSE = np.array([1.57, 1.0, 0.5])
# Fraction of the closing flexion held while approaching (a relaxed, slightly curved hand).
PRESHAPE_FRACTION = 0.15
# Thumb opposed before the approach (the decisive part, docs/feasibility.md#findings): the
# metacarpal swung ~1.5 rad out of the palm plane (positive CMC abduction is
# palmar). The rest frame's thumb is already pronated so its pad faces the
# fingers once swung; no extra CMC twist: a roll about the straight thumb's own
# axis moves no landmark, so the pose fit cannot see it (fits it as ~0) and a
# grasp that needed it would fail through the perception pipeline.
THUMB_OPPOSED = np.array([[1.5, 0.6, 0.0], [0.0, 0.1, 0.0], [0.0, 0.1, 0.0]])
# The thumb pressing in when the hand closes (CMC flexing towards the fingers, MCP and
# IP curling over the object).
THUMB_CLOSED = np.array([[1.6, 1.4, 0.0], [0.0, 1.13, 0.0], [0.0, 1.45, 0.0]])


def flat() -> np.ndarray:
    """The flat hand (15, 3): the calibration pose."""
    return np.zeros((N_JOINTS, 3))


def fingers_flexed(fraction: float, close: np.ndarray | None = None) -> np.ndarray:
    """Pose with the four fingers at ``fraction`` of the closing flexion, thumb flat."""
    pose = flat()
    pose[3:, 1] = np.tile(fraction * np.asarray(FINGER_CLOSE if close is None else close), 4)
    return pose


def power_preshape(thumb: np.ndarray | None = None) -> np.ndarray:
    """Approach pose of a power grasp: thumb opposed, fingers lightly curved."""
    pose = fingers_flexed(PRESHAPE_FRACTION)
    pose[0:3] = THUMB_OPPOSED if thumb is None else thumb
    return clip_pose(pose)


def power_grasp(thumb: np.ndarray | None = None, close: np.ndarray | None = None) -> np.ndarray:
    """Closed power grasp: fingers at the closing targets, thumb pressing in."""
    pose = fingers_flexed(1.0, close)
    pose[0:3] = THUMB_CLOSED if thumb is None else thumb
    return clip_pose(pose)

"""Defaults of a hand's retargeting config derived from the hand itself: scale and palm offset.

Both compare the robot's flat hand (qpos0 moved into the joint ranges) with the
operator's (the average one unless given), keypoint by keypoint about the palms.
"""

from __future__ import annotations

import mujoco
import numpy as np

from manyhands.hand.kinematics import forward_kinematics
from manyhands.hand.limits import flat_pose
from manyhands.hand.palm import palm_point
from manyhands.hand.shape import HandShape
from manyhands.hand.skeleton import FINGERS, LANDMARK_NAMES
from manyhands.robots.base import RobotHand


def landmark_finger(landmark: str) -> str | None:
    """The finger a landmark belongs to (None for the wrist and the palm)."""
    finger = landmark.split("_")[0]
    return finger if finger in FINGERS else None


def human_flat_keypoints(operator: HandShape | None = None) -> dict[str, np.ndarray]:
    """An operator's (default: the average one's) flat hand: every landmark and the palm centre (3,) in the wrist frame."""
    shape = operator if operator is not None else HandShape()
    landmarks = forward_kinematics(shape.rest_skeleton(), flat_pose()[None])[0]
    out = {name: landmarks[i] for i, name in enumerate(LANDMARK_NAMES)}
    out["palm"] = palm_point(landmarks[None])[0]
    return out


def robot_flat_keypoints(hand: RobotHand, keypoints: tuple[tuple[str, str], ...]) -> dict[str, np.ndarray]:
    """The robot's keypoints (3,) in its root frame at its rest pose (qpos0 moved into the joint ranges), by landmark."""
    model = hand.compile()
    data = mujoco.MjData(model)
    limited = model.jnt_limited.astype(bool) & (model.jnt_type >= int(mujoco.mjtJoint.mjJNT_SLIDE))
    qpos = model.qpos0.copy()
    adr = model.jnt_qposadr[limited]
    qpos[adr] = np.clip(qpos[adr], model.jnt_range[limited, 0], model.jnt_range[limited, 1])
    data.qpos[:] = qpos
    mujoco.mj_kinematics(model, data)
    root = model.body(hand.root_body).id
    pos, rot = data.xpos[root], data.xmat[root].reshape(3, 3)
    return {lm: (data.site(s).xpos - pos) @ rot for s, lm in keypoints}


def default_scale(
    hand: RobotHand, keypoints: tuple[tuple[str, str], ...], operator: HandShape | None = None
) -> float:
    """Robot over human (``operator``, default the average) palm-to-middle-tip length at the flat pose, rounded to 0.01."""
    if "middle_tip" not in {lm for _, lm in keypoints}:
        return 1.0
    robot = robot_flat_keypoints(hand, keypoints)
    human = human_flat_keypoints(operator)
    ratio = np.linalg.norm(robot["middle_tip"] - robot["palm"]) / np.linalg.norm(
        human["middle_tip"] - human["palm"]
    )
    return round(float(ratio), 2)


def default_palm_offset(
    hand: RobotHand,
    keypoints: tuple[tuple[str, str], ...],
    scale: float,
    weights: list[float],
    operator: HandShape | None = None,
) -> tuple[float, float, float]:
    """Weighted mean mismatch of the flat hands' finger keypoints about their palms, rounded to 0.1 mm.

    Hands define their palm site differently (the Allegro's and SVH's sit in the
    finger plane or on the back, the human's on the palmar surface), so matching
    palm site to palm centre would leave every finger keypoint 1-2 cm off even at
    the flat pose; this offset (root frame) removes that constant part.
    """
    robot = robot_flat_keypoints(hand, keypoints)
    human = human_flat_keypoints(operator)
    diffs, ws = [], []
    for (_, lm), w in zip(keypoints, weights):
        # The thumb is left out: thumb bases differ most between hands, and the offset
        # is meant to fix where the finger plane sits, not to compromise with the thumb.
        if lm != "palm" and landmark_finger(lm) != "thumb" and w > 0:
            diffs.append(robot[lm] - robot["palm"] - scale * (human[lm] - human["palm"]))
            ws.append(w)
    if not ws:
        return (0.0, 0.0, 0.0)
    offset = np.average(np.array(diffs), axis=0, weights=np.array(ws))
    return tuple(round(float(v), 4) for v in offset)

"""The customized robot hand: a MuJoCo hand built from one operator's hand shape.

The paper's key idea (Sec. "Customized Robot Hand"): the robot has the operator's
own kinematic tree, so the fitted human pose drives it joint for joint with no
retargeting. Built with ``MjSpec`` from :class:`~manyhands.hand.shape.RestSkeleton`:

* 6-DoF flying root (3 slides + 3 hinges) whose body frame is the human wrist frame;
* 15 joints x 3 hinges (abd about z, flex about y, twist about x, in that order,
  exactly the rotation order of :func:`manyhands.hand.kinematics.joint_rotations`),
  so nq = 51;
* palm: one box per non-thumb metacarpal (half-thickness 11 mm), fingers: capsules
  of radius 10 mm between consecutive joints (from the paper's code, docs/hands.md#customized-customized);
* sites named after the 21 MediaPipe landmarks, plus ``palm``;
* no self-collision (hand geoms collide with the world only, via contype/conaffinity);
* one position (PD) actuator per DoF (kp 1 N m/rad, damping ratio 1, docs/feasibility.md).
"""

from __future__ import annotations

import mujoco
import numpy as np

from manyhands.geometry import mat_to_quat
from manyhands.hand.limits import POSE_LOWER, POSE_UPPER
from manyhands.hand.palm import PALM_HALF_THICKNESS, palm_centre
from manyhands.hand.shape import HandShape, RestSkeleton
from manyhands.hand.skeleton import (
    BASE_LANDMARKS,
    DOF_AXES,
    DOF_NAMES,
    FINGER_LANDMARKS,
    FINGERS,
    JOINT_NAMES,
    LANDMARK_NAMES,
    dof_name,
)
from manyhands.robots.base import Keypoint, RobotHand, add_flying_root

FINGER_RADIUS = 0.010
DENSITY = 1000.0  # kg/m^3, about that of soft tissue
FINGER_KP = 1.0
FINGER_ARMATURE = 0.001
# Hand geoms: contype 2 / conaffinity 1 collide with default world geoms (1/1) but
# never with each other: (2 & 1) == 0 both ways.
HAND_CONTYPE, HAND_CONAFFINITY = 2, 1

_SKIN = (0.85, 0.68, 0.58, 1.0)
_PALM = (0.78, 0.60, 0.52, 1.0)


def _add_palm(root: mujoco.MjsBody, skeleton: RestSkeleton) -> None:
    """Palm boxes (wrist -> each finger MCP) and the wrist -> thumb CMC capsule."""
    bases = skeleton.base_offsets
    finger_y = bases[1:, 1]
    # Each box is as wide as the gap to its neighbours so the palm has no holes.
    gaps = np.abs(np.diff(finger_y))
    half_widths = 0.5 * np.maximum(np.r_[gaps[0], np.maximum(gaps[:-1], gaps[1:]), gaps[-1]], 0.016)
    for f, half_width in zip(range(1, 5), half_widths):
        end = bases[f]
        length = float(np.linalg.norm(end))
        direction = end / length
        # Box frame: x along the metacarpal, z dorsal (orthogonalized), y completes it.
        z = np.array([0.0, 0.0, 1.0]) - direction * direction[2]
        z /= np.linalg.norm(z)
        rot = np.column_stack([direction, np.cross(z, direction), z])
        root.add_geom(
            name=f"palm_{FINGERS[f]}",
            type=mujoco.mjtGeom.mjGEOM_BOX,
            pos=0.5 * end,
            quat=mat_to_quat(rot),
            size=[0.5 * length, half_width, PALM_HALF_THICKNESS],
            density=DENSITY,
            rgba=_PALM,
            contype=HAND_CONTYPE,
            conaffinity=HAND_CONAFFINITY,
        )
    root.add_geom(
        name="palm_thumb",
        type=mujoco.mjtGeom.mjGEOM_CAPSULE,
        fromto=np.r_[np.zeros(3), bases[0]],
        size=[FINGER_RADIUS + 0.002, 0, 0],
        density=DENSITY,
        rgba=_PALM,
        contype=HAND_CONTYPE,
        conaffinity=HAND_CONAFFINITY,
    )
    root.add_site(name="palm", pos=palm_centre(bases[1:]), size=[0.008, 0, 0], rgba=[0.2, 0.8, 0.2, 0.6])
    root.add_site(name=LANDMARK_NAMES[0], pos=[0, 0, 0], size=[0.006, 0, 0], rgba=[0.9, 0.1, 0.1, 0.8])


def _add_finger(spec: mujoco.MjSpec, root: mujoco.MjsBody, skeleton: RestSkeleton, f: int) -> None:
    """One finger: three bodies of three hinges each, a capsule per bone, landmark sites."""
    parent = root
    chain = FINGER_LANDMARKS[f]
    for k in range(3):
        j = 3 * f + k
        if k == 0:
            pos, quat = skeleton.base_offsets[f], mat_to_quat(skeleton.base_rotations[f])
        else:
            pos, quat = np.array([skeleton.segment_lengths[f, k - 1], 0.0, 0.0]), np.array([1.0, 0, 0, 0])
        body = parent.add_body(name=JOINT_NAMES[j], pos=pos, quat=quat)
        for d, (axis, dof) in enumerate(zip(DOF_AXES, DOF_NAMES)):
            name = dof_name(j, d)
            body.add_joint(
                name=name,
                type=mujoco.mjtJoint.mjJNT_HINGE,
                axis=axis,
                range=[POSE_LOWER[j, d], POSE_UPPER[j, d]],
                limited=mujoco.mjtLimited.mjLIMITED_TRUE,
                armature=FINGER_ARMATURE,
                damping=0.0,
            )
            actuator = spec.add_actuator(name=f"{name}_act", target=name, trntype=mujoco.mjtTrn.mjTRN_JOINT)
            actuator.set_to_position(kp=FINGER_KP, dampratio=1.0)
            actuator.ctrlrange = [POSE_LOWER[j, d], POSE_UPPER[j, d]]
            actuator.ctrllimited = mujoco.mjtLimited.mjLIMITED_TRUE
        length = skeleton.segment_lengths[f, k]
        # The last capsule's rounded end reaches the fingertip landmark.
        end = length - FINGER_RADIUS if k == 2 else length
        body.add_geom(
            name=f"{JOINT_NAMES[j]}_bone",
            type=mujoco.mjtGeom.mjGEOM_CAPSULE,
            fromto=[0, 0, 0, max(end, 1e-3), 0, 0],
            size=[FINGER_RADIUS, 0, 0],
            density=DENSITY,
            rgba=_SKIN,
            contype=HAND_CONTYPE,
            conaffinity=HAND_CONAFFINITY,
            friction=[1.0, 0.005, 0.0001],
            condim=4,
        )
        body.add_site(name=LANDMARK_NAMES[chain[k]], pos=[0, 0, 0], size=[0.005, 0, 0], rgba=[0.9, 0.1, 0.1, 0.8])
        if k == 2:
            body.add_site(
                name=LANDMARK_NAMES[chain[3]], pos=[length, 0, 0], size=[0.005, 0, 0], rgba=[0.1, 0.1, 0.9, 0.8]
            )
        parent = body


def build_customized_hand(shape: HandShape | np.ndarray | None = None, seed: int | None = None) -> RobotHand:
    """Build the customized hand for ``shape`` (or a random shape from ``seed``; default: average hand)."""
    if shape is None:
        shape = HandShape.random(seed) if seed is not None else HandShape()
    elif not isinstance(shape, HandShape):
        shape = HandShape(np.asarray(shape, dtype=float))
    skeleton = shape.rest_skeleton()

    spec = mujoco.MjSpec()
    spec.modelname = "customized_hand"
    spec.option.timestep = 0.004
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    spec.option.cone = mujoco.mjtCone.mjCONE_ELLIPTIC
    spec.option.iterations = 50
    spec.compiler.autolimits = True
    spec.compiler.degree = False  # MjSpec reads angles in degrees unless told otherwise

    root = add_flying_root(spec)
    root.gravcomp = 1.0
    _add_palm(root, skeleton)
    for f in range(5):
        _add_finger(spec, root, skeleton, f)
    for body in spec.bodies:
        if body.name != "world":
            body.gravcomp = 1.0

    finger_joints = tuple(
        tuple(dof_name(j, d) for j in range(3 * f, 3 * f + 3) for d in range(3)) for f in range(5)
    )
    # Keypoints for retargeting: palm, every joint landmark and every tip.
    keypoints = (Keypoint("palm", "palm"),) + tuple(
        Keypoint(LANDMARK_NAMES[i], LANDMARK_NAMES[i]) for i in range(len(LANDMARK_NAMES))
    )
    return RobotHand(
        name="customized",
        spec=spec,
        fingers=FINGERS,
        finger_joints=finger_joints,
        finger_actuators=tuple(f"{j}_act" for joints in finger_joints for j in joints),
        root_joints=tuple(j.name for j in root.joints),
        root_actuators=tuple(f"{j.name}_act" for j in root.joints),
        keypoints=keypoints,
        description="the operator's own hand: 15 joints x 3 hinges, capsules and palm boxes",
        extra={"shape": shape, "base_landmarks": BASE_LANDMARKS},
    )


def pose_to_qpos(pose: np.ndarray) -> np.ndarray:
    """Human pose (..., 15, 3) -> customized-hand finger joint vector (..., 45), in joint order."""
    pose = np.asarray(pose, dtype=float)
    return pose.reshape(pose.shape[:-2] + (45,))


def qpos_to_pose(qpos: np.ndarray) -> np.ndarray:
    """Inverse of :func:`pose_to_qpos`."""
    qpos = np.asarray(qpos, dtype=float)
    return qpos.reshape(qpos.shape[:-1] + (15, 3))

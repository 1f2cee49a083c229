"""Allegro hand v4 (Wonik Robotics), right, 16 DoF, built with MjSpec from published figures.

Source of figures: ``docs/robot_figures.md#allegro`` (read from dexsuite/dex-urdf
``robots/hands/allegro_hand/allegro_hand_right.urdf``): joint origins (xyz + rpy),
axes, limits, link masses and collision box sizes. No file of that description
is copied; the model is rebuilt here from the numbers.

Structure (Menagerie-like): default classes ``allegro`` / ``allegro/visual`` /
``allegro/collision`` / ``allegro/site`` plus one class per joint type
(``allegro/base``, ``allegro/proximal``, ...) that sets the joint range and its
actuator's ctrlrange together. Fingers thumb-first: ``th`` (joints 12-15),
``ff`` index (0-3), ``mf`` middle (4-7), ``rf`` ring (8-11). Bodies
``<f>_base, <f>_proximal, <f>_medial, <f>_distal``; joints ``<f>j0..3``;
actuators ``<f>j<i>_act``.

Frame: the Allegro base_link has z distal, y towards the thumb (index at +y) and
x palmar (flexion about y moves the tips to +x); its wrist frame lies 0.095 m
below it. The model is mounted under our root (= wrist frame) accordingly.

Deviations from the description, all to make contacts behave:
- the palm is one box of the listed thickness (0.0414 m) but as wide as the
  knuckle row (0.114 m) and as long as base-to-wrist (0.095 m); the listed palm
  boxes (0.072 / 0.0538 m wide) leave the ring and index bases uncovered;
- each distal link is a box plus a rounded tip pad (a capsule of the listed
  0.0196 m tip width, 0.022 m long for fingers, 0.04 m for the thumb) ending at
  the tip frame, so grasps roll instead of chattering on box corners;
- the URDF's inconsistent per-finger masses (e.g. distal 0.02 / 0.0388 / 0.0096 kg)
  are kept as listed; fixed tip links are merged into their distal link.

Keypoints: palm centre, the four tips, and the origin of each medial link
(PIP joint for fingers -> ``<finger>_pip``; for the thumb the joint proximal to
its medial link -> ``thumb_mcp``), the rule used by every manyhands hand.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from manyhands.robots import mjcf_utils as mu
from manyhands.robots.base import Keypoint, RobotHand, add_flying_root

NAME = "allegro"

# URDF base_link frame: +z distal, +y thumb side; wrist frame 0.095 m below.
BASE_DISTAL = (0.0, 0.0, 1.0)
BASE_THUMB = (0.0, 1.0, 0.0)
BASE_WRIST_POS = (0.0, 0.0, -0.095)

# Real Allegro gains are low (about 0.5-3 N m/rad) and its motors give ~0.7 N m.
DEFAULT_KP = 1.0
DEFAULT_FORCE_LIMIT = 0.7
DEFAULT_ARMATURE = 0.001

LINK_WIDTH = 0.0196  # x (palmar-dorsal) full size of every finger link box
LINK_DEPTH = 0.0275  # y (lateral) full size
TIP_RADIUS = LINK_WIDTH / 2

# Joint ranges per joint type (rad), from the figures.
RANGES = {
    "base": (-0.47, 0.47),
    "proximal": (-0.196, 1.61),
    "medial": (-0.174, 1.709),
    "distal": (-0.227, 1.618),
    "thumb_base": (0.263, 1.396),
    "thumb_proximal": (-0.105, 1.163),
    "thumb_medial": (-0.189, 1.644),
    "thumb_distal": (-0.162, 1.719),
}


@dataclass(frozen=True)
class _Finger:
    prefix: str  # th, ff, mf, rf
    human: str  # thumb, index, middle, ring
    base_pos: tuple[float, float, float]
    base_rpy: tuple[float, float, float]
    # (body suffix, joint class, axis, origin in the parent link, link mass)
    links: tuple[tuple[str, str, tuple[float, float, float], tuple[float, float, float], float], ...]
    tip_offset: float  # tip frame along the distal link's z
    tip_pad: float  # length of the rounded tip pad


def _finger(prefix: str, human: str, pos, rpy, masses) -> _Finger:
    return _Finger(
        prefix, human, pos, rpy,
        (
            ("base", "base", (0, 0, 1), (0, 0, 0), masses[0]),
            ("proximal", "proximal", (0, 1, 0), (0, 0, 0.0164), masses[1]),
            ("medial", "medial", (0, 1, 0), (0, 0, 0.054), masses[2]),
            ("distal", "distal", (0, 1, 0), (0, 0, 0.0384), masses[3]),
        ),
        tip_offset=0.0387,
        tip_pad=0.022,
    )


# Thumb first (joints 12-15), then index (0-3), middle (4-7), ring (8-11).
# Distal masses include the fixed tip link's mass.
FINGERS: tuple[_Finger, ...] = (
    _Finger(
        "th", "thumb", (-0.0182, 0.019333, -0.045987), (0.0, -1.658063, -1.570796),
        (
            ("base", "thumb_base", (-1, 0, 0), (0, 0, 0), 0.0176),
            ("proximal", "thumb_proximal", (0, 0, 1), (-0.027, 0.005, 0.0399), 0.0119),
            ("medial", "thumb_medial", (0, 1, 0), (0, 0, 0.0177), 0.038),
            ("distal", "thumb_distal", (0, 1, 0), (0, 0, 0.0514), 0.0388 + 0.0168),
        ),
        tip_offset=0.0543,
        tip_pad=0.04,
    ),
    _finger("ff", "index", (0.0, 0.0435, -0.001542), (-0.087266, 0.0, 0.0), (0.0119, 0.065, 0.0355, 0.02 + 0.0168)),
    _finger("mf", "middle", (0.0, 0.0, 0.0007), (0.0, 0.0, 0.0), (0.005, 0.065, 0.0355, 0.0388 + 0.0096)),
    _finger("rf", "ring", (0.0, -0.0435, -0.001542), (0.087266, 0.0, 0.0), (0.005, 0.065, 0.0355, 0.0096 + 0.0168)),
)

PALM_MASS = 0.4154
# Palm box (half sizes) and centre in base_link coordinates (see module docstring).
PALM_HALF = (0.0207, 0.057, 0.0475)
PALM_CENTER = (-0.0093, 0.0, -0.0475)
# Thumb base box, listed 0.0358 x 0.034 x 0.0455, placed along the link towards joint 13.
THUMB_BASE_HALF = (0.0179, 0.017, 0.02275)
THUMB_BASE_CENTER = (-0.0135, 0.0025, 0.02)


@dataclass
class AllegroParts:
    """Names of what :func:`add_allegro` built."""

    fingers: tuple[str, ...]
    finger_joints: tuple[tuple[str, ...], ...]
    finger_actuators: tuple[str, ...]
    keypoints: tuple[Keypoint, ...]
    mass: float


def add_allegro(
    spec: mujoco.MjSpec,
    parent: mujoco.MjsBody,
    *,
    kp: float = DEFAULT_KP,
    dampratio: float = 1.0,
    force_limit: float = DEFAULT_FORCE_LIMIT,
    armature: float = DEFAULT_ARMATURE,
) -> AllegroParts:
    """Build the Allegro hand under ``parent``, whose frame is taken as the wrist frame."""
    classes = mu.add_robot_classes(
        spec, NAME, armature=armature, damping=0.01, visual_rgba=(0.15, 0.15, 0.15, 1.0)
    )
    joint_classes = {
        key: mu.add_joint_class(
            spec, classes.main, f"{NAME}/{key}", rng, kp=kp, dampratio=dampratio,
            forcerange=(-force_limit, force_limit),
        )
        for key, rng in RANGES.items()
    }
    mount_pos, mount_quat = mu.wrist_mount(BASE_DISTAL, BASE_THUMB, BASE_WRIST_POS)
    # The palm geoms belong to ``parent`` itself, so a flying root
    # carries the palm's mass and no massless jointed body appears.
    palm_pos, palm_quat = _in_frame(mount_pos, mount_quat, PALM_CENTER)
    mu.add_box(parent, classes, "palm_collision", PALM_HALF, palm_pos, palm_quat, mass=PALM_MASS)
    parent.add_site(default=classes.site, name="palm", pos=list(palm_pos), quat=list(palm_quat))

    fingers, joints, actuators, keypoints = [], [], [], []
    white = (0.92, 0.92, 0.92, 1.0)
    for finger in FINGERS:
        pos, quat = mu.compose(mount_pos, mount_quat, finger.base_pos, mu.rpy_to_quat(finger.base_rpy))
        body = parent.add_body(name=f"{finger.prefix}_base", pos=list(pos), quat=list(quat))
        finger_joints = []
        for i, (suffix, jclass, axis, origin, mass) in enumerate(finger.links):
            if i > 0:
                body = body.add_body(name=f"{finger.prefix}_{suffix}", pos=list(origin))
            jname = f"{finger.prefix}j{i}"
            body.add_joint(default=joint_classes[jclass], name=jname, axis=list(axis))
            finger_joints.append(jname)
            actuators.append(mu.add_position_actuator(spec, jname, joint_classes[jclass]).name)
            if suffix == "medial":
                site = body.add_site(default=classes.site, name=f"{finger.prefix}_{_mid_name(finger)}")
                keypoints.append(Keypoint(site.name, f"{finger.human}_{_mid_name(finger)}"))
            length = _link_length(finger, i)
            if suffix == "distal":
                _add_distal(body, classes, finger, mass, white)
            elif suffix == "base" and finger.prefix == "th":
                mu.add_box(body, classes, f"{finger.prefix}_{suffix}_collision", THUMB_BASE_HALF, THUMB_BASE_CENTER, mass=mass)
            else:
                half = (LINK_WIDTH / 2, LINK_DEPTH / 2, length / 2)
                mu.add_box(body, classes, f"{finger.prefix}_{suffix}_collision", half, (0, 0, length / 2), mass=mass)
        tip = body.add_site(default=classes.site, name=f"{finger.prefix}_tip", pos=[0, 0, finger.tip_offset])
        keypoints.append(Keypoint(tip.name, f"{finger.human}_tip"))
        fingers.append(finger.human)
        joints.append(tuple(finger_joints))

    # Contacts between the palm and the links that sit on it (not parent/child,
    # so MuJoCo does not filter them itself).
    root = parent.name
    for prefix in ("ff", "mf", "rf", "th"):
        mu.exclude(spec, root, f"{prefix}_proximal")
    mu.exclude(spec, root, "th_medial")

    # Keypoints thumb first: palm, then per finger mid and tip (as built).
    kps = (Keypoint("palm", "palm"), *keypoints)
    mass = PALM_MASS + sum(link[4] for f in FINGERS for link in f.links)
    return AllegroParts(tuple(fingers), tuple(joints), tuple(actuators), kps, mass)


def build_allegro(
    kp: float = DEFAULT_KP,
    dampratio: float = 1.0,
    force_limit: float = DEFAULT_FORCE_LIMIT,
    armature: float = DEFAULT_ARMATURE,
    gravcomp: bool = True,
) -> RobotHand:
    """Flying Allegro hand: 6-DoF root plus 16 position-controlled finger joints."""
    spec = mujoco.MjSpec()
    mu.prepare_spec(spec, NAME)
    root = add_flying_root(spec)
    parts = add_allegro(spec, root, kp=kp, dampratio=dampratio, force_limit=force_limit, armature=armature)
    if gravcomp:
        mu.set_gravcomp(root)
    mu.add_home_key(spec, parts.finger_joints)
    return RobotHand(
        name=NAME,
        spec=spec,
        fingers=parts.fingers,
        finger_joints=parts.finger_joints,
        finger_actuators=parts.finger_actuators,
        root_joints=tuple(j.name for j in root.joints),
        root_actuators=tuple(f"{j.name}_act" for j in root.joints),
        keypoints=parts.keypoints,
        mounting="flying",
        description="Allegro hand v4, right, 16 DoF (Wonik Robotics); primitive collision shapes",
        extra={"mass": parts.mass, "source": "docs/robot_figures.md#allegro: dex-urdf allegro_hand_right.urdf"},
    )


# --------------------------------------------------------------------------- helpers
def _mid_name(finger: _Finger) -> str:
    return "mcp" if finger.human == "thumb" else "pip"


def _link_length(finger: _Finger, i: int) -> float:
    if i + 1 < len(finger.links):
        return float(np.linalg.norm(finger.links[i + 1][3]))
    return finger.tip_offset


def _in_frame(pos, quat, local_pos) -> tuple[np.ndarray, np.ndarray]:
    """Pose (pos, quat) in the parent of a frame, of a point with identity orientation in that frame."""
    return mu.compose(pos, quat, local_pos, (1.0, 0.0, 0.0, 0.0))


def _add_distal(body: mujoco.MjsBody, classes: mu.HandClasses, finger: _Finger, mass: float, rgba) -> None:
    """Distal link: a box up to the tip pad plus a rounded pad ending at the tip frame."""
    box_len = finger.tip_offset - finger.tip_pad
    half = (LINK_WIDTH / 2, LINK_DEPTH / 2, box_len / 2)
    pad_start = box_len + TIP_RADIUS
    pad_end = finger.tip_offset - TIP_RADIUS
    vols = [mu.box_volume(half), mu.capsule_volume(TIP_RADIUS, (pad_end - pad_start) / 2)]
    m_box, m_pad = mu.split_mass(mass, vols)
    mu.add_box(body, classes, f"{finger.prefix}_distal_collision", half, (0, 0, box_len / 2), mass=m_box)
    mu.add_capsule(
        body, classes, f"{finger.prefix}_tip_collision", (0, 0, pad_start), (0, 0, pad_end), TIP_RADIUS,
        mass=m_pad, rgba=rgba,
    )

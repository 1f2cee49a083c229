"""Schunk SVH five-finger hand, right: 9 actuated DoF driving 20 joints, built with MjSpec.

Source of figures: ``docs/robot_figures.md#schunk-svh`` (read from dexsuite/dex-urdf
``robots/hands/schunk_hand/schunk_svh_hand_right.urdf``): joint origins (xyz +
rpy), axes, limits, mimic multipliers and the listed link masses. The
description itself is not copied. Masses it does not list and all collision
sizes are our estimates (capsules of 9-10 mm radius along each phalanx, two palm
boxes spanning the knuckle row), marked ``# est.`` below.

Couplings: the eleven mimic joints follow their master linearly through MuJoCo
joint equality constraints (``polycoef``), so the physics honours them; they are
also listed in :attr:`RobotHand.couplings` for retargeting. Coupled joints carry
no actuator and no limit of their own (the master's limit bounds them; their
ranges stay in the model for reference).

Joint names (ours -> URDF): th_opposition (Thumb_Opposition), th_flexion
(Thumb_Flexion), th_medial (j3), th_distal (j4); ff_spread (index_spread),
ff_proximal (Index_Finger_Proximal), ff_medial (Index_Finger_Distal), ff_distal
(j14); mf_proximal (Middle_Finger_Proximal), mf_medial (Middle_Finger_Distal),
mf_distal (j15); rf_spread (ring_spread), rf_proximal (Ring_Finger), rf_medial
(j12), rf_distal (j16); lf_palm_curl (j5: cups the little-finger side of the
palm with the thumb opposition), lf_spread (Finger_Spread), lf_proximal (Pinky),
lf_medial (j13), lf_distal (j17). Per finger, thumb to little: 4, 4, 3, 4, 5.

The URDF's massless "virtual" spread frames are merged into the proximal
link (two hinges in one body, spread first), which is kinematically identical.

Frame: in the SVH base link, z is distal, -x points to the thumb side and +y is
palmar; the wrist is the base link origin.

Keypoints: palm centre, five tips, the origin of each medial link (PIP for
fingers -> ``<finger>_pip``, thumb -> ``thumb_mcp``).
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from manyhands.robots import mjcf_utils as mu
from manyhands.robots.base import Coupling, Keypoint, RobotHand, add_flying_root

NAME = "svh"

BASE_DISTAL = (0.0, 0.0, 1.0)
BASE_THUMB = (-1.0, 0.0, 0.0)
BASE_WRIST_POS = (0.0, 0.0, 0.0)
E1_OFFSET = (0.0, -0.01313, 0.0)  # fixed right_hand_f4: base link -> palm frame e1

DEFAULT_KP = 2.0  # N m/rad
DEFAULT_FORCE_LIMIT = 2.0  # N m
DEFAULT_ARMATURE = 0.001
FINGER_RADIUS = 0.009  # est.
THUMB_RADIUS = 0.010  # est.
PALM_MASS = 0.55  # est. (palm shell, motors and electronics of e1)
PALM_LITTLE_MASS = 0.08  # est.


@dataclass(frozen=True)
class _Joint:
    name: str
    axis: tuple[float, float, float]
    range: tuple[float, float]
    master: str | None = None  # coupled: q = multiplier * q_master
    multiplier: float = 1.0


@dataclass(frozen=True)
class _Link:
    body: str
    parent: str  # "root" (the palm frame e1) or another link's body
    pos: tuple[float, float, float]
    rpy: tuple[float, float, float]
    joints: tuple[_Joint, ...]
    end: tuple[float, float, float]  # next joint or tip, in this body's frame
    mass: float
    radius: float = FINGER_RADIUS
    # Rotation from the URDF's virtual spread frame to the proximal link; with
    # ``virtual_joint`` the first joint turns the virtual frame (a spread hinge).
    post_rpy: tuple[float, float, float] | None = None
    virtual_joint: bool = False
    tip: str | None = None  # tip site name when this is a distal link
    mid: str | None = None  # mid keypoint landmark when this is a medial link


_Z = (0.0, 0.0, 1.0)
_HALF_PI = 1.5707
LINKS: tuple[_Link, ...] = (
    # thumb
    _Link("th_base", "root", (-0.0169, 0.02626, 0.0), (0.0, 0.2618, 1.571),
          (_Joint("th_opposition", (0.0, 0.0, -1.0), (0.0, 0.9879)),), (0.0, 0.0, 0.04596), 0.05,  # est.
          radius=THUMB_RADIUS),
    _Link("th_proximal", "th_base", (0.0, 0.0, 0.04596), (1.57079, -0.6004, 1.57079),
          (_Joint("th_flexion", _Z, (0.0, 0.9704)),), (0.0485, 0.0, 0.0), 0.04, radius=THUMB_RADIUS),  # est.
    _Link("th_medial", "th_proximal", (0.0485, 0.0, 0.0), (0.0, 0.0, 0.0),
          (_Joint("th_medial", _Z, (0.0, 0.9851), "th_flexion", 1.01511),), (0.03, 0.0, 0.0), 0.03,  # est.
          radius=THUMB_RADIUS, mid="thumb_mcp"),
    _Link("th_distal", "th_medial", (0.03, 0.0, 0.0), (0.0, 0.0, 0.0),
          (_Joint("th_distal", _Z, (0.0, 1.406), "th_flexion", 1.44889),), (0.0275, 0.0, 0.0), 0.02,
          radius=THUMB_RADIUS, tip="th_tip"),
    # little-finger side of the palm (e2), cupped with the thumb opposition
    _Link("palm_little", "root", (0.0184, 0.006, 0.0375), (0.0, 0.0, 0.0),
          (_Joint("lf_palm_curl", _Z, (0.0, 0.9879), "th_opposition", 1.0),), (0.0, 0.0, 0.0), PALM_LITTLE_MASS),
    # index
    _Link("ff_proximal", "root", (-0.025, 0.0, 0.11), (0.0, -_HALF_PI, _HALF_PI),
          (_Joint("ff_spread", _Z, (0.0, 0.2883), "lf_spread", 0.5), _Joint("ff_proximal", _Z, (0.0, 0.7985))),
          (0.04804, 0.0, 0.0), 0.04, post_rpy=(-_HALF_PI, 0.0, 0.0), virtual_joint=True),  # est.
    _Link("ff_medial", "ff_proximal", (0.04804, 0.0, 0.0), (0.0, 0.0, 0.0),
          (_Joint("ff_medial", _Z, (0.0, 1.334)),), (0.026, 0.0, 0.0), 0.024, mid="index_pip"),
    _Link("ff_distal", "ff_medial", (0.026, 0.0, 0.0), (0.0, 0.0, 0.0),
          (_Joint("ff_distal", _Z, (0.0, 1.394), "ff_medial", 1.045),), (0.014, 0.0, 0.0), 0.02, tip="ff_tip"),
    # middle (no spread: the URDF's middle_spread_dummy is fixed)
    _Link("mf_proximal", "root", (0.0, 0.0, 0.11), (0.0, -_HALF_PI, _HALF_PI),
          (_Joint("mf_proximal", _Z, (0.0, 0.7985)),), (0.05004, 0.0, 0.0), 0.04,  # est.
          post_rpy=(-_HALF_PI, 0.0, 0.0)),
    _Link("mf_medial", "mf_proximal", (0.05004, 0.0, 0.0), (0.0, 0.0, 0.0),
          (_Joint("mf_medial", _Z, (0.0, 1.334)),), (0.032, 0.0, 0.0), 0.024, mid="middle_pip"),  # est.
    _Link("mf_distal", "mf_medial", (0.032, 0.0, 0.0), (0.0, 0.0, 0.0),
          (_Joint("mf_distal", _Z, (0.0, 1.334), "mf_medial", 1.0454),), (0.014, 0.0, 0.0), 0.02, tip="mf_tip"),
    # ring (on the little-finger side of the palm)
    _Link("rf_proximal", "palm_little", (0.003855, -0.006, 0.0655), (-_HALF_PI, -_HALF_PI, 0.0),
          (_Joint("rf_spread", _Z, (0.0, 0.2883), "lf_spread", 0.5), _Joint("rf_proximal", _Z, (0.0, 0.9818))),
          (0.05004, 0.0, 0.0), 0.04, post_rpy=(_HALF_PI, 0.0, 0.0), virtual_joint=True),  # est.
    _Link("rf_medial", "rf_proximal", (0.05004, 0.0, 0.0), (0.0, 0.0, 0.0),
          (_Joint("rf_medial", _Z, (0.0, 1.334), "rf_proximal", 1.3588),), (0.032, 0.0, 0.0), 0.024,  # est.
          mid="ring_pip"),
    _Link("rf_distal", "rf_medial", (0.032, 0.0, 0.0), (0.0, 0.0, 0.0),
          (_Joint("rf_distal", _Z, (0.0, 1.395), "rf_proximal", 1.42093),), (0.014, 0.0, 0.0), 0.02, tip="rf_tip"),
    # little
    _Link("lf_proximal", "palm_little", (0.025355, -0.006, 0.056), (-_HALF_PI, -_HALF_PI, 0.0),
          (_Joint("lf_spread", _Z, (0.0, 0.5829)), _Joint("lf_proximal", _Z, (0.0, 0.9818))),
          (0.04454, 0.0, 0.0), 0.035, post_rpy=(_HALF_PI, 0.0, 0.0), virtual_joint=True),  # est.
    _Link("lf_medial", "lf_proximal", (0.04454, 0.0, 0.0), (0.0, 0.0, 0.0),
          (_Joint("lf_medial", _Z, (0.0, 1.334), "lf_proximal", 1.3588),), (0.022, 0.0, 0.0), 0.02,
          mid="little_pip"),
    _Link("lf_distal", "lf_medial", (0.022, 0.0, 0.0), (0.0, 0.0, 0.0),
          (_Joint("lf_distal", _Z, (0.0, 1.3971), "lf_proximal", 1.42307),), (0.014, 0.0, 0.0), 0.02, tip="lf_tip"),
)

FINGER_JOINTS: dict[str, tuple[str, ...]] = {
    "thumb": ("th_opposition", "th_flexion", "th_medial", "th_distal"),
    "index": ("ff_spread", "ff_proximal", "ff_medial", "ff_distal"),
    "middle": ("mf_proximal", "mf_medial", "mf_distal"),
    "ring": ("rf_spread", "rf_proximal", "rf_medial", "rf_distal"),
    "little": ("lf_palm_curl", "lf_spread", "lf_proximal", "lf_medial", "lf_distal"),
}
TIP_SITES = {"thumb": "th_tip", "index": "ff_tip", "middle": "mf_tip", "ring": "rf_tip", "little": "lf_tip"}

# Palm boxes (half sizes, centre) in e1 and in palm_little coordinates. est.
PALM_E1_HALF = (0.0245, 0.014, 0.05)
PALM_E1_CENTER = (-0.0125, 0.0, 0.05)
PALM_LITTLE_HALF = (0.021, 0.014, 0.0425)
PALM_LITTLE_CENTER = (0.015, -0.006, 0.0125)


def couplings() -> tuple[Coupling, ...]:
    """The eleven mimic relations of the SVH (joint follows master linearly)."""
    return tuple(
        Coupling(j.name, j.master, j.multiplier) for link in LINKS for j in link.joints if j.master is not None
    )


def build_svh(
    kp: float = DEFAULT_KP,
    dampratio: float = 1.0,
    force_limit: float = DEFAULT_FORCE_LIMIT,
    armature: float = DEFAULT_ARMATURE,
    gravcomp: bool = True,
) -> RobotHand:
    """Flying Schunk SVH: 6-DoF root, 9 position actuators, 20 joints (11 coupled by equalities)."""
    spec = mujoco.MjSpec()
    mu.prepare_spec(spec, NAME)
    root = add_flying_root(spec)
    classes = mu.add_robot_classes(
        spec, NAME, armature=armature, damping=0.01, visual_rgba=(0.55, 0.55, 0.58, 1.0)
    )
    mount_pos, mount_quat = mu.wrist_mount(BASE_DISTAL, BASE_THUMB, BASE_WRIST_POS)
    e1_pos, e1_quat = mu.compose(mount_pos, mount_quat, E1_OFFSET, (1.0, 0.0, 0.0, 0.0))

    center, quat = mu.compose(e1_pos, e1_quat, PALM_E1_CENTER, (1.0, 0.0, 0.0, 0.0))
    mu.add_box(root, classes, "palm_collision", PALM_E1_HALF, center, quat, mass=PALM_MASS)
    palm_site_pos = mu.compose(e1_pos, e1_quat, (0.0, 0.0, 0.06), (1.0, 0.0, 0.0, 0.0))[0]
    root.add_site(default=classes.site, name="palm", pos=list(palm_site_pos), quat=list(quat))

    joint_classes: dict[str, mujoco.MjsDefault] = {}
    coupled_class = None
    bodies: dict[str, mujoco.MjsBody] = {"root": root}
    actuators: dict[str, str] = {}
    sites: dict[str, str] = {}
    for link in LINKS:
        parent = bodies[link.parent]
        quat_v = mu.rpy_to_quat(link.rpy)
        pos = np.asarray(link.pos, float)
        if link.parent == "root":
            pos, quat_v = mu.compose(e1_pos, e1_quat, pos, quat_v)
        quat_post = mu.rpy_to_quat(link.post_rpy) if link.post_rpy else np.array([1.0, 0, 0, 0])
        body = parent.add_body(name=link.body, pos=list(pos), quat=list(mu.quat_mul(quat_v, quat_post)))
        bodies[link.body] = body
        for k, joint in enumerate(link.joints):
            # The first joint of a merged virtual frame turns about its axis as
            # seen from the proximal link: rotate it by the inverse post rotation.
            on_virtual = link.virtual_joint and k == 0
            axis = mu.quat_rotate(mu.quat_conj(quat_post), joint.axis) if on_virtual else np.asarray(joint.axis)
            if joint.master is None:
                cls_name = f"{NAME}/{joint.name}"
                cls = mu.add_joint_class(
                    spec, classes.main, cls_name, joint.range, kp=kp, dampratio=dampratio,
                    forcerange=(-force_limit, force_limit),
                )
                joint_classes[joint.name] = cls
                body.add_joint(default=cls, name=joint.name, axis=list(axis))
                actuators[joint.name] = mu.add_position_actuator(spec, joint.name, cls).name
            else:
                if coupled_class is None:
                    coupled_class = spec.add_default(f"{NAME}/coupled", classes.main)
                j = body.add_joint(default=coupled_class, name=joint.name, axis=list(axis), range=list(joint.range))
                # The master's limit bounds a coupled joint; a second limit on it would
                # only duplicate that constraint.
                j.limited = mujoco.mjtLimited.mjLIMITED_FALSE
        if link.body == "palm_little":
            mu.add_box(body, classes, "palm_little_collision", PALM_LITTLE_HALF, PALM_LITTLE_CENTER,
                       mass=link.mass)
        else:
            end = np.asarray(link.end, float)
            if link.tip:
                # the capsule's end cap reaches the tip frame
                end = end * max(0.0, 1.0 - link.radius / np.linalg.norm(end))
            mu.add_capsule(body, classes, f"{link.body}_collision", (0.0, 0.0, 0.0), end, link.radius,
                           mass=link.mass)
        if link.tip:
            sites[link.tip] = body.add_site(default=classes.site, name=link.tip, pos=list(link.end)).name
        if link.mid:
            name = f"{link.body.split('_')[0]}_{link.mid.split('_')[1]}"
            sites[link.mid] = body.add_site(default=classes.site, name=name).name

    for c in couplings():
        mu.add_joint_coupling(spec, c.joint, c.master, c.multiplier, c.offset)

    # Palm against the links that rest on it without being its children.
    for body in ("th_proximal", "rf_proximal", "lf_proximal"):
        mu.exclude(spec, root.name, body)
    mu.exclude(spec, "palm_little", "th_base")

    if gravcomp:
        mu.set_gravcomp(root)
    fingers = tuple(FINGER_JOINTS)
    finger_joints = tuple(FINGER_JOINTS.values())
    mu.add_home_key(spec, finger_joints)
    keypoints = [Keypoint("palm", "palm")]
    for finger in fingers:
        mid = "thumb_mcp" if finger == "thumb" else f"{finger}_pip"
        keypoints += [Keypoint(sites[mid], mid), Keypoint(sites[TIP_SITES[finger]], f"{finger}_tip")]
    return RobotHand(
        name=NAME,
        spec=spec,
        fingers=fingers,
        finger_joints=finger_joints,
        finger_actuators=tuple(actuators[j] for joints in finger_joints for j in joints if j in actuators),
        root_joints=tuple(j.name for j in root.joints),
        root_actuators=tuple(f"{j.name}_act" for j in root.joints),
        keypoints=tuple(keypoints),
        couplings=couplings(),
        mounting="flying",
        description="Schunk SVH, right: 9 actuated DoF driving 20 joints; primitive collision shapes",
        extra={"source": "docs/robot_figures.md#schunk-svh: dex-urdf schunk_svh_hand_right.urdf"},
    )

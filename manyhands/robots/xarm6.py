"""UFactory xArm6 arm, alone or carrying the Allegro hand (the paper's real robot), built with MjSpec.

Source of figures: ``docs/robot_figures.md#xarm6`` (read from yzqin/dex-hand-teleop
``assets/robot/xarm6_description/xarm6.urdf`` and ``xarm6_allegro.urdf``): joint
origins (xyz + rpy), axes, limits and link masses; the Allegro hand sits on the
flange through a fixed joint link6 -> base_link at xyz (0, 0, 0.095), rpy (0, 0, pi),
which puts the Allegro wrist frame on the flange. Collision capsules and their
radii, actuator gains, torque limits and armature are our estimates (``# est.``).

The arm stands on a fixed base at the world origin. Its six joints
``joint1..joint6`` carry position actuators ``joint<i>_act`` (ctrlrange = joint
range) with gravity compensation on the links, standing in for the real
controller's gravity feed-forward. For the hand variant the Allegro hand is
built under a body ``hand_root`` fixed to the flange whose frame is the wrist
frame of the frame convention (so an IK target for the site ``ee`` is the pose a
flying hand's root would have).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import mujoco

from manyhands.robots import mjcf_utils as mu
from manyhands.robots.allegro import BASE_DISTAL, BASE_THUMB, BASE_WRIST_POS, add_allegro
from manyhands.robots.base import ROOT_BODY, RobotHand

NAME = "xarm6"
_TWO_PI = 6.2832

# (body, parent, origin xyz, origin rpy, range, mass, capsule start/end in the body, radius)
_LINKS = (
    ("link1", "link_base", (0.0, 0.0, 0.267), (0.0, 0.0, 0.0), (-_TWO_PI, _TWO_PI), 2.16,
     ((0.0, 0.0, -0.13), (0.0, 0.0, 0.0)), 0.055),
    ("link2", "link1", (0.0, 0.0, 0.0), (-1.5708, 0.0, 0.0), (-2.059, 2.0944), 1.71,
     ((0.0, 0.0, 0.0), (0.0535, -0.2845, 0.0)), 0.05),
    ("link3", "link2", (0.0535, -0.2845, 0.0), (0.0, 0.0, 0.0), (-3.927, 0.192), 1.384,
     ((0.0, 0.0, 0.0), (0.0775, 0.15, 0.0)), 0.045),
    ("link4", "link3", (0.0775, 0.3425, 0.0), (-1.5708, 0.0, 0.0), (-_TWO_PI, _TWO_PI), 1.115,
     ((0.0, 0.0, -0.19), (0.0, 0.0, -0.03)), 0.04),
    ("link5", "link4", (0.0, 0.0, 0.0), (1.5708, 0.0, 0.0), (-1.693, 3.1416), 1.275,
     ((0.0, 0.0, 0.0), (0.076, 0.097, 0.0)), 0.04),
    ("link6", "link5", (0.076, 0.097, 0.0), (-1.5708, 0.0, 0.0), (-_TWO_PI, _TWO_PI), 0.1096,
     ((0.0, 0.0, -0.02), (0.0, 0.0, -0.005)), 0.035),
)
BASE_MASS = 2.7
KP = (2000.0, 2000.0, 1500.0, 1000.0, 1000.0, 500.0)  # N m/rad, est.
TORQUE_LIMIT = (50.0, 50.0, 32.0, 32.0, 32.0, 20.0)  # N m, est.
ARMATURE = 0.1  # kg m^2, reflected rotor inertia of a harmonic drive, est.
JOINT_DAMPING = 1.0  # N m s/rad, est.
# Allegro base_link on the flange (docs/robot_figures.md#xarm6, xarm6_allegro.urdf).
HAND_MOUNT_POS = (0.0, 0.0, 0.095)
HAND_MOUNT_RPY = (0.0, 0.0, 3.1416)
EE_SITE = "ee"
# Home: forearm level, palm down, fingers pointing forward (wrist about 0.49 m out, 0.70 m up).
HOME_ARM = (0.0, 0.0, -1.5708, 0.0, 0.0, 0.0)


@dataclass
class RobotArm:
    """An arm model and the names a controller or an IK needs."""

    name: str
    spec: mujoco.MjSpec
    joints: tuple[str, ...]
    actuators: tuple[str, ...]
    base_body: str
    flange_body: str
    ee_site: str
    extra: dict = field(default_factory=dict)

    def compile(self) -> mujoco.MjModel:
        """Compile the arm alone (on a copy)."""
        return self.spec.copy().compile()


def add_xarm6(spec: mujoco.MjSpec, gravcomp: bool = True) -> RobotArm:
    """Add the xArm6 on a fixed base at the world origin; returns its names."""
    classes = mu.add_robot_classes(
        spec, NAME, armature=ARMATURE, damping=JOINT_DAMPING, condim=3,
        visual_rgba=(0.85, 0.85, 0.87, 1.0),
    )
    base = spec.worldbody.add_body(name="link_base")
    base_geom = base.add_geom(
        default=classes.collision, name="link_base_collision", type=mujoco.mjtGeom.mjGEOM_CYLINDER,
        fromto=[0.0, 0.0, 0.0, 0.0, 0.0, 0.12], size=[0.06, 0.0, 0.0],  # est.
    )
    base_geom.mass = BASE_MASS
    base.add_geom(
        default=classes.visual, name="link_base_visual", type=mujoco.mjtGeom.mjGEOM_CYLINDER,
        fromto=[0.0, 0.0, 0.0, 0.0, 0.0, 0.12], size=[0.06, 0.0, 0.0],
    )
    bodies = {"link_base": base}
    joints, actuators = [], []
    for i, (name, parent, pos, rpy, rng, mass, (start, end), radius) in enumerate(_LINKS):
        body = bodies[parent].add_body(name=name, pos=list(pos), quat=list(mu.rpy_to_quat(rpy)))
        bodies[name] = body
        joint_name = f"joint{i + 1}"
        cls = mu.add_joint_class(
            spec, classes.main, f"{NAME}/{joint_name}", rng, kp=KP[i], dampratio=1.0,
            forcerange=(-TORQUE_LIMIT[i], TORQUE_LIMIT[i]),
        )
        body.add_joint(default=cls, name=joint_name, axis=[0.0, 0.0, 1.0])
        mu.add_capsule(body, classes, f"{name}_collision", start, end, radius, mass=mass)
        joints.append(joint_name)
        actuators.append(mu.add_position_actuator(spec, joint_name, cls).name)
    # link_base is welded to the world, so MuJoCo's parent-child filter does not
    # cover it: exclude its contact with link1 explicitly.
    mu.exclude(spec, "link_base", "link1")
    flange = bodies["link6"]
    flange.add_site(default=classes.site, name="flange")
    if gravcomp:
        for body in bodies.values():
            body.gravcomp = 1.0
    return RobotArm(NAME, spec, tuple(joints), tuple(actuators), "link_base", "link6", "flange")


def build_xarm6(gravcomp: bool = True) -> RobotArm:
    """The xArm6 alone (ee site at the flange)."""
    spec = mujoco.MjSpec()
    mu.prepare_spec(spec, NAME)
    arm = add_xarm6(spec, gravcomp=gravcomp)
    spec.add_key(name="home", qpos=list(HOME_ARM))
    return arm


def build_xarm6_allegro(
    kp: float | None = None,
    dampratio: float = 1.0,
    gravcomp: bool = True,
) -> RobotHand:
    """xArm6 with the Allegro hand on its flange (mounting='arm', root joints = the 6 arm joints)."""
    spec = mujoco.MjSpec()
    mu.prepare_spec(spec, "xarm6_allegro")
    arm = add_xarm6(spec, gravcomp=gravcomp)
    flange = spec.body(arm.flange_body)
    # hand_root (the wrist frame) = flange * T(base_link) * inverse(base_link in the wrist frame)
    base_in_wrist = mu.wrist_mount(BASE_DISTAL, BASE_THUMB, BASE_WRIST_POS)
    root_pos, root_quat = mu.compose(HAND_MOUNT_POS, mu.rpy_to_quat(HAND_MOUNT_RPY), *mu.invert(*base_in_wrist))
    hand_root = flange.add_body(name=ROOT_BODY, pos=list(root_pos), quat=list(root_quat))
    hand_kwargs = {"dampratio": dampratio} | ({"kp": kp} if kp is not None else {})
    parts = add_allegro(spec, hand_root, **hand_kwargs)
    hand_root.add_site(name=EE_SITE, group=mu.GROUP_SITE, size=[0.005] * 3)
    # The palm and the thumb base sit right on the flange, and the thumb's proximal and
    # medial links swing over it: our estimated wrist capsules (link5 r 40 mm, link6 r
    # 35 mm) overlap them in most of the thumb's range (th_proximal in 95 % of random
    # hand poses, up to 15 mm deep), which the real hand on its adapter does not. Left
    # in, they push the thumb off every grasp (xarm6_allegro replays 15 of 20 relocate
    # demos with them, 20 of 20 without; docs/sim2real/training.md#demos).
    for arm_link in ("link5", "link6"):
        for hand_body in (ROOT_BODY, "th_base", "th_proximal", "th_medial"):
            if (arm_link, hand_body) != ("link6", ROOT_BODY):  # parent-child: filtered already
                mu.exclude(spec, arm_link, hand_body)
    if gravcomp:
        mu.set_gravcomp(hand_root)
    mu.add_home_key(spec, parts.finger_joints, base_qpos=HOME_ARM)
    return RobotHand(
        name="xarm6_allegro",
        spec=spec,
        fingers=parts.fingers,
        finger_joints=parts.finger_joints,
        finger_actuators=parts.finger_actuators,
        root_joints=arm.joints,
        root_actuators=arm.actuators,
        keypoints=parts.keypoints,
        mounting="arm",
        description="UFactory xArm6 with the Allegro hand v4 (right) on its flange",
        extra={
            "ee_site": EE_SITE,
            "flange_body": arm.flange_body,
            "arm_base_body": arm.base_body,
            "arm_joints": arm.joints,
            "source": "docs/robot_figures.md#xarm6: dex-hand-teleop xarm6.urdf, xarm6_allegro.urdf",
        },
    )

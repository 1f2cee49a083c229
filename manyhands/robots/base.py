"""What every robot hand provides: a model spec plus the metadata the pipeline needs.

Frame convention shared by every hand (so scenes, retargeting and the scripted
operator treat all hands alike): the hand's *root body* frame is the human wrist
frame of :mod:`manyhands.hand.skeleton` -- x distal (towards the fingers), y
towards the thumb (right hand), z out of the back of the hand. A scene places the
hand by setting that root body's pos/quat; the 6 root joints (3 slides, then 3
hinges about x, y, z) move the hand from there.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import mujoco
import numpy as np

from manyhands.errors import UserError
from manyhands.hand.skeleton import FINGERS, LANDMARK_NAMES
from manyhands.user_cache import route_mujoco_log

# Every model manyhands simulates is built from a RobotHand, so this is the one
# place that keeps MuJoCo's MUJOCO_LOG.TXT out of the user's working folder.
route_mujoco_log()

ROOT_BODY = "hand_root"
ROOT_JOINTS: tuple[str, ...] = ("root_tx", "root_ty", "root_tz", "root_rx", "root_ry", "root_rz")
PALM_SITE = "palm"

# Palm-velocity limits of the flying hands (the paper's code, docs/hands.md).
PALM_LINEAR_SPEED = 1.0  # m/s
PALM_ANGULAR_SPEED = 1.57  # rad/s


@dataclass(frozen=True)
class Keypoint:
    """A point on the robot tied to the human landmark it corresponds to."""

    site: str  # site name in the hand model
    landmark: str  # one of LANDMARK_NAMES ("palm" for the palm centre)

    def __post_init__(self) -> None:
        if self.landmark not in LANDMARK_NAMES and self.landmark != "palm":
            raise UserError(f"keypoint {self.site!r}: unknown landmark {self.landmark!r}")


@dataclass(frozen=True)
class Coupling:
    """A joint that follows another linearly: q_joint = multiplier * q_master + offset."""

    joint: str
    master: str
    multiplier: float = 1.0
    offset: float = 0.0


@dataclass
class RobotHand:
    """A hand ready to be put into a scene.

    ``spec`` holds the hand alone (no floor, no objects); names in it are unique
    and carry no prefix. Fingers are listed thumb first; a four-finger hand omits
    the little finger. ``finger_joints`` include coupled joints; only
    ``finger_actuators`` are commanded.
    """

    name: str
    spec: mujoco.MjSpec
    fingers: tuple[str, ...]
    finger_joints: tuple[tuple[str, ...], ...]
    finger_actuators: tuple[str, ...]
    root_joints: tuple[str, ...]
    root_actuators: tuple[str, ...]
    keypoints: tuple[Keypoint, ...]
    couplings: tuple[Coupling, ...] = ()
    mounting: Literal["flying", "arm"] = "flying"
    palm_site: str = PALM_SITE
    root_body: str = ROOT_BODY
    description: str = ""
    extra: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        unknown = [f for f in self.fingers if f not in FINGERS]
        if unknown:
            raise UserError(f"hand {self.name!r}: unknown finger names {unknown}")
        if len(self.finger_joints) != len(self.fingers):
            raise UserError(
                f"hand {self.name!r}: {len(self.fingers)} fingers but joints for "
                f"{len(self.finger_joints)}"
            )

    @property
    def dof_per_finger(self) -> list[int]:
        """Finger joints per finger, thumb first (coupled joints included)."""
        return [len(j) for j in self.finger_joints]

    @property
    def all_finger_joints(self) -> tuple[str, ...]:
        """Every finger joint, finger by finger."""
        return tuple(j for joints in self.finger_joints for j in joints)

    def info(self) -> dict:
        """JSON-ready summary (what ``manyhands hands info`` prints)."""
        return {
            "name": self.name,
            "description": self.description,
            "mounting": self.mounting,
            "fingers": list(self.fingers),
            "dof_per_finger": self.dof_per_finger,
            "n_joints": len(self.all_finger_joints),
            "n_actuators": len(self.finger_actuators),
            "finger_joints": [list(j) for j in self.finger_joints],
            "finger_actuators": list(self.finger_actuators),
            "root_joints": list(self.root_joints),
            "couplings": [c.__dict__ for c in self.couplings],
            "keypoints": [k.site for k in self.keypoints],
            "keypoint_landmarks": {k.site: k.landmark for k in self.keypoints},
        }

    def compile(self) -> mujoco.MjModel:
        """Compile the hand alone (on a copy, so the spec stays attachable)."""
        return self.spec.copy().compile()


def check_names(spec: mujoco.MjSpec, hand: str, kind: str, names) -> None:
    """Raise a ValueError naming every ``kind`` ('body', 'joint', 'site', 'actuator') missing from spec."""
    lookup = {"body": spec.body, "joint": spec.joint, "site": spec.site, "actuator": spec.actuator}[kind]
    missing = [n for n in names if lookup(n) is None]
    if missing:
        raise UserError(f"hand {hand!r}: the model has no {kind} named {', '.join(map(repr, missing))}")


def add_flying_root(
    spec: mujoco.MjSpec,
    kp_linear: float = 2000.0,
    kp_angular: float = 100.0,
    damping_ratio: float = 1.0,
) -> mujoco.MjsBody:
    """Add the 6-DoF root (3 slides, 3 hinges) with position actuators; returns the root body.

    The env drives these actuators with integrated palm velocities. The root body
    is the hand's wrist frame; build the hand under it. Damping comes from
    MuJoCo's ``dampratio`` (computed from the compiled inertia), so it suits any hand mass.
    """
    root = spec.worldbody.add_body(name=ROOT_BODY)
    axes = np.eye(3)
    for i, name in enumerate(ROOT_JOINTS):
        slide = i < 3
        root.add_joint(
            name=name,
            type=mujoco.mjtJoint.mjJNT_SLIDE if slide else mujoco.mjtJoint.mjJNT_HINGE,
            axis=axes[i % 3],
            armature=0.01 if slide else 0.001,
        )
        actuator = spec.add_actuator(name=f"{name}_act", target=name, trntype=mujoco.mjtTrn.mjTRN_JOINT)
        actuator.set_to_position(kp=kp_linear if slide else kp_angular, dampratio=damping_ratio)
    return root

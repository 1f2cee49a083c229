"""Adroit hand (DAPG's model, Kumar et al.) from the gymnasium-robotics assets, re-rooted as a flying hand.

Source: ``gymnasium_robotics/envs/assets/adroit_hand/adroit_relocate.xml`` and the
``adroit_model.xml`` / ``adroit_assets.xml`` it includes (meshes shipped with
gymnasium-robotics, Apache-2.0). We load the file with ``MjSpec.from_file``,
keep only the hand (the ``wrist`` body subtree: table, object, target, mocap
and forearm are dropped) and attach it under our 6-DoF root (the forearm's
ARTx..ARRz slides and hinges are replaced by ``root_tx``..``root_rz`` with
``<joint>_act`` position actuators). This goes through the same add-a-hand
machinery as any YAML hand (:mod:`manyhands.robots.from_yaml`).

What is kept: Adroit's 22 finger joints, its 22 finger actuators (position
servos kp = 1 with its joint damping 0.05, as DAPG trained them), its tendons
(joint-limit tendons and the J0/J1 couplings), contact pairs, touch sensors and
visual meshes. What changes: every finger actuator's ctrlrange is its joint
range (A_THJ4 was [-1, 1] for a +-1.047 rad joint), gravity compensation on the
hand bodies, our solver options, and the wrist joints WRJ1/WRJ0 become rigid by
default (the root already orients the wrist; ``keep_wrist=True`` keeps them and
their actuators, listed in ``extra['wrist_joints']``/``['wrist_actuators']``,
not commanded by the finger action).

Couplings: in Adroit every finger joint has its own actuator, but the distal
joint J0 of each finger is tied to J1 by a fixed tendon (``T_FFJ1c``:
0.00705 q0 - 0.00805 q1 in [-0.001, 0.001]), i.e. q0 = 1.1418 q1 within about
+-0.14 rad. We list that relation in :attr:`RobotHand.couplings` (the tendon
already enforces it, so no equality is added); retargeting then treats J0 as
following J1 and commands A_FFJ0 with the coupled value.

Frame: in Adroit's wrist/palm bodies z is distal, +x the thumb (index) side and
-y palmar (the touch pads lie at -y). Joints per finger, thumb to little:
5 (THJ4..0), 4 (FFJ3..0), 4 (MFJ3..0), 4 (RFJ3..0), 5 (LFJ4 metacarpal, LFJ3..0).

Keypoints: palm centre, the five ``S_<f>tip`` sites, and a site at the origin
of each medial link (PIP for fingers -> ``<finger>_pip``, thumb -> ``thumb_mcp``).
"""

from __future__ import annotations

from manyhands.robots import mjcf_utils as mu
from manyhands.robots.base import RobotHand
from manyhands.robots.from_yaml import (
    CouplingConfig,
    HandConfig,
    KeypointConfig,
    build_from_config,
)

NAME = "adroit"
MODEL_FILE = "adroit_hand/adroit_relocate.xml"
# T_FFJ1c: 0.00705 q0 = 0.00805 q1 (the same coefficients for every finger).
J0_PER_J1 = 0.00805 / 0.00705

_FINGERS = (
    ("thumb", ("THJ4", "THJ3", "THJ2", "THJ1", "THJ0")),
    ("index", ("FFJ3", "FFJ2", "FFJ1", "FFJ0")),
    ("middle", ("MFJ3", "MFJ2", "MFJ1", "MFJ0")),
    ("ring", ("RFJ3", "RFJ2", "RFJ1", "RFJ0")),
    ("little", ("LFJ4", "LFJ3", "LFJ2", "LFJ1", "LFJ0")),
)
_PREFIX = {"thumb": "th", "index": "ff", "middle": "mf", "ring": "rf", "little": "lf"}
WRIST_JOINTS = ("WRJ1", "WRJ0")


def adroit_config(keep_wrist: bool = False) -> HandConfig:
    """The add-a-hand description of Adroit (what a YAML would say)."""
    keypoints = []
    for finger, _ in _FINGERS:
        p = _PREFIX[finger]
        mid = "thumb_mcp" if finger == "thumb" else f"{finger}_pip"
        keypoints.append(KeypointConfig(landmark=mid, body=f"{p}middle", name=f"{p}_{mid.split('_')[1]}"))
        keypoints.append(KeypointConfig(landmark=f"{finger}_tip", site=f"S_{p}tip"))
    return HandConfig(
        name=NAME,
        model=mu.gymnasium_robotics_asset(MODEL_FILE),
        base_body="wrist",
        palm_body="palm",
        palm_pos=(0.011, 0.0, 0.038),  # centre of the palm box C_palm0
        distal=(0.0, 0.0, 1.0),
        thumb=(1.0, 0.0, 0.0),
        wrist_pos=(0.0, 0.0, 0.0),
        remove_joints=() if keep_wrist else WRIST_JOINTS,
        fingers=_FINGERS,
        keypoints=tuple(keypoints),
        couplings=tuple(
            CouplingConfig(f"{p.upper()}J0", f"{p.upper()}J1", J0_PER_J1, enforce=False)
            for p in ("ff", "mf", "rf", "lf")
        ),
        actuators=None,  # Adroit actuates every finger joint itself
        dof_per_finger=(5, 4, 4, 4, 5),
        description="Adroit hand (DAPG), 22 finger DoF, from gymnasium-robotics assets",
    )


def build_adroit(keep_wrist: bool = False, gravcomp: bool = True) -> RobotHand:
    """Flying Adroit hand: 6-DoF root plus Adroit's 22 finger joints and actuators."""
    hand = build_from_config(adroit_config(keep_wrist), gravcomp=gravcomp)
    hand.extra["wrist_joints"] = WRIST_JOINTS if keep_wrist else ()
    hand.extra["wrist_actuators"] = tuple(f"A_{j}" for j in WRIST_JOINTS) if keep_wrist else ()
    if keep_wrist:
        for joint in WRIST_JOINTS:  # the wrist actuators target the joint ranges too
            act = hand.spec.actuator(f"A_{joint}")
            act.ctrlrange = list(hand.spec.joint(joint).range)
    return hand

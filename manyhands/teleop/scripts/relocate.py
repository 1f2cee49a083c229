"""Relocate: a side-approach power grasp, lift, and a carry closed loop on the object.

The operator turns the hand into a handshake posture (fingers forward, palm
facing sideways, thumb up) while reaching, opposes the thumb (decisive in the
feasibility run, docs/feasibility.md#findings), comes in along the palm normal until the object sits just off the
palm at the proximal phalanges, closes the fingers (knuckles fully, the
distal joints less, so the fingers wrap rather than squeeze the object out
towards the wrist), lifts, turns the palm up a little, and carries the object
to the target while watching it (the wrist goal is corrected by where the
object actually sits in the hand, so slip in the grasp does not matter).

Box-shaped objects (potted meat can, mustard bottle) are grasped across their
thin side, palm on a narrow face: the hand's yaw follows the box's yaw (modulo
its half-turn symmetry, the option nearer the handshake posture).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from manyhands.sim.objects import OBJECTS
from manyhands.teleop.scripts.base import SmoothScript, blend_pose, rot_x, rot_z, wrist_pose_actual
from manyhands.teleop.scripts.synergies import power_grasp, power_preshape

PALM_HALF_THICKNESS = 0.011


@dataclass(frozen=True)
class GraspParams:
    """Where an object sits in the hand at grasp time (wrist frame), per object."""

    distal: float = 0.070  # object centre distal of the wrist (m)
    gap: float = 0.004  # object surface off the palm surface (m)
    wrist_height: float = 0.065  # wrist above the table at the grasp (m)
    box: bool = False  # a box: the palm goes on a narrow face


GRASPS: dict[str, GraspParams] = {
    "tomato_soup_can": GraspParams(),
    "potted_meat_can": GraspParams(box=True),
    # The bottle is held nearer the palm's heel (less distal), so the knuckles can curl
    # past its far face and the thumb meets it squarely.
    "mustard_bottle": GraspParams(box=True, distal=0.062, gap=0.002, wrist_height=0.08),
}

BOX_ASPECT = 1.3  # a footprint this much longer than wide is grasped like a box, across its thin side


def default_grasp(size: tuple[float, float, float]) -> GraspParams:
    """The grasp of an object with no entry in :data:`GRASPS`: the soup can's, across the thin side if box-like."""
    long, short = max(size[0], size[1]), min(size[0], size[1])
    return GraspParams(box=long >= BOX_ASPECT * short)


# Phase timing (s): minimum durations; reach and approach also wait for the wrist to arrive.
T_REACH = 1.0
T_APPROACH = 0.75
T_CLOSE = 0.6
T_LIFT = 0.25
STANDOFF = 0.07  # approach start, this far (plus half the object's depth) out along the palm normal (m)
RAISE = 0.05  # reach to a point this far above the standoff first (m)
LIFT = 0.10  # straight up after closing (m)
CARRY_SUPINATION = 0.6  # rad: the palm turned up while carrying, so the object rests in the fingers
CARRY_SPEED = 0.3  # m/s
CARRY_ACCEL = 1.5  # m/s^2
CARRY_ANGULAR_SPEED = 1.0  # rad/s


def handshake_rotation(yaw: float) -> np.ndarray:
    """Wrist rotation of the handshake posture turned by ``yaw`` about world z.

    At yaw 0: fingers +x, thumb up (+z), palm facing +y.
    """
    return rot_z(yaw) @ rot_x(0.5 * math.pi)


class RelocateScript(SmoothScript):
    """Reach, oppose the thumb, approach from the side, close, lift, carry to the target."""

    duration = 6.0

    def __init__(self, shape, object_name: str | None = None) -> None:
        super().__init__(shape)
        self.object_name = object_name

    def setup(self, env, rng: np.random.Generator) -> None:
        """Choose the grasp from the object's pose; sample human variation in timing."""
        name = self.object_name or getattr(env, "object_name", "tomato_soup_can")
        # An object added from a mesh is known to the env only; it is held like the built-in of its shape.
        self.info = OBJECTS.get(name) or env.object_info
        self.params = GRASPS.get(name) or default_grasp(self.info.size)
        self.rest_z = float(env.object_pose()[0][2])
        self._advance("reach", 0.0)
        # Human variation: a slower or quicker reach, a slightly different lift.
        self.time_scale = float(rng.uniform(0.9, 1.15))
        self.lift = LIFT + float(rng.uniform(-0.01, 0.02))
        self.obj_in_hand: np.ndarray | None = None
        self.grasp_rot = self._grasp_rotation(env)

    # ------------------------------------------------------------------ planning
    def _object_yaw(self, env) -> float:
        quat = env.object_pose()[1]
        w, x, y, z = quat
        # The object's x axis in the world, projected on the table.
        ax = 1.0 - 2.0 * (y * y + z * z)
        ay = 2.0 * (x * y + w * z)
        return math.atan2(ay, ax)

    def _grasp_rotation(self, env) -> np.ndarray:
        if not self.params.box:
            return handshake_rotation(0.0)
        # The palm normal (+y at yaw 0) goes along the box's long horizontal axis (its x).
        yaw = self._object_yaw(env) - 0.5 * math.pi
        yaw = (yaw + 0.5 * math.pi) % math.pi - 0.5 * math.pi  # the half-turn nearer the handshake
        return handshake_rotation(yaw)

    def _depth(self) -> float:
        """Object extent along the palm normal."""
        return float(self.info.size[0])

    def grasp_pose(self, env) -> tuple[np.ndarray, np.ndarray]:
        """Wrist goal that puts the object where the hand closes on it."""
        rot = self.grasp_rot
        obj = env.object_pose()[0]
        p = self.params
        local = np.array([p.distal, 0.0, -(PALM_HALF_THICKNESS + p.gap + 0.5 * self._depth())])
        pos = obj - rot @ local
        pos[2] = p.wrist_height
        return pos, rot

    def _advance(self, phase: str, t: float) -> None:
        self.phase, self.phase_start = phase, t
        self.watch_offset = phase in ("reach", "descend", "approach")

    # ------------------------------------------------------------------ motion
    def goal(self, env, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Per-phase wrist and finger goals."""
        s = self.time_scale
        elapsed = t - self.phase_start
        wrist = self._wrist
        if self.phase in ("reach", "descend"):
            grasp_pos, rot = self.grasp_pose(env)  # watching the object until the approach
            normal = rot[:, 2]  # dorsal: the standoff lies behind the back of the hand
            # Far enough out that the opposed thumb (it reaches ~0.11 m palmar) clears the object.
            standoff = grasp_pos + (STANDOFF + 0.5 * self._depth()) * normal
            if self.phase == "reach":
                # Come down beside the object from above its top: the little finger hangs below the wrist.
                goal = standoff.copy()
                goal[2] = max(standoff[2] + RAISE, self.rest_z + 0.5 * self.info.size[2] + 0.09)
                if elapsed > T_REACH * s and np.linalg.norm(wrist.pos - goal) < 0.02:
                    self._advance("descend", t)
            else:
                goal = standoff
                if np.linalg.norm(wrist.pos - goal) < 0.01:
                    self._advance("approach", t)
                    # Committed to the grasp seen now: a person does not chase an object
                    # their hand nudges, they close on it.
                    self.approach_goal = self.grasp_pose(env)
            # Thumb opposition is in place before the hand comes near the object.
            return goal, rot, power_preshape()
        if self.phase == "approach":
            grasp_pos, rot = self.approach_goal
            arrived = np.linalg.norm(wrist.pos - grasp_pos) < 0.006
            if elapsed > T_APPROACH * s and (arrived or elapsed > 1.6 * T_APPROACH * s):
                self._advance("close", t)
                self.hold_pos, self.hold_rot = wrist.pos.copy(), wrist.rot.copy()
            return grasp_pos, rot, power_preshape()
        if self.phase == "close":
            if elapsed > T_CLOSE * s:
                self._advance("lift", t)
            pose = blend_pose(power_preshape(), power_grasp(), elapsed / (0.7 * T_CLOSE * s))
            return self.hold_pos, self.hold_rot, pose
        if self.phase == "lift":
            if elapsed > T_LIFT * s:
                self._advance("carry", t)
                self.carry_rot = self.hold_rot @ rot_x(CARRY_SUPINATION)
                # Carrying a held object a person moves more gently.
                wrist.max_speed, wrist.max_accel = CARRY_SPEED, CARRY_ACCEL
                wrist.max_angular_speed = CARRY_ANGULAR_SPEED
                self._update_obj_in_hand(env)
            return self.hold_pos + np.array([0.0, 0.0, self.lift]), self.hold_rot, power_grasp()
        # carry: put the object, where it actually sits in the hand, on the target.
        self._update_obj_in_hand(env)
        target = np.asarray(env.target_pos, dtype=float)
        goal = target - self.carry_rot @ self.obj_in_hand
        return goal, self.carry_rot, power_grasp()

    def _update_obj_in_hand(self, env) -> None:
        wpos, wrot = wrist_pose_actual(env)
        local = wrot.T @ (env.object_pose()[0] - wpos)
        # A human's estimate settles; smooth it so a wobble does not shake the arm.
        self.obj_in_hand = local if self.obj_in_hand is None else 0.8 * self.obj_in_hand + 0.2 * local

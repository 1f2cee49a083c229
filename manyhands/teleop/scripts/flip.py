"""Flip mug: two fingers into the mug's mouth, palm up, and tip it up about its bottom edge.

The mug lies on its side with its mouth facing sideways. The operator comes
round to the mouth, palm up, index and middle fingers straight (ring and
little curled out of the way), slides the two fingers into the mouth, then
raises them along an arc about the mug's lowest bottom edge: the fingers lift
the inner wall, the mug pivots on the table towards standing on its bottom,
about where it lay (for a mug as tall as it is wide the centre barely moves).
Once it is well past its balance point the operator lets go (pulls the fingers
back out of the mouth) and the mug drops onto its bottom by itself. The arc is
closed loop on the mug's measured tilt (the wrist leads it only a little), so a
mug that lags is waited for, not dragged.
"""

from __future__ import annotations

import math

import numpy as np

from manyhands.hand.kinematics import forward_kinematics
from manyhands.sim.objects import MUG_HEIGHT, MUG_RADIUS
from manyhands.teleop.scripts.base import SmoothScript, matrix_from_rotvec, rot_x, rot_z
from manyhands.teleop.scripts.synergies import flat

UP = np.array([0.0, 0.0, 1.0])
# Fingertips this far inside the rim (m): shallow, so the fingers lift the rim and
# cannot wedge in the mouth and carry the whole mug.
INSERT_DEPTH = 0.015
FINGER_LIFT = 0.020  # fingers this far above the mug's axis inside the mouth (m)
PRESS = 0.008  # while tipping, the fingers pushed this much further up into the inner wall (m)
STANDOFF = 0.05  # fingertips this far out of the mouth before sliding in (m)
ABOVE = 0.11  # travel round the mug this high above the table (m)
T_TURN = 0.9  # s to turn the hand palm up (fingers kept horizontal)
TILT_LEAD = 0.12  # rad the wrist may lead the mug's measured tilt
TIP_RATE = 1.2  # rad/s of the tipping arc (faster flings the mug past upright)
SLOW_FROM = 0.6  # rad of tilt after which the arc slows (the mug is past its balance point)
SLOW_FACTOR = 0.5
TIP_RAMP = 0.4  # s over which the tipping rate ramps up
WITHDRAW = 0.08  # fingers pulled out of the mouth this far (m)
RELEASE_TILT = math.radians(60.0)  # let go once the mug is this far up
T_REACH = 0.8


def finger_pose() -> np.ndarray:
    """Index and middle straight and together, ring and little curled, thumb along the palm."""
    pose = flat()
    pose[3] = [-0.12, 0.1, 0.0]  # index adducted towards the middle finger
    pose[4:6, 1] = [0.05, 0.0]
    pose[6] = [0.0, 0.1, 0.0]
    pose[9:15] = [[0.0, 1.5, 0.0], [0.0, 1.8, 0.0], [0.0, 1.2, 0.0]] * 2
    pose[0] = [0.3, 0.2, 0.0]
    return pose


class FlipScript(SmoothScript):
    """Reach round to the mouth, insert two fingers palm up, tip the mug up, let go."""

    duration = 4.0

    def setup(self, env, rng: np.random.Generator) -> None:
        """Plan the insertion from the mug's pose at reset."""
        self.pose = finger_pose()
        kp = forward_kinematics(self.skeleton, self.pose)
        # The point between the index and middle fingertips, in the wrist frame.
        self.tip = 0.5 * (kp[8] + kp[12])
        self.time_scale = float(rng.uniform(0.9, 1.15))
        self._advance("reach", 0.0)

    def _mug(self, env) -> tuple[np.ndarray, np.ndarray]:
        body = env.object_body_id
        return env.data.xpos[body].copy(), env.data.xmat[body].reshape(3, 3).copy()

    def _insert_pose(self, env, out: float) -> tuple[np.ndarray, np.ndarray]:
        """Wrist pose with the fingertips ``out`` m outside the rim (negative: inside), palm up."""
        centre, rot = self._mug(env)
        axis = rot[:, 2].copy()
        axis[2] = 0.0
        axis /= np.linalg.norm(axis)
        # Palm up, fingers pointing into the mouth (-axis): z_w down, x_w = -axis.
        x = -axis
        z = -UP
        wrist_rot = np.column_stack([x, np.cross(z, x), z])
        rim = centre + axis * (0.5 * MUG_HEIGHT)
        tip_goal = rim + axis * out + UP * FINGER_LIFT
        return tip_goal - wrist_rot @ self.tip, wrist_rot

    def _pivot(self, env) -> tuple[np.ndarray, np.ndarray]:
        """The mug's lowest bottom-edge point and the axis it tips up about."""
        centre, rot = self._mug(env)
        axis = rot[:, 2]
        bottom = centre - axis * (0.5 * MUG_HEIGHT)
        down = -(UP - axis * float(axis @ UP))
        norm = float(np.linalg.norm(down))
        edge = bottom + (down / norm) * MUG_RADIUS if norm > 1e-6 else bottom
        k = np.cross(axis, UP)
        kn = float(np.linalg.norm(k))
        return edge, (k / kn if kn > 1e-6 else np.zeros(3))

    def _advance(self, phase: str, t: float) -> None:
        self.phase, self.phase_start = phase, t
        self.watch_offset = phase in ("reach", "descend", "insert")

    def goal(self, env, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Per-phase wrist and finger goals from the live mug pose."""
        s = self.time_scale
        elapsed = t - self.phase_start
        wrist = self._wrist
        if self.phase in ("reach", "descend"):
            pos, rot = self._insert_pose(env, STANDOFF)
            if self.phase == "reach":
                goal = pos.copy()
                goal[2] = max(goal[2], ABOVE)
                # Turn palm up by a yaw and a roll about the fingers, so they stay horizontal
                # and never sweep down into the table or the mug.
                yaw = math.atan2(rot[1, 0], rot[0, 0])
                u = min(elapsed / (T_TURN * s), 1.0)
                rot = rot_z(yaw * u) @ rot_x(math.pi * u)
                if elapsed > T_REACH * s and np.linalg.norm(wrist.pos - goal) < 0.015:
                    self._advance("descend", t)
            else:
                goal = pos
                if np.linalg.norm(wrist.pos - goal) < 0.008:
                    self._advance("insert", t)
            return goal, rot, self.pose
        if self.phase == "insert":
            pos, rot = self._insert_pose(env, -INSERT_DEPTH)
            if np.linalg.norm(wrist.pos - pos) < 0.005 and elapsed > 0.25:
                self._advance("tip", t)
                self.edge, self.k = self._pivot(env)
                self.edge[2] = 0.0  # the edge rests on the table top
                self.tip_from, self.tip_rot = pos.copy(), rot.copy()
                self.alpha = 0.0
            return pos, rot, self.pose
        _, mrot = self._mug(env)
        cos_axis = float(mrot[2, 2])
        if self.phase == "tip":
            # Past RELEASE_TILT the mug's weight is well over its bottom edge: let go and
            # it settles upright by itself (fingers held in the mouth would hold it tilted).
            if cos_axis > math.sin(RELEASE_TILT) or (self.alpha >= 0.5 * math.pi and elapsed > 1.2):
                self._advance("withdraw", t)
                self.withdraw_from = wrist.pos.copy()
                self.withdraw_rot = wrist.rot.copy()
            # Tip the whole start configuration (mug + fingers in its mouth) about the
            # fixed bottom edge on the table: the arc the mug makes when it pivots. The
            # commanded angle runs ahead of the mug's measured tilt by at most TILT_LEAD,
            # so a mug that lags (slips, hangs) is waited for rather than dragged along.
            tilt = math.asin(max(-1.0, min(1.0, cos_axis)))
            dt = t - self._t  # goal() runs before the base class records t
            # Slow down for the last part, where the mug comes onto its bottom and must not topple on.
            rate = TIP_RATE if self.alpha < SLOW_FROM else SLOW_FACTOR * TIP_RATE
            # Start gently: a sudden lift flicks the light mug off the table instead of pivoting it.
            rate *= min(1.0, 0.2 + elapsed / TIP_RAMP)
            # Never back down: a mug that falls back is lifted again from where the hand is.
            self.alpha = max(self.alpha, min(self.alpha + rate * dt, tilt + TILT_LEAD, 0.5 * math.pi))
            turn = matrix_from_rotvec(self.k * self.alpha)
            press = UP * PRESS * min(1.0, self.alpha / 0.2)
            pos = self.edge + turn @ (self.tip_from + press - self.edge)
            return pos, turn @ self.tip_rot, self.pose
        # withdraw: fingers back out of the mouth along themselves, then up, slowly.
        u = min(elapsed / 0.6, 1.0)
        back = -self.withdraw_rot[:, 0] * (WITHDRAW * u) + UP * (0.3 * WITHDRAW * u)
        return self.withdraw_from + back, self.withdraw_rot, self.pose

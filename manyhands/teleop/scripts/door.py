"""Open door: hook the lever overhand, turn it down past the latch, pull the door open along its arc.

The operator reaches palm down with the fingers already bent at the middle
joints (a hook), lowers the hand so the fingers drop behind the lever and the
palm rests on it, closes the hook under the lever, then turns the lever down
with the hand (a rotation about the handle axis) until the latch is free, and
pulls: the wrist follows the door's arc about its hinge, leading the measured
hinge angle, turning with the door. Every goal is recomputed from the live
handle pose and door angle, so it is closed loop on the scene.
"""

from __future__ import annotations

import math

import numpy as np

from manyhands.hand.kinematics import forward_kinematics
from manyhands.hand.skeleton import N_JOINTS
from manyhands.sim.objects import DOOR
from manyhands.teleop.scripts.base import SmoothScript, matrix_from_rotvec
from manyhands.teleop.scripts.synergies import flat

# Hook shape while reaching: fingers straight at the knuckles, bent at PIP / DIP.
HOOK_OPEN = np.array([0.0, 1.45, 0.5])
# Hook closed under the lever.
HOOK_CLOSED = np.array([0.35, 1.75, 1.2])
LEVER_PAST_MCP = 0.022  # lever centre distal of the knuckles (m)
LEVER_BELOW_PALM = 0.024  # lever centre below the wrist plane (finger capsule radius + lever radius + gap)
ABOVE = 0.07  # reach to this far above the lever first (m)
TURN_ANGLE = 0.75  # handle angle the operator turns to (rad), past the unlock angle (~0.4)
PULL_LEAD = 0.35  # the wrist leads the measured hinge angle by this much (rad)
OPEN_GOAL = math.radians(80.0)  # pull until the door is this far open
T_REACH = 0.9
T_HOOK = 0.4


def _rotate_about(point: np.ndarray, anchor: np.ndarray, rot: np.ndarray) -> np.ndarray:
    """Rotate a point about a line through ``anchor`` (rotation ``rot``)."""
    return anchor + rot @ (point - anchor)


class DoorScript(SmoothScript):
    """Reach, hook the lever, turn it down, pull the door past 60 degrees."""

    duration = 5.0

    def wrist_params(self) -> dict:
        """A door pull is a firm, slower arm motion."""
        return {"max_speed": 0.4}

    def setup(self, env, rng: np.random.Generator) -> None:
        """Find the handle and hinge, plan the hook relative to the handle body."""
        m = env.model
        self._handle_body = m.body("door_handle").id
        self._grip_site = m.site("door_handle_grip").id
        self._hinge = m.joint("door_hinge").id
        self._handle_joint = m.joint("door_handle_hinge").id
        self.unlock = float(getattr(env, "unlock_angle", DOOR.unlock_angle))
        self.turn_angle = max(TURN_ANGLE + float(rng.uniform(-0.05, 0.1)), self.unlock + 0.25)
        self.time_scale = float(rng.uniform(0.9, 1.15))
        # Where the knuckles are for this operator: the lever goes just past them.
        kp = forward_kinematics(self.skeleton, np.zeros((N_JOINTS, 3)))
        knuckle_x = float(np.mean(kp[[5, 9, 13], 0]))
        knuckle_y = float(np.mean(kp[[5, 9, 13, 17], 1]))
        d = env.data
        h_pos = d.xpos[self._handle_body].copy()
        h_rot = d.xmat[self._handle_body].reshape(3, 3).copy()
        grip = d.site_xpos[self._grip_site].copy()
        # Palm down, fingers towards the door (world +x): the start orientation.
        wrist_rot = np.eye(3)
        lever_in_wrist = np.array([knuckle_x + LEVER_PAST_MCP, knuckle_y, -LEVER_BELOW_PALM])
        wrist_pos = grip - wrist_rot @ lever_in_wrist
        # The hook as a pose relative to the handle body (it turns and swings with it).
        self.rel_rot = h_rot.T @ wrist_rot
        self.rel_pos = h_rot.T @ (wrist_pos - h_pos)
        self._advance("reach", 0.0)

    def _angles(self, env) -> tuple[float, float]:
        d = env.data
        return float(d.qpos[env.model.jnt_qposadr[self._hinge]]), float(
            d.qpos[env.model.jnt_qposadr[self._handle_joint]]
        )

    def _hook_pose(self, env, handle_delta: float, door_delta: float) -> tuple[np.ndarray, np.ndarray]:
        """Wrist pose on the lever turned ``handle_delta`` further and the door swung ``door_delta`` further."""
        d = env.data
        h_pos = d.xpos[self._handle_body].copy()
        h_rot = d.xmat[self._handle_body].reshape(3, 3).copy()
        # Turn about the handle joint (at the handle body origin, local axis -x).
        h_rot = h_rot @ matrix_from_rotvec(np.array([-1.0, 0.0, 0.0]) * handle_delta)
        pos = h_pos + h_rot @ self.rel_pos
        rot = h_rot @ self.rel_rot
        if door_delta != 0.0:
            swing = matrix_from_rotvec(d.xaxis[self._hinge] * door_delta)
            anchor = d.xanchor[self._hinge].copy()
            pos = _rotate_about(pos, anchor, swing)
            rot = swing @ rot
        return pos, rot

    def _hook(self, u: float) -> np.ndarray:
        pose = flat()
        pose[3:, 1] = np.tile((1.0 - u) * HOOK_OPEN + u * HOOK_CLOSED, 4)
        # Thumb tucked palmar under the lever's near side.
        pose[0] = [0.9 * u + 0.3, 0.3, 0.3]
        return pose

    def _advance(self, phase: str, t: float) -> None:
        self.phase, self.phase_start = phase, t
        self.watch_offset = phase in ("reach", "descend")

    def goal(self, env, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Per-phase wrist and finger goals, from the live handle pose and door angles."""
        s = self.time_scale
        elapsed = t - self.phase_start
        door, handle = self._angles(env)
        wrist = self._wrist
        if self.phase in ("reach", "descend"):
            pos, rot = self._hook_pose(env, 0.0, 0.0)
            if self.phase == "reach":
                goal = pos + np.array([0.0, 0.0, ABOVE])
                if elapsed > T_REACH * s and np.linalg.norm(wrist.pos - goal) < 0.01:
                    self._advance("descend", t)
            else:
                goal = pos
                # On the lever (or near it for a while: a shaky hand still hooks it).
                gap = float(np.linalg.norm(wrist.pos - goal))
                if gap < 0.005 or (elapsed > 0.5 * s and gap < 0.015) or handle > 0.1:
                    self._advance("hook", t)
            return goal, rot, self._hook(0.0)
        if self.phase == "hook":
            if elapsed > T_HOOK * s:
                self._advance("turn", t)
            pos, rot = self._hook_pose(env, 0.0, 0.0)
            return pos, rot, self._hook(min(elapsed / (0.8 * T_HOOK * s), 1.0))
        if self.phase == "turn":
            # Lead the lever towards the turn angle; the latch frees once past unlock.
            if handle > self.unlock + 0.1 and elapsed > 0.2:
                self._advance("pull", t)
            pos, rot = self._hook_pose(env, min(self.turn_angle - handle, 0.4), 0.0)
            return pos, rot, self._hook(1.0)
        # pull: keep the lever down until the bolt is past the strike, follow the arc.
        keep_turned = self.turn_angle - handle if door < 0.15 else 0.0
        lead = min(PULL_LEAD, max(OPEN_GOAL - door, 0.0))
        pos, rot = self._hook_pose(env, keep_turned, lead)
        return pos, rot, self._hook(1.0)

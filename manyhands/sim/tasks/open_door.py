"""Open door: turn the handle to unlock the latch, then pull the door open."""

from __future__ import annotations

import math

import mujoco
import numpy as np

from manyhands.robots.base import RobotHand
from manyhands.sim.env import ManyHandsEnv
from manyhands.sim.objects import DOOR, add_door

DOOR_POS = (0.22, 0.0, 0.0)  # nominal door frame position, world (m)
DOOR_XY_RANGE = 0.05  # door xy ~ nominal + U(-0.05, 0.05) m
SUCCESS_ANGLE = math.radians(60.0)  # hinge angle for success
UNLATCHED_ANGLE = 0.08  # rad of hinge opening after which the bolt is past the strike


# -- reward terms, echoed in info["reward_<name>"]
def reach_term(palm_handle_dist: float) -> float:
    """-0.1 x palm-handle distance (capped at 0.5 m): approach the handle (DAPG's sign)."""
    return -0.1 * min(palm_handle_dist, 0.5)


def contact_term(in_contact: bool) -> float:
    """+0.1 while the hand touches the handle."""
    return 0.1 if in_contact else 0.0


def handle_term(handle_angle: float) -> float:
    """+0.5 x handle angle (rad): turn the handle."""
    return 0.5 * handle_angle


def open_term(unlocked: bool, door_angle: float) -> float:
    """Once unlocked: +0.5 + 5 x hinge angle (rad): pull the door open."""
    return 0.5 + 5.0 * door_angle if unlocked else 0.0


class OpenDoorEnv(ManyHandsEnv):
    """Open a latched door (``manyhands/OpenDoor-v0``).

    A door (0.40 x 0.45 m, 2 kg) stands in a frame on the table, its lever handle
    towards the operator. The latch is contact physics: a bolt turning with the
    handle sits behind a strike plate on the frame, so the hinge (range
    [0, pi/2]) only moves once the handle is turned down past
    :attr:`~manyhands.sim.objects.DoorGeometry.unlock_angle` (about 0.41 rad of
    its 1.0 rad travel); a spring turns the handle back when released.

    ## Action space
    ``Box(-1, 1, (6 + n_a,), float32)``, as :class:`~manyhands.sim.env.ManyHandsEnv`.

    ## Observation space
    ``Box(low, high, (n_j + 18,), float32)``: the shared part (the "object" is the
    handle: its body position and quaternion), then

    | index | meaning | unit | joint |
    |---|---|---|---|
    | -2 | door hinge angle | rad | ``door_hinge`` |
    | -1 | handle angle | rad | ``door_handle_hinge`` |

    ## Rewards
    ``"dense"``: :func:`reach_term` + :func:`contact_term` + :func:`handle_term`
    + :func:`open_term` (the DAPG door shaping), each in ``info["reward_<name>"]``.
    ``"sparse"``: 1 while successful, else 0.

    ## Success and stages
    ``info["success"]``: hinge angle above 60 degrees. ``stage1``: the door is
    unlocked (handle past the unlock angle, or the door already open past the
    latch); ``stage2``: success.

    ## Start state
    The hand palm down, fingers towards the door (wrist at (-0.15, 0, 0.24) m);
    the door frame at (0.22, 0, 0) + U(-0.05, 0.05) m in x and y, door closed,
    handle at rest.

    ## Episode end
    Truncated after 250 steps (control period 5 x 4 ms = 20 ms) or on instability.

    ## Arguments
    Only the shared ones, see :class:`~manyhands.sim.env.ManyHandsEnv`.

    ## Version history
    * v0: first release.
    """

    task_name = "open_door"
    timestep = 0.004
    n_substeps = 5
    horizon = 250
    wrist_pos = (-0.15, 0.0, 0.24)

    def __init__(self, hand: str | RobotHand = "customized", **kwargs) -> None:
        super().__init__(hand, **kwargs)

    def _build_task(self, spec: mujoco.MjSpec) -> None:
        frame = add_door(spec)
        frame.pos = DOOR_POS
        frame.quat = [0.0, 0.0, 0.0, 1.0]  # the frame's +x (opening side) faces the operator (-x)
        self._object_body = "door_handle"
        self._contact_body = "door_handle"

    def _init_task(self) -> None:
        m = self.model
        self._door_mocap = int(m.body_mocapid[m.body("door_frame").id])
        self._hinge_qpos = int(m.jnt_qposadr[m.joint("door_hinge").id])
        self._handle_qpos = int(m.jnt_qposadr[m.joint("door_handle_hinge").id])
        self._grip_site = m.site("door_handle_grip").id
        self.unlock_angle = DOOR.unlock_angle

    def _object_body_ids(self) -> list[int]:
        return [self.model.body("door").id, self.model.body("door_handle").id]

    def _reset_task(self) -> None:
        shift = self.np_random.uniform(-DOOR_XY_RANGE, DOOR_XY_RANGE, 2)
        self.data.mocap_pos[self._door_mocap] = np.asarray(DOOR_POS) + np.r_[shift, 0.0]

    def _task_obs_parts(self) -> list[tuple[str, np.ndarray, np.ndarray]]:
        # The joint ranges, with the slack of soft limits.
        return [("door_angle", np.array([-0.1]), np.array([0.5 * math.pi + 0.1])),
                ("handle_angle", np.array([-0.1]), np.array([DOOR.handle_range + 0.1]))]

    def _fill_task_obs(self, obs: np.ndarray) -> None:
        obs[self._layout["door_angle"]] = self.data.qpos[self._hinge_qpos]
        obs[self._layout["handle_angle"]] = self.data.qpos[self._handle_qpos]

    def door_angles(self) -> tuple[float, float]:
        """Hinge and handle angles (rad)."""
        return float(self.data.qpos[self._hinge_qpos]), float(self.data.qpos[self._handle_qpos])

    def _evaluate(self) -> tuple[dict[str, float], bool, bool, bool]:
        d = self.data
        door = float(d.qpos[self._hinge_qpos])
        handle = float(d.qpos[self._handle_qpos])
        unlocked = handle >= self.unlock_angle or door > UNLATCHED_ANGLE
        contact = d.sensordata[self._contact_sensor] > 0
        terms = {
            "reach": reach_term(math.dist(d.site_xpos[self.palm_site_id].tolist(), d.site_xpos[self._grip_site].tolist())),
            "contact": contact_term(contact),
            "handle": handle_term(handle),
            "open": open_term(unlocked, door),
        }
        success = door > SUCCESS_ANGLE
        return terms, success, unlocked, success

"""Live teleoperation of a specified (manufactured) hand: online retargeting of the tracked hand.

The paper's baseline in its operator study: the operator's hand drives an
Allegro, SVH or Adroit through per-frame retargeting. The tracked human pose
(denoised by the pose fit) gives the 21 keypoints; :class:`OnlineRetargeter`
turns them into the robot's finger joints; those become actuator targets
(a joint actuator's target is its joint, a tendon actuator's its tendon length).
"""

from __future__ import annotations

import mujoco
import numpy as np

from manyhands.hand.kinematics import forward_kinematics
from manyhands.hand.shape import RestSkeleton
from manyhands.perception.types import HandState


class SpecifiedHandDriver:
    """Human hand state -> finger actuator targets of the env's (non-customized) hand."""

    def __init__(self, env, skeleton: RestSkeleton, mode: str = "position"):
        from manyhands.retarget.online import OnlineRetargeter

        self.env = env
        self.skeleton = skeleton
        self.retargeter = OnlineRetargeter(env.hand, mode=mode)
        model = env.model
        self._scratch = mujoco.MjData(model)
        self._qpos_ids = np.array([model.jnt_qposadr[model.joint(n).id] for n in env.hand.all_finger_joints])
        self._act_ids = np.array([model.actuator(a).id for a in env.hand.finger_actuators])
        self.last_ms = 0.0

    def reset(self) -> None:
        """Forget the warm start (a new episode)."""
        self.retargeter.reset()

    def finger_targets(self, state: HandState) -> np.ndarray:
        """Actuator targets (one per finger actuator) for a tracked hand state."""
        keypoints = forward_kinematics(self.skeleton, state.pose)
        q = self.retargeter.retarget(keypoints)
        self.last_ms = self.retargeter.last.ms if self.retargeter.last is not None else 0.0
        data = self._scratch
        data.qpos[:] = self.env.data.qpos
        data.qpos[self._qpos_ids] = q
        mujoco.mj_fwdPosition(self.env.model, data)  # fills actuator_length from the joints
        return data.actuator_length[self._act_ids].copy()

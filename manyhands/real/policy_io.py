"""Between a trained policy and a real robot: observations from joint state, actions to joint targets.

:class:`PolicyIO` holds a kinematic mirror of the task env's model (its own ``MjData``;
the env's model is only read) and builds the env's observation, in the env's own
layout (``observation_layout``), from what the real setup measures:

* ``robot_qpos``: the arm's joints, then every finger joint in ``hand.all_finger_joints``
  order (the Allegro's CAN order is mapped by joint name);
* ``palm_pos`` / ``palm_vel``: the palm site by forward kinematics of the measured
  joints, its twist as the env computes it (palm Jacobian over the arm DoFs times the
  arm's joint velocities);
* ``object_pos`` / ``object_quat``: the pose estimated once at the start of the
  episode and held (the env's ``fixed_object_pose``), w >= 0;
* the task part: Relocate's ``target_pos``.

Actions go the other way with the env's own :class:`~manyhands.sim.action_codec.ActionCodec`:
the palm twist through its damped least squares on the palm Jacobian at the measured
joints, added to the last arm target (the env adds it to its root targets, ``ctrl``);
the finger entries to finger targets, reordered to CAN order.
"""

from __future__ import annotations

import mujoco
import numpy as np

from manyhands.errors import UserError
from manyhands.real.allegro_can import JOINT_NAMES
from manyhands.real.robot import JointState
from manyhands.sim.action_codec import ActionCodec
from manyhands.sim.controllers import PalmVelocityController

SUPPORTED_TAIL = {"target_pos"}  # task observation parts this module can fill


class PolicyIO:
    """Observation builder and action decoder of one raw task env with the xarm6_allegro."""

    def __init__(self, env) -> None:
        raw = env.unwrapped
        self.env = raw
        hand = raw.hand
        if hand.mounting != "arm" or len(hand.root_joints) != 6:
            raise UserError(f"deploy drives the xarm6_allegro; the run's hand is {hand.name!r}")
        self.layout = raw.observation_layout
        tail = set(self.layout) - {"robot_qpos", "palm_pos", "palm_vel", "object_pos", "object_quat"}
        if tail - SUPPORTED_TAIL:
            raise UserError(f"deploy cannot build the observation part(s) {', '.join(sorted(tail - SUPPORTED_TAIL))} "
                            "of this task (only Relocate's target is known)")
        self.n_obs = raw.observation_space.shape[0]
        self.codec = ActionCodec.from_env(raw)
        m = self.model = raw.model
        self.data = mujoco.MjData(m)
        finger_names = list(hand.all_finger_joints)
        missing = [n for n in JOINT_NAMES if n not in finger_names]
        if missing or len(finger_names) != len(JOINT_NAMES):
            raise UserError(f"hand {hand.name!r} does not have the Allegro's joints {', '.join(missing)}")
        # obs finger k <- CAN index can_of_obs[k]
        self.can_of_obs = np.array([JOINT_NAMES.index(n) for n in finger_names])
        act_joints = [m.joint(m.actuator_trnid[m.actuator(a).id, 0]).name for a in hand.finger_actuators]
        # CAN joint i <- finger action entry act_of_can[i]
        self.act_of_can = np.array([act_joints.index(n) for n in JOINT_NAMES])
        self._arm_qpos = m.jnt_qposadr[[m.joint(j).id for j in hand.root_joints]]
        self._arm_dof = m.jnt_dofadr[[m.joint(j).id for j in hand.root_joints]]
        self._finger_qpos = m.jnt_qposadr[[m.joint(j).id for j in finger_names]]
        self.palm_site = m.site(hand.palm_site).id
        self._palm = PalmVelocityController(m, self.palm_site, self._arm_dof)
        mujoco.mj_resetData(m, self.data)

    # ------------------------------------------------------------------ observation
    def _set_joints(self, state: JointState) -> None:
        d = self.data
        d.qpos[self._arm_qpos] = state.arm_q
        d.qpos[self._finger_qpos] = state.hand_q[self.can_of_obs]
        d.qvel[self._arm_dof] = state.arm_dq
        mujoco.mj_kinematics(self.model, d)
        mujoco.mj_comPos(self.model, d)

    def observation(self, state: JointState, object_pos, object_quat, target_pos=None) -> np.ndarray:
        """The env's observation (float32) of this joint state, object pose and target."""
        self._set_joints(state)
        obs = np.zeros(self.n_obs)
        lay = self.layout
        obs[lay["robot_qpos"]] = np.r_[state.arm_q, state.hand_q[self.can_of_obs]]
        obs[lay["palm_pos"]] = self.data.site_xpos[self.palm_site]
        obs[lay["palm_vel"]] = self._palm.jacobian(self.data) @ state.arm_dq
        obs[lay["object_pos"]] = object_pos
        quat = np.asarray(object_quat, float)
        obs[lay["object_quat"]] = quat if quat[0] >= 0 else -quat
        if "target_pos" in lay:
            if target_pos is None:
                raise UserError("this task's observation needs a target position")
            obs[lay["target_pos"]] = target_pos
        return obs.astype(np.float32)

    def state_vector(self) -> np.ndarray:
        """The mirror's MuJoCo state (mjSTATE_INTEGRATION) as of the last observation: the episode's ``state``."""
        spec = mujoco.mjtState.mjSTATE_INTEGRATION
        out = np.empty(mujoco.mj_stateSize(self.model, spec))
        mujoco.mj_getState(self.model, self.data, out, spec)
        return out

    def place_object(self, pos, quat) -> None:
        """Put the mirror's object at the estimated pose (so the logged state shows what the policy saw)."""
        j = self.model.joint("object_joint").id
        adr = self.model.jnt_qposadr[j]
        self.data.qpos[adr:adr + 3] = pos
        self.data.qpos[adr + 3:adr + 7] = quat

    # ------------------------------------------------------------------ action
    def decode(self, action, state: JointState, arm_ctrl) -> tuple[np.ndarray, np.ndarray]:
        """Arm joint targets (6,) and hand joint targets (16, CAN order) of one action from the measured state."""
        a = np.clip(np.asarray(action, dtype=float).reshape(-1), -1.0, 1.0)
        if a.shape != (self.codec.n_actions,):
            raise UserError(f"the policy gives {a.size} action entries, the env takes {self.codec.n_actions}")
        self._set_joints(state)
        jac = self._palm.jacobian(self.data).copy()
        arm = self.codec.decode_root(a, np.asarray(arm_ctrl, dtype=float), jac)
        fingers = self.codec.decode_fingers(a)
        return arm.copy(), fingers[self.act_of_can]

    def hand_targets_to_env(self, hand_can: np.ndarray) -> np.ndarray:
        """Hand targets from CAN order to the env's finger actuator order (for the logged joint targets)."""
        out = np.empty(len(JOINT_NAMES))
        out[self.act_of_can] = hand_can
        return out

    def start_pose(self, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Arm joints (6,) and hand joints (16, CAN order) of an env observation (the episode's start)."""
        q = np.asarray(obs, float)[self.layout["robot_qpos"]]
        hand = np.empty(len(JOINT_NAMES))
        hand[self.can_of_obs] = q[6:]
        return q[:6].copy(), hand


class DeterministicPolicy:
    """A run's policy, acting with its mean (no exploration noise)."""

    def __init__(self, policy) -> None:
        import torch

        self._torch = torch
        self.policy = policy.eval()
        self.obs_dim, self.act_dim = int(policy.obs_dim), int(policy.act_dim)

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        """The mean action of one observation (float64)."""
        torch = self._torch
        with torch.no_grad():
            x = torch.as_tensor(np.asarray(obs, np.float32)[None])
            return self.policy.mean(x)[0].double().numpy()

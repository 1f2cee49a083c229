"""Action computation: joint trajectory of a robot hand -> torques and env actions (DexMV style).

The paper (Sec. "Action Computation") follows DexMV: the retargeted joint
trajectory goes through a first-order low-pass filter, then the joint torques
come from the robot's inverse dynamics tau = f_inv(q, q', q''). Here:

1. **Filter**: :func:`manyhands.filters.filter_trajectory` (causal,
   first order, ``cutoff_hz`` at the control rate) on every joint.
2. **Derivatives**: q' and q'' by central finite differences of the filtered q.
3. **Inverse dynamics**: ``mj_inverse`` on a contact-free copy of the task
   scene's model (the hand as the env simulates it: armature, joint damping,
   gravity compensation, SVH coupling equalities), giving the generalized forces
   ``qfrc_inverse`` per robot DoF and, projected onto the actuators, the force each
   PD actuator must produce. A coupled joint that no actuator drives (the SVH's
   slaves) passes its torque to its master through the coupling's ratio
   (virtual work), so ``(A G)^T f = G^T tau`` is solved for the actuator forces f.
4. **Actions** in the env's normalized space, through the env's own
   :class:`~manyhands.sim.action_codec.ActionCodec`: each actuator's target is the one
   at which the PD law ``f = g ctrl + b0 + b1 L + b2 L'`` delivers the
   inverse-dynamics force at the middle of the control period (so the PD lag
   and the inertia are fed forward; ``feedforward=False`` gives plain
   "next pose" targets). Finger targets are normalized over the actuator's
   ctrlrange. The root targets are reached through palm twists: each step's
   twist moves the palm pose of the current root targets onto the desired one
   (world frame). A flying hand's twist is the codec's exact inverse
   (:meth:`~manyhands.sim.action_codec.ActionCodec.twist_to`: a rotation vector,
   no Euler angles); an arm-mounted hand's is the palm pose error
   (``root_twist="joint"`` instead inverts the env's damped least squares map on
   the palm Jacobian exactly). The env's root-target
   integration (float32 rounding, [-1, 1] clipping, then the codec's decoding:
   its exact pose step or damped least squares step, and the clipping) is simulated
   alongside, so that each twist corrects what the earlier ones left over.

Torques are state-aligned (row t: f_inv at frame t); actions are step-aligned
(row t: the action taking frame t to frame t + 1).
"""

from __future__ import annotations

import copy
from dataclasses import dataclass

import mujoco
import numpy as np

from manyhands.errors import UserError
from manyhands.filters import filter_trajectory
from manyhands.geometry import euler_xyz_to_mat
from manyhands.sim.action_codec import ActionCodec
from manyhands.sim.controllers import PalmVelocityController


@dataclass(frozen=True)
class ActionConfig:
    """How joint trajectories become actions."""

    cutoff_hz: float = 5.0  # low-pass cutoff (the paper's teleop filter: 5 Hz); 0 disables it
    feedforward: bool = True  # PD targets that deliver the inverse-dynamics force (else: next pose)
    # Arm-mounted hands: palm twist from the world-frame pose error of the palm ("pose") or
    # from the root joint-target error through the Jacobian ("joint"); a flying hand's is
    # always the codec's exact inverse. See compute_actions.
    root_twist: str = "pose"

    def __post_init__(self) -> None:
        if self.root_twist not in ("pose", "joint"):
            raise UserError(f"root_twist must be 'pose' or 'joint', got {self.root_twist!r}")
        if self.cutoff_hz < 0:
            raise UserError(f"cutoff_hz must be >= 0, got {self.cutoff_hz}")


@dataclass
class TranslatedActions:
    """Actions and inverse dynamics of one trajectory (N = T + 1 frames, T steps)."""

    actions: np.ndarray  # (T, 6 + n_fingers) float32, normalized env actions
    qpos: np.ndarray  # (N, n_joints) filtered reference joint trajectory (root, then finger joints)
    qvel: np.ndarray  # (N, n_joints) its first derivative
    qacc: np.ndarray  # (N, n_joints) its second derivative
    joint_torque: np.ndarray  # (N, n_joints) qfrc_inverse on the robot DoFs (N or N m)
    actuator_force: np.ndarray  # (N, n_actuators) force per robot actuator (root ones first)
    ctrl: np.ndarray  # (T, n_actuators) absolute actuator targets the actions give (root integrated)
    id_residual: np.ndarray  # (N,) norm of the torque no actuator can produce (coupling mismatch)
    saturation: float  # fraction of action entries clipped to [-1, 1]
    codec: ActionCodec  # the action mapping the actions are meant for (replay checks it)


def finite_differences(q: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """First and second time derivatives (N, n) of ``q`` (N, n) by central differences."""
    q = np.asarray(q, dtype=float)
    if len(q) < 3:
        return np.zeros_like(q), np.zeros_like(q)
    qd = np.gradient(q, dt, axis=0)
    qdd = np.empty_like(q)
    qdd[1:-1] = (q[2:] - 2.0 * q[1:-1] + q[:-2]) / dt**2
    qdd[0], qdd[-1] = qdd[1], qdd[-2]  # the ends hold the nearest interior value
    return qd, qdd


def lowpass(q: np.ndarray, cutoff_hz: float, dt: float) -> np.ndarray:
    """The paper's first-order low-pass of a joint trajectory (an exact copy when ``cutoff_hz`` is 0)."""
    if cutoff_hz == 0:  # ActionConfig's "off" (it refuses negative cutoffs)
        return np.asarray(q, dtype=float).copy()
    return filter_trajectory(q, cutoff_hz, dt=dt)


def unwrap_angles(q: np.ndarray, hinge_columns: np.ndarray) -> np.ndarray:
    """Unwrap the given columns over time so no step jumps by a full turn (filtering needs it)."""
    q = np.array(q, dtype=float)
    q[:, hinge_columns] = np.unwrap(q[:, hinge_columns], axis=0)
    return q


class RobotModel:
    """Index maps and a contact-free dynamics copy of a task env's robot, for actions and inverse dynamics.

    ``codec`` is the env's own :class:`~manyhands.sim.action_codec.ActionCodec`
    (the object ``env.step`` decodes with), read when the model is built.
    """

    def __init__(self, env) -> None:
        self.codec = ActionCodec.from_env(env)
        env = env.unwrapped
        self.env = env
        hand = env.hand
        m = env.model
        self.joint_names = tuple(hand.root_joints) + tuple(hand.all_finger_joints)
        joints = [m.joint(n) for n in self.joint_names]
        self.qpos_ids = np.array([j.qposadr[0] for j in joints], dtype=np.intp)
        self.dof_ids = np.array([j.dofadr[0] for j in joints], dtype=np.intp)
        self.root_act = np.array([m.actuator(n).id for n in hand.root_actuators], dtype=np.intp)
        self.finger_act = np.array([m.actuator(n).id for n in hand.finger_actuators], dtype=np.intp)
        self.act_ids = np.r_[self.root_act, self.finger_act]
        self.control_dt = float(env.control_dt)
        self.hinge_columns = np.flatnonzero([int(j.type[0]) == int(mujoco.mjtJoint.mjJNT_HINGE) for j in joints])

        # Inverse dynamics of the free-moving hand: no contacts (a demo's contact
        # forces are unknown; the PD targets' penetration supplies the grasp force).
        self.model = copy.deepcopy(m)
        self.model.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_CONTACT)
        self.data = mujoco.MjData(self.model)
        mujoco.mj_forward(self.model, self.data)

        for a in self.act_ids:
            if int(self.model.actuator_gaintype[a]) != int(mujoco.mjtGain.mjGAIN_FIXED) or (
                int(self.model.actuator_dyntype[a]) != int(mujoco.mjtDyn.mjDYN_NONE)
            ):
                raise UserError(f"actuator {m.actuator(a).name!r}: only fixed-gain, no-dynamics actuators are supported")
        self.gain = self.model.actuator_gainprm[self.act_ids, 0].copy()
        self.bias = self.model.actuator_biasprm[self.act_ids, :3].copy()
        self._projection = self._force_projection(hand)

        if self.codec.n_fingers != len(self.finger_act):
            raise UserError(f"the env's action codec has {self.codec.n_fingers} finger entries, "
                            f"the hand {len(self.finger_act)} finger actuators")
        # Palm Jacobians of the reference trajectory, on the dynamics copy.
        self.palm = PalmVelocityController(self.model, env.palm_site_id, self.dof_ids[:6], self.codec.damping)

    def _moment(self) -> np.ndarray:
        """Dense actuator moment rows (robot actuators x robot DoFs) at the current ID state."""
        dense = np.zeros((self.model.nu, self.model.nv))
        d = self.data
        mujoco.mju_sparse2dense(dense, d.actuator_moment, d.moment_rownnz, d.moment_rowadr, d.moment_colind)
        return dense[np.ix_(self.act_ids, self.dof_ids)]

    def _force_projection(self, hand) -> np.ndarray:
        """Matrix P with actuator forces f = P tau (least squares of (A G)^T f = G^T tau)."""
        moment = self._moment()
        n = len(self.dof_ids)
        index = {name: i for i, name in enumerate(self.joint_names)}
        actuated = np.abs(moment).sum(axis=0) > 0
        g = np.eye(n)
        for c in hand.couplings:
            i, k = index.get(c.joint), index.get(c.master)
            if i is None or k is None or actuated[i]:
                continue  # an actuated follower (Adroit's J0) takes its own force
            g[i, i] = 0.0
            g[i, k] = c.multiplier
        keep = np.abs(g).sum(axis=0) > 0
        self._coupling = g[:, keep]  # robot DoFs -> independent coordinates
        return np.linalg.pinv((moment @ self._coupling).T) @ self._coupling.T

    def inverse_dynamics(
        self, q: np.ndarray, qd: np.ndarray, qdd: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Per frame: qfrc_inverse (N, n_j), actuator forces (N, n_a), residual (N,), lengths and velocities (N, n_a)."""
        m, d = self.model, self.data
        n = len(q)
        tau = np.empty((n, len(self.dof_ids)))
        length = np.empty((n, len(self.act_ids)))
        velocity = np.empty_like(length)
        d.qvel[:] = 0.0
        d.qacc[:] = 0.0
        for t in range(n):
            d.qpos[self.qpos_ids] = q[t]
            d.qvel[self.dof_ids] = qd[t]
            d.qacc[self.dof_ids] = qdd[t]
            mujoco.mj_inverse(m, d)
            tau[t] = d.qfrc_inverse[self.dof_ids]
            length[t] = d.actuator_length[self.act_ids]
            velocity[t] = d.actuator_velocity[self.act_ids]
        force = tau @ self._projection.T
        # What the actuators cannot supply, in the independent coordinates (a
        # coupled follower's torque reaches its master through the coupling).
        residual = np.linalg.norm((tau - force @ self._moment()) @ self._coupling, axis=1)
        return tau, force, residual, length, velocity

    def pd_target(self, force: np.ndarray, length: np.ndarray, velocity: np.ndarray) -> np.ndarray:
        """Actuator controls at which ``g ctrl + b0 + b1 L + b2 L'`` equals ``force``."""
        b = self.bias
        return (force - b[:, 0] - b[:, 1] * length - b[:, 2] * velocity) / self.gain

    def palm_jacobian(self, q: np.ndarray) -> np.ndarray:
        """Palm site Jacobian (6, 6) over the root DoFs with the robot at joint vector ``q``."""
        d = self.data
        d.qpos[self.qpos_ids] = q
        mujoco.mj_kinematics(self.model, d)
        mujoco.mj_comPos(self.model, d)  # jacSite reads cdof, which kinematics alone leaves stale
        return self.palm.jacobian(d).copy()

    def palm_pose(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Palm site position (3,) and rotation (3, 3) with the robot at joint vector ``q``."""
        d = self.data
        d.qpos[self.qpos_ids] = q
        mujoco.mj_kinematics(self.model, d)
        site = self.palm.site_id
        return d.site_xpos[site].copy(), d.site_xmat[site].reshape(3, 3).copy()


def compute_actions(
    robot: RobotModel,
    q: np.ndarray,
    initial_root_ctrl: np.ndarray,
    config: ActionConfig | None = None,
) -> TranslatedActions:
    """Filter ``q`` (N, n_joints), run inverse dynamics and compute the N - 1 normalized actions.

    ``initial_root_ctrl``: the root actuator targets right after the env's reset
    (the integration starts there).
    """
    config = config or ActionConfig()
    codec = robot.codec
    dt = robot.control_dt
    q = np.asarray(q, dtype=float)
    if q.ndim != 2 or q.shape[1] != len(robot.joint_names) or len(q) < 2:
        raise UserError(f"q must have shape (N >= 2, {len(robot.joint_names)}), got {q.shape}")
    qf = lowpass(unwrap_angles(q, robot.hinge_columns), config.cutoff_hz, dt)
    qd, qdd = finite_differences(qf, dt)
    tau, force, residual, length, _ = robot.inverse_dynamics(qf, qd, qdd)

    # Targets for each control period, from the state at its middle.
    mid_length = 0.5 * (length[:-1] + length[1:])
    mid_velocity = (length[1:] - length[:-1]) / dt
    if config.feedforward:
        targets = robot.pd_target(0.5 * (force[:-1] + force[1:]), mid_length, mid_velocity)
    else:
        targets = length[1:].copy()

    n_steps = len(qf) - 1
    actions = np.empty((n_steps, codec.n_actions), dtype=np.float32)
    raw = np.empty((n_steps, actions.shape[1]))
    raw[:, 6:] = codec.encode_fingers(targets[:, 6:])
    ctrl = targets.copy()
    root = np.asarray(initial_root_ctrl, dtype=float).copy()
    probe = qf[0].copy()  # a joint vector whose root part is set for palm poses
    rotvec, quat = np.empty(3), np.empty(4)
    flying = codec.flying is not None
    for t in range(n_steps):
        jac = None if flying else robot.palm_jacobian(qf[t])
        if flying:
            # The codec's exact inverse: the palm displacement and rotation vector from the
            # pose of the current root targets to the desired one (Euler angles play no part).
            twist = codec.twist_to(root, targets[t, :6], jac)
        elif config.root_twist == "pose":
            # The twist that moves the palm pose of the current root targets onto the
            # desired one, in the world: it depends on rotations, not on Euler angles,
            # so a path near the root hinges' gimbal lock (pitch +-pi/2) or across the
            # +-pi wrap, where joint-space differences blow up or jump, stays meaningful.
            probe[:6] = targets[t, :6]
            want_pos, want_rot = robot.palm_pose(probe)
            probe[:6] = root
            have_pos, have_rot = robot.palm_pose(probe)
            mujoco.mju_mat2Quat(quat, (want_rot @ have_rot.T).ravel())
            mujoco.mju_quat2Vel(rotvec, quat, 1.0)
            twist = np.r_[want_pos - have_pos, rotvec] / dt
        else:
            twist = codec.root_twist(jac, (targets[t, :6] - root) / dt)
        raw[t, :6] = codec.twist_action(twist)
        actions[t] = np.clip(raw[t], -1.0, 1.0)
        # What the env will do with the stored (float32, clipped) action: its codec's decoding.
        root = codec.decode_root(actions[t].astype(float), root, jac)
        ctrl[t, :6] = root
    ctrl[:, 6:] = codec.decode_fingers(actions.astype(float))
    saturation = float(np.mean(np.abs(raw) > 1.0)) if raw.size else 0.0
    return TranslatedActions(
        actions=actions, qpos=qf, qvel=qd, qacc=qdd, joint_torque=tau, actuator_force=force, ctrl=ctrl,
        id_residual=residual, saturation=saturation, codec=codec,
    )


def tracking_error(actual: np.ndarray, reference: np.ndarray, n_root: int = 6,
                   flying: bool = True) -> dict[str, float]:
    """How closely a replayed joint trajectory (N, n_joints) follows the reference: RMS and max per part.

    A flying root (three slides, x-y-z Euler hinges): position error, and the angle of
    the rotation between the actual and the reference wrist orientation (two Euler
    triples can name one rotation). An arm (``flying=False``): its first ``n_root``
    joints are the arm's, compared joint by joint (``arm_*_rad``); slides and Euler
    angles would be meaningless there.
    """
    actual, reference = np.asarray(actual, dtype=float), np.asarray(reference, dtype=float)
    diff = actual - reference
    fingers = diff[:, n_root:]
    finger_figures = {
        "finger_rms_rad": float(np.sqrt(np.mean(fingers**2))) if fingers.size else 0.0,
        "finger_max_rad": float(np.abs(fingers).max()) if fingers.size else 0.0,
    }
    if not flying:
        arm = diff[:, :n_root]
        return {"arm_rms_rad": float(np.sqrt(np.mean(arm**2))), "arm_max_rad": float(np.abs(arm).max()),
                **finger_figures}
    relative = np.einsum("tji,tjk->tik", euler_xyz_to_mat(actual[:, 3:n_root]),
                         euler_xyz_to_mat(reference[:, 3:n_root]))
    angle = np.arccos(np.clip((np.trace(relative, axis1=1, axis2=2) - 1.0) / 2.0, -1.0, 1.0))
    pos = np.linalg.norm(diff[:, :3], axis=1)
    return {
        "root_pos_rms_mm": float(1000 * np.sqrt(np.mean(pos**2))),
        "root_pos_max_mm": float(1000 * pos.max()),
        "root_rot_rms_rad": float(np.sqrt(np.mean(angle**2))),
        "root_rot_max_rad": float(angle.max()),
        **finger_figures,
    }

"""``ManyHandsEnv``: what every manyhands task environment shares.

The task classes in :mod:`manyhands.sim.tasks` add their objects, randomization,
observation tail, reward terms and success rules; everything else (scene, hand
control, dynamics options, observation noise, instability handling, state
access, teleoperation, rendering) lives here.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any, ClassVar

import gymnasium
import mujoco
import numpy as np
from gymnasium import spaces

from manyhands.errors import UserError
from manyhands.robots.base import PALM_ANGULAR_SPEED, PALM_LINEAR_SPEED, RobotHand
from manyhands.robots.registry import build_hand
from manyhands.sim.controllers import (
    ConfidenceWeightedPD,
    LowPassFilter,
    PalmVelocityController,
    solve_pose_ik,
)
from manyhands.sim.rendering import check_image_size, offscreen_renderer
from manyhands.sim.scene import OPERATOR_CAMERA, PhysicsOptions, new_scene, quat_to_mat

Scale = float | tuple[float, float]

# Observation bounds (finite, so the space is a proper box): positions stay
# within this of the table centre (m), velocities below these (m/s, rad/s).
WORLD_BOUND = 3.0
MAX_LINEAR_SPEED = 20.0
MAX_ANGULAR_SPEED = 100.0

# Offscreen render settings, (shadow map size, samples): on a CPU renderer (EGL on
# llvmpipe) "full" takes about 95 ms for a 480 x 480 view, "fast" about 34 ms.
RENDER_QUALITY = {"fast": (2048, 0), "full": (4096, 4)}

# What get_state() holds: everything mj_step reads (incl. ctrl = the root targets,
# mocap poses = the target marker and the door frame, and the solver warm start).
_STATE_SPEC = mujoco.mjtState.mjSTATE_INTEGRATION


def _as_index(ids: Sequence[int]) -> slice | np.ndarray:
    """A slice when ``ids`` are consecutive (a view, no gather), else an index array."""
    ids = np.asarray(ids, dtype=np.intp)
    if ids.size and np.all(np.diff(ids) == 1):
        return slice(int(ids[0]), int(ids[-1]) + 1)
    return ids


def _check_scale(name: str, value: Scale) -> Scale:
    """Validate a dynamics scale: a positive float or a (low, high) range."""
    if isinstance(value, (tuple, list)):
        if len(value) != 2 or not 0 < value[0] <= value[1]:
            raise UserError(f"{name}: a range must be (low, high) with 0 < low <= high, got {value!r}")
        return (float(value[0]), float(value[1]))
    if not value > 0:
        raise UserError(f"{name}: a scale must be positive, got {value!r}")
    return float(value)


def euler_xyz_from_matrix(rot: np.ndarray) -> np.ndarray:
    """Angles (a, b, c) with ``rot = Rx(a) Ry(b) Rz(c)`` (the flying root's hinge order)."""
    b = math.asin(max(-1.0, min(1.0, rot[0, 2])))
    a = math.atan2(-rot[1, 2], rot[2, 2])
    c = math.atan2(-rot[0, 1], rot[0, 0])
    return np.array([a, b, c])


class ManyHandsEnv(gymnasium.Env[np.ndarray, np.ndarray]):
    """Base class of the manyhands task environments (not registered itself).

    The class docstrings of the tasks are their specification; this one describes
    the parts they share.

    ## Action space
    ``Box(-1, 1, (6 + n_a,), float32)``, every entry normalized:

    | index | meaning | unit after scaling |
    |---|---|---|
    | 0-2 | palm linear velocity, world x, y, z (x 1.0 m/s) | m/s |
    | 3-5 | palm angular velocity, world x, y, z (x 1.57 rad/s) | rad/s |
    | 6.. | finger position targets, one per *actuated* finger DoF (``hand.finger_actuators``), -1..1 over the actuator's ctrlrange | rad (or the actuator's unit) |

    The palm twist is turned into root joint velocities by damped least squares
    on the palm site's Jacobian (flying hands: the 6 root joints; the xArm6 +
    Allegro: the 6 arm joints), multiplied by the control period and added to
    the root position targets, which are clipped to the workspace (flying: a
    world box for the wrist; arm: the joint ranges). Coupled finger joints follow
    their masters in the model and take no action entries.

    ## Observation space
    ``Box(low, high, (n,), float32)``, a concatenation of the parts below; the
    bounds are the joint ranges (+0.1 of slack), +-3 m for positions, +-20 m/s
    and +-100 rad/s for velocities, +-1 for quaternions, the task's own ranges:

    | part | size | meaning | unit |
    |---|---|---|---|
    | robot joints | n_j | root (or arm) joint positions, then every finger joint incl. coupled ones, in ``hand.finger_joints`` order | m / rad |
    | palm position | 3 | palm site, world | m |
    | palm velocity | 6 | palm site linear then angular velocity, world | m/s, rad/s |
    | object position | 3 | task object, world (noisy / held fixed if asked) | m |
    | object orientation | 4 | task object quaternion w-x-y-z, w >= 0 | - |
    | task part | k | see the task | - |

    ``observation_layout`` maps each part to its slice.

    ## Teleoperation (the paper's customized-hand control)
    :meth:`step_joint_targets` takes absolute targets (a wrist pose or root joint
    values, plus every finger joint) and a confidence p in [0, 1]; targets go
    through a first-order low-pass filter (``teleop_filter_hz``, 5 Hz) and drive
    u = p Kp e + Kd de/dt on the fingers (:class:`~manyhands.sim.controllers.ConfidenceWeightedPD`).

    ## Info
    Every ``reset`` / ``step`` info holds ``success``, ``stage1``, ``stage2`` (the
    operator-study stages), ``unstable``; ``step`` adds ``reward_<term>`` for each
    reward term (dense: the task's terms; sparse: ``reward_success``), and the
    reward is exactly their sum.

    ## Episode end
    Never ``terminated`` (the tasks are judged at the end of the episode, as in
    the paper); ``truncated`` by the registered ``max_episode_steps``, or at once
    when the simulation goes unstable (NaN / MuJoCo warning): then
    ``info["unstable"]`` is True and the state is put back to the episode's start.

    ## Arguments (shared by every task)
    | argument | default | meaning |
    |---|---|---|
    | hand | "customized" | a name from ``manyhands hands list`` or a ``RobotHand`` |
    | hand_kwargs | None | keyword arguments for the hand builder (e.g. ``{"seed": 3}`` for a customized hand) |
    | reward_type | "dense" | "dense" (shaped terms) or "sparse" (1 on success, else 0) |
    | render_mode | None | "rgb_array" renders ``render_camera`` |
    | render_width, render_height | 480, 480 | image size |
    | render_camera | "operator" | "operator", "side" or "top" |
    | render_quality | "fast" | "fast": 2048 px shadow map, no multisampling (a third of the time of "full" on a CPU renderer); "full": MuJoCo's 4096 px and 4x MSAA |
    | object_friction_scale | 1.0 | object friction x this; a (low, high) range draws a value per reset |
    | object_density_scale | 1.0 | object masses and inertias x this; range as above |
    | finger_kp_scale | 1.0 | finger PD stiffness x this; range as above |
    | finger_kd_scale | 1.0 | finger PD damping x this; range as above |
    | object_pos_noise | 0.0 | std of Gaussian noise on the observed object position (m) |
    | object_rot_noise | 0.0 | std of the observed object orientation's noise, a random rotation (rad) |
    | fixed_object_pose | False | observe the object pose drawn at reset for the whole episode (sim2real, pose from ICP once) |
    | teleop_filter_hz | 5.0 | cutoff of the teleop target filter (0 disables it) |
    | hand_sensors | False | keep the hand model's own sensors (e.g. Adroit's touch sensors) in the scene; they cost time every substep and no observation uses them |

    ## For the later stages (recorder, replay, retargeting, sim2real)
    ``model``, ``data`` (MuJoCo), ``hand`` (the :class:`~manyhands.robots.base.RobotHand`),
    ``spec_scene`` (the scene's ``MjSpec``), ``control_dt``, ``dynamics`` (the
    scales drawn at the last reset), :meth:`get_state` / :meth:`set_state`
    (replay from a state is exact: observations are computed from refreshed
    kinematics; the dynamics scales live in the model, not the state, so replay
    in an env with the same ``dynamics``), :meth:`object_pose`, :meth:`palm_pose`, :meth:`finger_action`,
    :meth:`step_joint_targets`, :meth:`clip_root_target`, ``observation_layout``, ``object_body_id``,
    ``palm_site_id``.
    """

    metadata: ClassVar[dict[str, Any]] = {"render_modes": ["rgb_array"], "render_fps": 50}

    # ---- task configuration (subclasses override) -------------------------------
    task_name: ClassVar[str] = "base"
    timestep: ClassVar[float] = 0.004
    n_substeps: ClassVar[int] = 5
    horizon: ClassVar[int] = 200
    # Start pose of the wrist (the hand's root frame) in the world: palm down, fingers +x.
    wrist_pos: ClassVar[tuple[float, float, float]] = (-0.15, 0.0, 0.25)
    wrist_quat: ClassVar[tuple[float, float, float, float]] = (1.0, 0.0, 0.0, 0.0)
    # World box the flying wrist's position target stays in.
    workspace_low: ClassVar[tuple[float, float, float]] = (-0.55, -0.5, 0.0)
    workspace_high: ClassVar[tuple[float, float, float]] = (0.45, 0.5, 0.6)

    def __init__(
        self,
        hand: str | RobotHand = "customized",
        *,
        hand_kwargs: dict | None = None,
        reward_type: str = "dense",
        render_mode: str | None = None,
        render_width: int = 480,
        render_height: int = 480,
        render_camera: str = OPERATOR_CAMERA,
        render_quality: str = "fast",
        object_friction_scale: Scale = 1.0,
        object_density_scale: Scale = 1.0,
        finger_kp_scale: Scale = 1.0,
        finger_kd_scale: Scale = 1.0,
        object_pos_noise: float = 0.0,
        object_rot_noise: float = 0.0,
        fixed_object_pose: bool = False,
        teleop_filter_hz: float = 5.0,
        hand_sensors: bool = False,
    ) -> None:
        if reward_type not in ("dense", "sparse"):
            raise UserError(f"reward_type must be 'dense' or 'sparse', got {reward_type!r}")
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise UserError(f"render_mode must be one of {self.metadata['render_modes']} or None")
        if object_pos_noise < 0 or object_rot_noise < 0:
            raise UserError("observation noise must be >= 0")
        self.hand: RobotHand = hand if isinstance(hand, RobotHand) else build_hand(hand, **(hand_kwargs or {}))
        self.reward_type = reward_type
        self.render_mode = render_mode
        self.render_width, self.render_height, self.render_camera = int(render_width), int(render_height), render_camera
        check_image_size(self.render_width, self.render_height, "render_width/render_height")
        if render_quality not in RENDER_QUALITY:
            raise UserError(f"render_quality must be one of {sorted(RENDER_QUALITY)}, got {render_quality!r}")
        self.render_quality = render_quality
        self.scales: dict[str, Scale] = {
            "object_friction": _check_scale("object_friction_scale", object_friction_scale),
            "object_density": _check_scale("object_density_scale", object_density_scale),
            "finger_kp": _check_scale("finger_kp_scale", finger_kp_scale),
            "finger_kd": _check_scale("finger_kd_scale", finger_kd_scale),
        }
        self.object_pos_noise = float(object_pos_noise)
        self.object_rot_noise = float(object_rot_noise)
        self.fixed_object_pose = bool(fixed_object_pose)
        self.control_dt = self.timestep * self.n_substeps
        self.metadata = {**self.metadata, "render_fps": round(1.0 / self.control_dt)}

        spec = new_scene(
            self.hand, self.wrist_pos, self.wrist_quat, PhysicsOptions(timestep=self.timestep),
            self.render_width, self.render_height, keep_hand_sensors=hand_sensors,
        )
        self._build_task(spec)
        self._add_contact_sensor(spec)
        self.spec_scene = spec
        self.model: mujoco.MjModel = spec.compile()
        cameras = [self.model.camera(i).name for i in range(self.model.ncam)]
        if render_mode is not None and isinstance(render_camera, str) and render_camera not in cameras:
            raise UserError(f"render_camera must be one of {', '.join(cameras)}, got {render_camera!r}")
        self.data: mujoco.MjData = mujoco.MjData(self.model)
        self._index_robot()
        self._init_task()
        self._index_object()
        self._init_start_pose()
        self._after_init()

        self._teleop_filter_hz = float(teleop_filter_hz)
        self._teleop_active = False
        self._pd: ConfidenceWeightedPD | None = None
        self._root_filter = LowPassFilter(self._teleop_filter_hz, self.control_dt)
        self._finger_filter = LowPassFilter(self._teleop_filter_hz, self.control_dt)

        n_act = 6 + len(self._finger_act_ids)
        self.action_space = spaces.Box(-1.0, 1.0, (n_act,), dtype=np.float32)
        self._layout, obs_low, obs_high = self._make_layout()
        n_obs = len(obs_low)
        self.observation_space = spaces.Box(obs_low, obs_high, dtype=np.float32)
        self._obs = np.zeros(n_obs)
        self._obs_slices = tuple(self._layout[k] for k in ("robot_qpos", "palm_pos", "palm_vel", "object_pos", "object_quat"))
        self._action = np.zeros(n_act)
        self._finger_ctrl = self.data.ctrl[self._finger_act] if isinstance(self._finger_act, slice) else None
        self._warnings = self.data.warning.number  # a view: MuJoCo's warning counters
        self._twist = np.zeros(6)
        self._twist_step = self._twist_scale * self.control_dt
        self._dq = np.zeros(6)
        # Root velocities as a contiguous array (a view when the root DoFs are consecutive).
        self._root_qvel = self.data.qvel[self._root_dof] if isinstance(self._root_dof, slice) else None
        self._noisy = self.object_pos_noise > 0 or self.object_rot_noise > 0
        self._term_keys = tuple("reward_" + k for k in self._evaluate()[0])
        self._renderer: mujoco.Renderer | None = None
        self._fixed_pose = np.zeros(7)
        self._n_warnings = 0
        self._start_state = self.get_state()

    # ------------------------------------------------------------------ subclass hooks
    def _build_task(self, spec: mujoco.MjSpec) -> None:
        """Add the task's bodies to the scene spec; set ``self._object_body`` (the observed object)."""
        raise NotImplementedError

    def _init_task(self) -> None:
        """Look up the task's ids in the compiled model."""

    def _after_init(self) -> None:
        """Work that needs the start pose (e.g. letting an object settle once)."""

    def _reset_task(self) -> None:
        """Randomize the task state with ``self.np_random`` (qpos / mocap; no mj_forward needed)."""
        raise NotImplementedError

    def _task_obs_parts(self) -> list[tuple[str, np.ndarray, np.ndarray]]:
        """Name, lower and upper bounds of each of the task's own observation parts."""
        return []

    def _fill_task_obs(self, obs: np.ndarray) -> None:
        """Write the task's entries into its slice of the observation."""

    def _evaluate(self) -> tuple[dict[str, float], bool, bool, bool]:
        """Dense reward terms, success, stage1, stage2 for the current state."""
        raise NotImplementedError

    # ------------------------------------------------------------------ construction
    def _add_contact_sensor(self, spec: mujoco.MjSpec) -> None:
        # Counts contacts between the hand (the palm body's subtree) and the task
        # object, in C inside mj_step: no Python loop over contacts.
        hand_body = spec.site(self.hand.palm_site).parent
        sensor = spec.add_sensor(
            name="hand_object_contact", type=mujoco.mjtSensor.mjSENS_CONTACT,
            objtype=mujoco.mjtObj.mjOBJ_BODY, objname=self._contact_body,
            reftype=mujoco.mjtObj.mjOBJ_XBODY, refname=hand_body.name,
        )
        sensor.intprm = [1, 0, 1]  # data = "found", no reduction, one slot

    def _index_robot(self) -> None:
        m, hand = self.model, self.hand
        jid = [m.joint(n).id for n in hand.root_joints]
        fjid = [m.joint(n).id for n in hand.all_finger_joints]
        for j in jid + fjid:
            if int(m.jnt_type[j]) not in (int(mujoco.mjtJoint.mjJNT_HINGE), int(mujoco.mjtJoint.mjJNT_SLIDE)):
                raise UserError(f"hand {hand.name!r}: joint {m.joint(j).name!r} is not a hinge or slide")
        self._root_qpos_ids = m.jnt_qposadr[jid]
        self._root_dof_ids = m.jnt_dofadr[jid]
        self._robot_qpos_ids = np.r_[self._root_qpos_ids, m.jnt_qposadr[fjid]]
        self._robot_qpos = _as_index(self._robot_qpos_ids)
        self._root_dof = _as_index(self._root_dof_ids)
        self._root_act_ids = np.array([m.actuator(n).id for n in hand.root_actuators], dtype=np.intp)
        self._finger_act_ids = np.array([m.actuator(n).id for n in hand.finger_actuators], dtype=np.intp)
        self._root_act = _as_index(self._root_act_ids)
        self._finger_act = _as_index(self._finger_act_ids)
        if len(self._root_act_ids) != 6:
            raise UserError(f"hand {hand.name!r}: expected 6 root actuators, got {len(self._root_act_ids)}")

        lo = m.actuator_ctrlrange[self._finger_act_ids, 0].copy()
        hi = m.actuator_ctrlrange[self._finger_act_ids, 1].copy()
        unlimited = ~m.actuator_ctrllimited[self._finger_act_ids].astype(bool)
        # An unlimited actuator on a joint gets that joint's range (actions need a range to scale to).
        for k in np.flatnonzero(unlimited):
            a = self._finger_act_ids[k]
            if m.actuator_trntype[a] != int(mujoco.mjtTrn.mjTRN_JOINT) or not m.jnt_limited[m.actuator_trnid[a, 0]]:
                raise UserError(f"hand {hand.name!r}: finger actuator {m.actuator(a).name!r} needs a ctrlrange")
            lo[k], hi[k] = m.jnt_range[m.actuator_trnid[a, 0]]
        self._finger_mid = 0.5 * (lo + hi)
        self._finger_half = 0.5 * (hi - lo)
        self._finger_lo, self._finger_hi = lo, hi

        self.palm_site_id = m.site(hand.palm_site).id
        self._palm = PalmVelocityController(m, self.palm_site_id, self._root_dof_ids)
        self._twist_scale = np.array([PALM_LINEAR_SPEED] * 3 + [PALM_ANGULAR_SPEED] * 3)
        self._contact_sensor = m.sensor("hand_object_contact").adr[0]
        self._jac: np.ndarray | None = None  # palm Jacobian of the current state, when known

        # Root target limits: actuator ctrlrange if any, for an arm also the joint range.
        rlo = np.full(6, -np.inf)
        rhi = np.full(6, np.inf)
        for k, a in enumerate(self._root_act_ids):
            if m.actuator_ctrllimited[a]:
                rlo[k], rhi[k] = m.actuator_ctrlrange[a]
            j = m.actuator_trnid[a, 0]
            if m.jnt_limited[j]:
                rlo[k], rhi[k] = max(rlo[k], m.jnt_range[j, 0]), min(rhi[k], m.jnt_range[j, 1])
        if hand.mounting == "flying":
            # Euler angles are kept within one turn; the wrist position goes through the world box.
            rlo[3:] = np.maximum(rlo[3:], -math.pi)
            rhi[3:] = np.minimum(rhi[3:], math.pi)
            root = m.body(hand.root_body)
            self._root_origin = m.body_pos[root.id].copy()
            self._root_rot = quat_to_mat(m.body_quat[root.id])
            self._ws_low = np.asarray(self.workspace_low, dtype=float)
            self._ws_high = np.asarray(self.workspace_high, dtype=float)
            # With an unrotated root the world box is a box of slide targets:
            # fold it into the target limits, one clip for all six.
            self._root_rot_identity = bool(np.allclose(self._root_rot, np.eye(3), atol=1e-12))
            if self._root_rot_identity:
                rlo[:3] = np.maximum(rlo[:3], self._ws_low - self._root_origin)
                rhi[:3] = np.minimum(rhi[:3], self._ws_high - self._root_origin)
        else:
            self._root_rot_identity = True  # an arm's targets are joint angles: nothing to rotate
        self._root_lo, self._root_hi = rlo, rhi

    def _index_object(self) -> None:
        m = self.model
        self._object_body_id = m.body(self._object_body).id
        body_ids = self._object_body_ids()
        self._obj_bodies = np.asarray(body_ids, dtype=np.intp)
        colliding = (m.geom_contype | m.geom_conaffinity) > 0
        self._obj_geoms = np.flatnonzero(np.isin(m.geom_bodyid, self._obj_bodies) & colliding)
        self._nominal = {
            "friction": m.geom_friction[self._obj_geoms].copy(),
            "mass": m.body_mass[self._obj_bodies].copy(),
            "inertia": m.body_inertia[self._obj_bodies].copy(),
            "gain": m.actuator_gainprm[self._finger_act_ids, 0].copy(),
            "bias_p": m.actuator_biasprm[self._finger_act_ids, 1].copy(),
            "bias_d": m.actuator_biasprm[self._finger_act_ids, 2].copy(),
        }

    def _object_body_ids(self) -> list[int]:
        """Bodies whose friction and density the dynamics scales change (default: the observed object)."""
        return [self._object_body_id]

    def _init_start_pose(self) -> None:
        """Start joint values and actuator targets of the robot (IK for an arm)."""
        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        q = d.qpos[self._robot_qpos_ids].copy()
        # Finger joints start at qpos0, moved inside their range where it is not.
        for k, name in enumerate(self.hand.all_finger_joints):
            j = m.joint(name).id
            if m.jnt_limited[j]:
                q[6 + k] = np.clip(q[6 + k], *m.jnt_range[j])
        if self.hand.mounting == "arm":
            site_name = self.hand.extra.get("ee_site", self.hand.palm_site)
            site = m.site(site_name).id
            # Start the search from the hand's "home" keyframe when it has one.
            key = next((k for k in range(m.nkey) if m.key(k).name == "home"), None)
            home = m.key_qpos[key, self._root_qpos_ids] if key is not None else q[:6]
            sol, err = solve_pose_ik(
                m, site, self._root_qpos_ids, self._root_dof_ids, np.asarray(self.wrist_pos),
                np.asarray(self.wrist_quat), home, qpos_base=d.qpos.copy(),
            )
            if err > 1e-2:
                raise RuntimeError(
                    f"{self.task_name}: the arm of {self.hand.name!r} cannot reach the start pose (error {err:.3f})"
                )
            q[:6] = sol
        d.qpos[self._robot_qpos_ids] = q
        mujoco.mj_forward(m, d)
        self._init_robot_qpos = q
        self._init_ctrl = d.ctrl.copy()
        self._init_ctrl[self._root_act_ids] = q[:6]
        # Finger targets hold the start pose: ctrl = actuator length (= q for a joint actuator).
        self._init_ctrl[self._finger_act_ids] = np.clip(
            d.actuator_length[self._finger_act_ids], self._finger_lo, self._finger_hi
        )

    def _settle_free_body(self, joint: str, pos, quat, seconds: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
        """Drop a free body from a pose, let it come to rest (hand held at its start); its final pose.

        Used once per env to find an object's resting pose on the table; resets
        then only shift it in xy and turn it about z, so episodes start at rest.
        """
        m, d = self.model, self.data
        adr = m.jnt_qposadr[m.joint(joint).id]
        mujoco.mj_resetData(m, d)
        d.qpos[self._robot_qpos_ids] = self._init_robot_qpos
        d.ctrl[:] = self._init_ctrl
        d.qpos[adr : adr + 3] = pos
        d.qpos[adr + 3 : adr + 7] = quat
        mujoco.mj_step(m, d, round(seconds / m.opt.timestep))
        rest_pos, rest_quat = d.qpos[adr : adr + 3].copy(), d.qpos[adr + 3 : adr + 7].copy()
        mujoco.mj_resetData(m, d)
        return rest_pos, rest_quat / np.linalg.norm(rest_quat)

    def _make_layout(self) -> tuple[dict[str, slice], np.ndarray, np.ndarray]:
        """Observation slices by part, and the observation bounds."""
        m = self.model
        # Joint positions: their ranges (a little slack: limits are soft), else +-2 pi
        # (root hinges) or the workspace size (root slides).
        ids = [m.joint(n).id for n in self.hand.root_joints + self.hand.all_finger_joints]
        limited = m.jnt_limited[ids].astype(bool)
        free_bound = np.where(m.jnt_type[ids] == int(mujoco.mjtJoint.mjJNT_SLIDE), 2.0, 2 * math.pi)
        q_lo = np.where(limited, m.jnt_range[ids, 0] - 0.1, -free_bound)
        q_hi = np.where(limited, m.jnt_range[ids, 1] + 0.1, free_bound)
        room = np.full(3, WORLD_BOUND)
        speed = np.r_[np.full(3, MAX_LINEAR_SPEED), np.full(3, MAX_ANGULAR_SPEED)]
        parts = [
            ("robot_qpos", q_lo, q_hi),
            ("palm_pos", -room, room),
            ("palm_vel", -speed, speed),
            ("object_pos", -room, room),
            ("object_quat", -np.ones(4), np.ones(4)),
        ] + self._task_obs_parts()
        layout, start = {}, 0
        for name, lo, _ in parts:
            layout[name] = slice(start, start + len(lo))
            start += len(lo)
        low = np.concatenate([p[1] for p in parts]).astype(np.float32)
        high = np.concatenate([p[2] for p in parts]).astype(np.float32)
        return layout, low, high

    # ------------------------------------------------------------------ public API
    @property
    def observation_layout(self) -> dict[str, slice]:
        """Slices of the observation vector by part name (see the class docstring)."""
        return dict(self._layout)

    @property
    def object_body_id(self) -> int:
        """Body id of the task object (the relocated object, the mug, the door handle)."""
        return self._object_body_id

    @property
    def object_geom_ids(self) -> np.ndarray:
        """Colliding geoms of the task's object bodies (the object; for the door, the door and its handle)."""
        return self._obj_geoms.copy()

    def object_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """True (noise-free) object position (3,) and quaternion (4,) in the world."""
        return self.data.xpos[self._object_body_id].copy(), self.data.xquat[self._object_body_id].copy()

    def palm_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """Palm site position (3,) and rotation matrix (3, 3) in the world."""
        return self.data.site_xpos[self.palm_site_id].copy(), self.data.site_xmat[self.palm_site_id].reshape(3, 3).copy()

    def finger_action(self, targets: np.ndarray) -> np.ndarray:
        """Normalized action entries (float32, -1..1) that command these finger actuator targets."""
        half = np.where(self._finger_half > 0, self._finger_half, 1.0)
        return np.clip((np.asarray(targets, dtype=float) - self._finger_mid) / half, -1.0, 1.0).astype(np.float32)

    def get_state(self) -> np.ndarray:
        """The full MuJoCo state (``mjSTATE_INTEGRATION``: time, qpos, qvel, act, ctrl, applied forces, mocap poses, ...)."""
        state = np.empty(mujoco.mj_stateSize(self.model, _STATE_SPEC))
        mujoco.mj_getState(self.model, self.data, state, _STATE_SPEC)
        return state

    def set_state(self, state: np.ndarray) -> None:
        """Restore a state from :meth:`get_state` (root targets are in ``ctrl``, so control resumes seamlessly)."""
        state = np.asarray(state, dtype=float)
        size = mujoco.mj_stateSize(self.model, _STATE_SPEC)
        if state.shape != (size,):
            raise UserError(f"state must have shape ({size},), got {state.shape}")
        mujoco.mj_setState(self.model, self.data, state, _STATE_SPEC)
        mujoco.mj_forward(self.model, self.data)
        self._jac = None
        self._n_warnings = self._warning_count()

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[np.ndarray, dict]:
        """Start an episode; the same ``seed`` gives the identical initial state.

        ``options``: ``{"state": array}`` starts from a state of :meth:`get_state`
        instead of a random draw.
        """
        super().reset(seed=seed)
        m, d = self.model, self.data
        self._end_teleop()
        mujoco.mj_resetData(m, d)
        self._draw_dynamics()
        d.qpos[self._robot_qpos_ids] = self._init_robot_qpos
        d.ctrl[:] = self._init_ctrl
        self._reset_task()
        mujoco.mj_forward(m, d)
        if options and options.get("state") is not None:
            self.set_state(options["state"])
        self._jac = None
        self._n_warnings = self._warning_count()
        self._start_state = self.get_state()
        self._root_filter.reset()
        self._finger_filter.reset()
        if self.fixed_object_pose:
            self._fixed_pose[:] = self._noisy_object_pose()
        obs = self._get_obs()
        _, success, stage1, stage2 = self._evaluate()
        return obs, {"success": success, "stage1": stage1, "stage2": stage2, "unstable": False}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict]:
        """Apply a normalized action (palm twist + finger targets) for one control period."""
        a = self._action
        a[:] = action  # also converts float32 -> float64
        np.maximum(a, -1.0, out=a)
        np.minimum(a, 1.0, out=a)
        if self._teleop_active:
            self._end_teleop()
        d = self.data
        jac = self._jac if self._jac is not None else self._palm.jacobian(d)
        # The twist scaled by the control period: the solve gives the target increment.
        twist = self._twist
        np.multiply(a[:6], self._twist_step, out=twist)
        dq = self._palm.joint_velocity(d, twist, jac, out=self._dq)
        dq += d.ctrl[self._root_act]
        d.ctrl[self._root_act] = self.clip_root_target(dq)
        if self._finger_ctrl is not None:
            # Contiguous finger actuators: write straight into data.ctrl (a view).
            fingers = self._finger_ctrl
            np.multiply(a[6:], self._finger_half, out=fingers)
            fingers += self._finger_mid
        else:
            d.ctrl[self._finger_act] = self._finger_mid + a[6:] * self._finger_half
        return self._advance()

    def step_joint_targets(
        self, root_target: np.ndarray, finger_targets: np.ndarray, confidence: float = 1.0
    ) -> tuple[np.ndarray, float, bool, bool, dict]:
        """One control period of teleoperation with absolute targets (the paper's control).

        ``root_target``: the wrist pose in the world, ``[x, y, z, qw, qx, qy, qz]``
        (7,), or the root joint values (6,). ``finger_targets``: one value per
        finger actuator (for the customized hand: every finger joint, in
        ``hand.finger_joints`` order), rad. ``confidence`` in [0, 1] scales the
        finger P gains. Targets are low-pass filtered (``teleop_filter_hz``).
        Returns what :meth:`step` returns; a later :meth:`step` goes back to
        nominal gains. Note: called on the raw env, it bypasses the TimeLimit wrapper.
        """
        if self._pd is None:
            self._pd = ConfidenceWeightedPD(self.model, self._finger_act_ids)
        root_target = np.asarray(root_target, dtype=float)
        fingers = np.asarray(finger_targets, dtype=float)
        if fingers.shape != (len(self._finger_act_ids),):
            raise UserError(f"finger_targets must have shape ({len(self._finger_act_ids)},), got {fingers.shape}")
        if root_target.shape == (7,):
            root_q = self._wrist_pose_to_root(root_target[:3], root_target[3:])
        elif root_target.shape == (6,):
            root_q = root_target
        else:
            raise UserError(f"root_target must be a pose (7,) or root joint values (6,), got {root_target.shape}")
        d = self.data
        if self._root_filter.value is not None and self.hand.mounting == "flying":
            # Unwrap the Euler angles next to the filter state so the filter never swings a full turn.
            prev = self._root_filter.value[3:]
            root_q = root_q.copy()
            root_q[3:] = prev + (root_q[3:] - prev + math.pi) % (2 * math.pi) - math.pi
        root_f = self._root_filter(root_q)
        finger_f = self._finger_filter(np.clip(fingers, self._finger_lo, self._finger_hi))
        self._pd.apply(self.model, d, confidence, self._finger_filter.rate)
        self._teleop_active = True
        d.ctrl[self._root_act] = self.clip_root_target(root_f.copy())  # the filter keeps its own state
        d.ctrl[self._finger_act] = finger_f
        return self._advance()

    def render(self) -> np.ndarray | None:
        """An RGB image (H, W, 3) from ``render_camera`` when ``render_mode == "rgb_array"``."""
        if self.render_mode is None:
            gymnasium.logger.warn("render() called without a render_mode; pass render_mode='rgb_array'")
            return None
        if self._renderer is None:
            # The context reads the shadow map size and sample count when it is made.
            quality = self.model.vis.quality
            quality.shadowsize, quality.offsamples = RENDER_QUALITY[self.render_quality]
            self._renderer = offscreen_renderer(self.model, self.render_height, self.render_width)
        self._renderer.update_scene(self.data, camera=self.render_camera)
        return self._renderer.render()

    def close(self) -> None:
        """Free the renderer."""
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    # ------------------------------------------------------------------ internals
    def _advance(self) -> tuple[np.ndarray, float, bool, bool, dict]:
        m, d = self.model, self.data
        mujoco.mj_step(m, d, self.n_substeps)
        # mj_step leaves positions-derived quantities one substep behind qpos;
        # refreshing them (3 us) makes observations, rewards and the next palm
        # Jacobian functions of the state alone, so a replay from get_state() is exact.
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)
        self._jac = None
        unstable = False
        if self._warnings.sum() != self._n_warnings:
            # NaN / Inf / huge values (MuJoCo has already reset the data) or
            # overflowing buffers: the step is not to be trusted.
            unstable = True
            self.set_state(self._start_state)
        obs = self._get_obs()
        terms, success, stage1, stage2 = self._evaluate()
        info: dict[str, Any] = {"success": success, "stage1": stage1, "stage2": stage2, "unstable": unstable}
        if self.reward_type == "sparse":
            reward = 1.0 if success else 0.0
            info["reward_success"] = reward
        else:
            reward = 0.0
            for key, value in zip(self._term_keys, terms.values()):
                reward += value
                info[key] = value
        return obs, reward, False, unstable, info

    def _warning_count(self) -> int:
        return int(self._warnings.sum())

    def clip_root_target(self, target: np.ndarray) -> np.ndarray:
        """Clip root actuator targets (6,) to their limits and a flying wrist to the workspace; in place, returned."""
        np.maximum(target, self._root_lo, out=target)
        np.minimum(target, self._root_hi, out=target)
        if not self._root_rot_identity:
            # Slides along a turned root: map the wrist to the world, keep it in the box.
            world = self._root_origin + self._root_rot @ target[:3]
            np.maximum(world, self._ws_low, out=world)
            np.minimum(world, self._ws_high, out=world)
            target[:3] = self._root_rot.T @ (world - self._root_origin)
        return target

    _clip_root_target = clip_root_target  # the name retargeting used first

    def _wrist_pose_to_root(self, pos: np.ndarray, quat: np.ndarray) -> np.ndarray:
        """Root joint values that put the wrist frame at a world pose."""
        quat = quat / np.linalg.norm(quat)
        if self.hand.mounting == "flying":
            slides = self._root_rot.T @ (pos - self._root_origin)
            return np.r_[slides, euler_xyz_from_matrix(self._root_rot.T @ quat_to_mat(quat))]
        site = self.model.site(self.hand.extra.get("ee_site", self.hand.palm_site)).id
        q, _ = solve_pose_ik(
            self.model, site, self._root_qpos_ids, self._root_dof_ids, pos, quat,
            self.data.qpos[self._root_qpos_ids], iterations=20, qpos_base=self.data.qpos.copy(),
        )
        return q

    def _end_teleop(self) -> None:
        if self._pd is not None and self._teleop_active:
            self._pd.restore(self.model, self.data)
        self._teleop_active = False

    def _draw_dynamics(self) -> None:
        """Apply the dynamics scales (a range draws a fresh value from ``np_random``)."""
        m, nominal = self.model, self._nominal
        values = {}
        for name, scale in self.scales.items():
            values[name] = self.np_random.uniform(*scale) if isinstance(scale, tuple) else scale
        m.geom_friction[self._obj_geoms] = nominal["friction"] * values["object_friction"]
        m.body_mass[self._obj_bodies] = nominal["mass"] * values["object_density"]
        m.body_inertia[self._obj_bodies] = nominal["inertia"] * values["object_density"]
        # Position actuators: force = gain * ctrl + bias_p * q + bias_d * qdot, with
        # gain = kp = -bias_p and bias_d = -kd.
        m.actuator_gainprm[self._finger_act_ids, 0] = nominal["gain"] * values["finger_kp"]
        m.actuator_biasprm[self._finger_act_ids, 1] = nominal["bias_p"] * values["finger_kp"]
        m.actuator_biasprm[self._finger_act_ids, 2] = nominal["bias_d"] * values["finger_kd"]
        if self._pd is not None:
            self._pd.set_nominal(m)
        self.dynamics = values

    def _noisy_object_pose(self) -> np.ndarray:
        pose = np.empty(7)
        pose[:3] = self.data.xpos[self._object_body_id]
        pose[3:] = self.data.xquat[self._object_body_id]
        if self.object_pos_noise > 0:
            pose[:3] += self.np_random.normal(0.0, self.object_pos_noise, 3)
        if self.object_rot_noise > 0:
            rotvec = self.np_random.normal(0.0, self.object_rot_noise, 3)
            dq = np.empty(4)
            angle = float(np.linalg.norm(rotvec))
            mujoco.mju_axisAngle2Quat(dq, rotvec / angle if angle > 0 else np.array([1.0, 0, 0]), angle)
            q = np.empty(4)
            mujoco.mju_mulQuat(q, dq, pose[3:])
            pose[3:] = q
        return pose

    def _get_obs(self) -> np.ndarray:
        d, obs, sl = self.data, self._obs, self._obs_slices
        obs[sl[0]] = d.qpos[self._robot_qpos]
        obs[sl[1]] = d.site_xpos[self.palm_site_id]
        if self._jac is None:
            self._jac = self._palm.jacobian(d)
        qvel = self._root_qvel if self._root_qvel is not None else d.qvel[self._root_dof]
        mujoco.mju_mulMatVec(obs[sl[2]], self._jac, qvel)
        if self.fixed_object_pose:
            pos, quat = self._fixed_pose[:3], self._fixed_pose[3:]
        elif self._noisy:
            pose = self._noisy_object_pose()
            pos, quat = pose[:3], pose[3:]
        else:
            pos, quat = d.xpos[self._object_body_id], d.xquat[self._object_body_id]
        obs[sl[3]] = pos
        if quat[0] >= 0:  # q and -q are one rotation: report the one with w >= 0
            obs[sl[4]] = quat
        else:
            np.negative(quat, out=obs[sl[4]])
        self._fill_task_obs(obs)
        return obs.astype(np.float32)

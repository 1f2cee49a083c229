"""``ManyHandsEnv``: what every manyhands task environment shares.

The task classes in :mod:`manyhands.sim.tasks` add their objects, randomization,
observation tail, reward terms and success rules; everything else (scene, hand
control, dynamics options, observation noise, instability handling, state
access, rendering) lives here. The action mapping is
:class:`~manyhands.sim.action_codec.ActionCodec`; teleoperation with absolute
targets is :class:`~manyhands.sim.teleop_driver.TeleopDriver`, which wraps the env.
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
from manyhands.geometry import mat_to_euler_xyz, quat_to_mat
from manyhands.robots.base import PALM_ANGULAR_SPEED, RobotHand
from manyhands.robots.registry import build_hand
from manyhands.sim import observation
from manyhands.sim.action_codec import ActionCodec
from manyhands.sim.controllers import PalmVelocityController, solve_pose_ik
from manyhands.sim.dynamics import DynamicsRandomizer, Scale, check_scale
from manyhands.sim.rendering import check_image_size, offscreen_renderer
from manyhands.sim.scene import OPERATOR_CAMERA, PhysicsOptions, new_scene

# Offscreen render settings, (shadow map size, samples): on a CPU renderer (EGL on
# llvmpipe) "fast" takes about a third of "full"'s time (docs/teleop/README.md#speed).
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


class ManyHandsEnv(gymnasium.Env[np.ndarray, np.ndarray]):
    """Base class of the manyhands task environments (not registered itself).

    The class docstrings of the tasks are their specification; this one describes
    the parts they share.

    ## Action space
    ``Box(-1, 1, (6 + n_a,), float32)``, every entry normalized:

    | index | meaning | unit after scaling |
    |---|---|---|
    | 0-2 | palm linear velocity, world x, y, z (x 1.0 m/s) | m/s |
    | 3-5 | palm angular velocity, world x, y, z (x ``palm_angular_speed``: 1.57 rad/s, Flip mug 6 rad/s) | rad/s |
    | 6.. | finger position targets, one per *actuated* finger DoF (``hand.finger_actuators``), -1..1 over the actuator's ctrlrange | rad (or the actuator's unit) |

    ``action_codec`` (:class:`~manyhands.sim.action_codec.ActionCodec`) is this
    mapping, both ways; ``step`` decodes with it. The palm twist, times the
    control period, moves the root position targets: a flying hand's exactly, as
    a palm displacement and a rotation vector applied to the wrist pose of its
    targets, whose hinge angles stay continuous (nearest the previous ones; never
    wrapped or clipped at +-pi, so after more than a full turn a hinge can leave
    the observation bound of +-2 pi); the xArm6 + Allegro's through damped least
    squares on the palm site's Jacobian over its 6 arm joints. The targets are
    then clipped to the workspace (flying: a world box for the wrist; arm: the
    joint ranges). Coupled finger joints follow their masters in the model and
    take no action entries.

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
    :class:`~manyhands.sim.teleop_driver.TeleopDriver` wraps the env: absolute
    targets (a wrist pose or root joint values, plus every finger joint) and a
    confidence p in [0, 1], low-pass filtered (``teleop_filter_hz``, 5 Hz), drive
    u = p Kp e + Kd de/dt on the fingers through :meth:`step_targets`.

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
    | teleop_filter_hz | 5.0 | cutoff of the ``TeleopDriver``'s target filter (0 disables it); an env argument so a recording rebuilds its teleop |
    | hand_sensors | False | keep the hand model's own sensors (e.g. Adroit's touch sensors) in the scene; they cost time every substep and no observation uses them |

    ## For the later stages (recorder, replay, retargeting, sim2real)
    ``model``, ``data`` (MuJoCo), ``hand`` (the :class:`~manyhands.robots.base.RobotHand`),
    ``spec_scene`` (the scene's ``MjSpec``), ``control_dt``, ``dynamics`` (the
    scales drawn at the last reset), :meth:`get_state` / :meth:`set_state`
    (replay from a state is exact: observations are computed from refreshed
    kinematics; the dynamics scales live in the model, not the state, so replay
    in an env with the same ``dynamics``), :meth:`object_pose`, :meth:`palm_pose`, ``action_codec``,
    :meth:`step_targets`, :meth:`wrist_pose_to_root`, ``observation_layout``, ``object_body_id``,
    ``palm_site_id``, ``finger_actuator_ids``.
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
    # Palm angular speed of a unit action entry (rad/s); a task whose operators turn the wrist faster raises it.
    palm_angular_speed: ClassVar[float] = PALM_ANGULAR_SPEED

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
        if not (isinstance(teleop_filter_hz, (int, float)) and math.isfinite(teleop_filter_hz) and teleop_filter_hz >= 0):
            raise UserError(f"teleop_filter_hz must be a cutoff in Hz >= 0 (0: no filtering), got {teleop_filter_hz!r}")
        self.teleop_filter_hz = float(teleop_filter_hz)
        self.hand: RobotHand = hand if isinstance(hand, RobotHand) else build_hand(hand, **(hand_kwargs or {}))
        self.reward_type = reward_type
        self.render_mode = render_mode
        self.render_width, self.render_height, self.render_camera = int(render_width), int(render_height), render_camera
        check_image_size(self.render_width, self.render_height, "render_width/render_height")
        if render_quality not in RENDER_QUALITY:
            raise UserError(f"render_quality must be one of {sorted(RENDER_QUALITY)}, got {render_quality!r}")
        self.render_quality = render_quality
        self.scales: dict[str, Scale] = {
            "object_friction": check_scale("object_friction_scale", object_friction_scale),
            "object_density": check_scale("object_density_scale", object_density_scale),
            "finger_kp": check_scale("finger_kp_scale", finger_kp_scale),
            "finger_kd": check_scale("finger_kd_scale", finger_kd_scale),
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

        n_act = self.action_codec.n_actions
        self.action_space = spaces.Box(-1.0, 1.0, (n_act,), dtype=np.float32)
        parts = observation.shared_parts(self.model, self.hand) + self._task_obs_parts()
        self._layout, obs_low, obs_high = observation.layout(parts)
        self.observation_space = spaces.Box(obs_low, obs_high, dtype=np.float32)
        self._action = np.zeros(n_act)
        self._warnings = self.data.warning.number  # a view: MuJoCo's warning counters
        self._dq = np.zeros(6)
        self._noisy = self.object_pos_noise > 0 or self.object_rot_noise > 0
        self._fixed_pose = np.zeros(7)
        self._index_step()
        self._term_keys = tuple("reward_" + k for k in self._evaluate()[0])
        self._renderer: mujoco.Renderer | None = None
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
        """Write the task's entries into its slice of the observation (used when ``_task_obs_views`` gives None)."""

    def _task_obs_views(self) -> list[np.ndarray] | None:
        """Arrays that always hold the task's observation parts, in order (views of ``data``; asked once), or None."""
        return None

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

        self.action_codec = ActionCodec.from_model(
            m, hand, self.control_dt, np.asarray(self.workspace_low), np.asarray(self.workspace_high),
            angular_speed=self.palm_angular_speed,
        )
        self.palm_site_id = m.site(hand.palm_site).id
        self._palm = PalmVelocityController(m, self.palm_site_id, self._root_dof_ids)
        self._contact_sensor = m.sensor("hand_object_contact").adr[0]
        self._jac: np.ndarray | None = None  # palm Jacobian of the current state, when known
        if hand.mounting == "flying":  # the root frame, for wrist poses
            root = m.body(hand.root_body).id
            self._root_origin, self._root_rot = m.body_pos[root].copy(), quat_to_mat(m.body_quat[root])

    def _index_step(self) -> None:
        """The per-step path's views of ``data`` and buffers, made once (MjData's arrays stay where they are)."""
        d, lay, codec = self.data, self._layout, self.action_codec
        self._action_twist, self._action_fingers = self._action[:6], self._action[6:]  # views of the clipped action
        # The action bounds as 0-d arrays: a Python float costs a ufunc about a microsecond more.
        self._lower, self._upper = np.array(-1.0), np.array(1.0)
        self._root_ctrl = d.ctrl[self._root_act] if isinstance(self._root_act, slice) else None
        # A flying hand without a turned frame decodes its twist on plain floats (ActionCodec.flying_targets).
        self._flying_targets = (codec.flying is not None and codec.root_frame is None and self._root_ctrl is not None)
        self._finger_ctrl = d.ctrl[self._finger_act] if isinstance(self._finger_act, slice) else None
        self._finger_buf = np.zeros(codec.n_fingers)
        self._root_qvel = d.qvel[self._root_dof] if isinstance(self._root_dof, slice) else None  # a view, if consecutive
        # Observation: one concatenation of views of data and buffers (the palm velocity, a noisy pose;
        # joints in more than a few runs of qpos are gathered into one), observation.Sources.
        runs = observation.runs(self._robot_qpos_ids)
        self._robot_qpos_buf = None if len(runs) <= 8 else np.zeros(len(self._robot_qpos_ids))
        qpos = [d.qpos[r] for r in runs] if self._robot_qpos_buf is None else [self._robot_qpos_buf]
        self._palm_vel = np.zeros(6)
        self._pose_buf = np.zeros(7)
        pose = self._fixed_pose if self.fixed_object_pose else self._pose_buf if self._noisy else None
        pos, quat = ((d.xpos[self._object_body_id], d.xquat[self._object_body_id]) if pose is None
                     else (pose[:3], pose[3:]))
        parts = [("robot_qpos", qpos), ("palm_pos", [d.site_xpos[self.palm_site_id]]), ("palm_vel", [self._palm_vel]),
                 ("object_pos", [pos]), ("object_quat", [quat])]
        task_views = self._task_obs_views()
        if task_views is not None:
            parts += [(k, [v]) for k, v in zip([k for k in lay if k not in dict(parts)], task_views, strict=True)]
        self._observe = observation.Sources(lay, parts, quat, self.observation_space.shape[0],
                                            self._fill_task_obs if task_views is None else None)

    def _index_object(self) -> None:
        m = self.model
        self._object_body_id = m.body(self._object_body).id
        body_ids = self._object_body_ids()
        self._obj_bodies = np.asarray(body_ids, dtype=np.intp)
        colliding = (m.geom_contype | m.geom_conaffinity) > 0
        self._obj_geoms = np.flatnonzero(np.isin(m.geom_bodyid, self._obj_bodies) & colliding)
        self._dynamics_rng: np.random.Generator | None = None
        self._randomizer = DynamicsRandomizer(m, self.scales, self._obj_geoms, self._obj_bodies, self._finger_act_ids)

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
        codec = self.action_codec
        self._init_ctrl[self._finger_act_ids] = np.clip(
            d.actuator_length[self._finger_act_ids], codec.finger_low, codec.finger_high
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

    @property
    def finger_actuator_ids(self) -> np.ndarray:
        """Actuator ids of the action's finger entries, in ``hand.finger_actuators`` order."""
        return self._finger_act_ids.copy()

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
        mujoco.mj_resetData(m, d)
        if seed is not None or self._dynamics_rng is None:
            # The scales come from a stream of their own, spawned from the seed's: a seed's scene
            # (object, target) is the same with or without dynamics ranges, so a recorded demo's
            # scene and a fixed set of evaluation scenes stay what they are under randomization.
            self._dynamics_rng = np.random.default_rng(self.np_random.bit_generator.seed_seq.spawn(1)[0])
        self.dynamics = self._randomizer.draw(m, self._dynamics_rng)  # the scales, a range drawn afresh
        d.qpos[self._robot_qpos_ids] = self._init_robot_qpos
        d.ctrl[:] = self._init_ctrl
        self._reset_task()
        mujoco.mj_forward(m, d)
        if options and options.get("state") is not None:
            self.set_state(options["state"])
        self._jac = None
        self._n_warnings = self._warning_count()
        self._start_state = self.get_state()
        if self.fixed_object_pose:
            self._fixed_pose[:] = self._noisy_object_pose()
        obs = self._get_obs()
        _, success, stage1, stage2 = self._evaluate()
        return obs, {"success": success, "stage1": stage1, "stage2": stage2, "unstable": False}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict]:
        """Apply a normalized action (palm twist + finger targets) for one control period."""
        self._apply_action(action)
        return self._advance()

    def _apply_action(self, action: np.ndarray) -> None:
        """Decode ``action`` into the actuator targets in ``data.ctrl``."""
        a = self._action
        try:
            np.maximum(action, self._lower, out=a)  # also converts float32 -> float64
        except (ValueError, TypeError):  # an action numpy only broadcasts by assignment, e.g. of shape (1, n)
            a[:] = action
            np.maximum(a, self._lower, out=a)
        np.minimum(a, self._upper, out=a)
        d, codec = self.data, self.action_codec
        if self._flying_targets:  # the same numbers as decode_root, on plain floats (no array op per entry)
            self._root_ctrl[:] = codec.flying_targets(self._action_twist.tolist(), self._root_ctrl.tolist())
        else:
            jac = self._jac if self._jac is not None else self._palm.jacobian(d)
            d.ctrl[self._root_act] = codec.decode_root(a, d.ctrl[self._root_act], jac, out=self._dq)
        if self._finger_ctrl is not None:  # contiguous finger actuators: straight into data.ctrl (a view)
            codec.decode_finger_entries(self._action_fingers, out=self._finger_ctrl)
        else:
            d.ctrl[self._finger_act] = codec.decode_finger_entries(self._action_fingers, out=self._finger_buf)

    def step_targets(
        self, root_targets: np.ndarray, finger_targets: np.ndarray
    ) -> tuple[np.ndarray, float, bool, bool, dict]:
        """One control period towards absolute actuator targets; returns what :meth:`step` returns.

        ``root_targets`` (6,) are clipped as an action's are (root limits, the
        workspace), a flying wrist's hinge angles also to +-pi
        (:meth:`ActionCodec.clip_absolute_root`); ``finger_targets`` (one per
        finger actuator) are used as given.
        Called on the raw env, it bypasses the TimeLimit wrapper.
        """
        root = np.array(root_targets, dtype=float)
        fingers = np.asarray(finger_targets, dtype=float)
        if root.shape != (6,) or fingers.shape != (self.action_codec.n_fingers,):
            raise UserError(f"targets must have shapes (6,) and ({self.action_codec.n_fingers},), "
                            f"got {root.shape} and {fingers.shape}")
        d = self.data
        d.ctrl[self._root_act] = self.action_codec.clip_absolute_root(root)
        d.ctrl[self._finger_act] = fingers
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
        self._simulate()
        return self._outcome()

    def _simulate(self) -> None:
        """One control period of physics from the targets in ``data.ctrl``."""
        m, d = self.model, self.data
        mujoco.mj_step(m, d, self.n_substeps)
        # mj_step leaves positions-derived quantities one substep behind qpos;
        # refreshing them (cheap next to the step) makes observations, rewards and the next palm
        # Jacobian functions of the state alone, so a replay from get_state() is exact.
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)

    def _outcome(self) -> tuple[np.ndarray, float, bool, bool, dict]:
        """What ``step`` returns for the state :meth:`_simulate` reached (the state reset if it went unstable)."""
        self._jac = None
        unstable = False
        if sum(self._warnings.tolist()) != self._n_warnings:  # _warning_count(), a call less
            # NaN / Inf / huge values (MuJoCo has already reset the data) or
            # overflowing buffers: the step is not to be trusted.
            unstable = True
            # MuJoCo's own reset on a bad state clears the counters before it counts that
            # warning, so a second instability would count 1 again and go unseen: start from 0.
            self._warnings[:] = 0
            self.set_state(self._start_state)
        obs = self._get_obs()
        terms, success, stage1, stage2 = self._evaluate()
        info: dict[str, Any] = {"success": success, "stage1": stage1, "stage2": stage2, "unstable": unstable}
        if self.reward_type == "sparse":
            reward = 1.0 if success else 0.0
            info["reward_success"] = reward
        else:
            values = terms.values()
            info.update(zip(self._term_keys, values))
            reward = 0.0
            for value in values:  # summed in the terms' order, as before
                reward += value
        return obs, reward, False, unstable, info

    def _warning_count(self) -> int:
        # A sum of the Python ints: a tenth of the time of numpy's reduction on these 8 strided counters.
        return sum(self._warnings.tolist())

    def wrist_pose_to_root(self, pos: np.ndarray, quat: np.ndarray) -> np.ndarray:
        """Root joint values (6,) that put the wrist frame at a world pose (a flying root's hinges: x-y-z Euler angles)."""
        quat = quat / np.linalg.norm(quat)
        if self.hand.mounting == "flying":
            slides = self._root_rot.T @ (pos - self._root_origin)
            return np.r_[slides, mat_to_euler_xyz(self._root_rot.T @ quat_to_mat(quat))]
        site = self.model.site(self.hand.extra.get("ee_site", self.hand.palm_site)).id
        q, _ = solve_pose_ik(
            self.model, site, self._root_qpos_ids, self._root_dof_ids, pos, quat,
            self.data.qpos[self._root_qpos_ids], iterations=20, qpos_base=self.data.qpos.copy(),
        )
        return q

    def _noisy_object_pose(self) -> np.ndarray:
        d, body = self.data, self._object_body_id
        return observation.noisy_pose(d.xpos[body], d.xquat[body], self.np_random, self.object_pos_noise,
                                      self.object_rot_noise)

    def _get_obs(self) -> np.ndarray:
        d = self.data
        if self._robot_qpos_buf is not None:  # mode="clip": no bounds-check copy (the indices are valid)
            d.qpos.take(self._robot_qpos_ids, out=self._robot_qpos_buf, mode="clip")
        if self._jac is None:
            self._jac = self._palm.jacobian(d)
        qvel = self._root_qvel if self._root_qvel is not None else d.qvel[self._root_dof]
        mujoco.mju_mulMatVec(self._palm_vel, self._jac, qvel)
        if self._noisy and not self.fixed_object_pose:
            self._pose_buf[:] = self._noisy_object_pose()
        return self._observe()


def step_batch(envs: Sequence[ManyHandsEnv], actions: Sequence[np.ndarray]) -> list[tuple]:
    """``env.step(action)`` of each env (distinct envs that keep this ``step``), the same numbers, in phases.

    Every env's decoding, then every env's physics, then every observation and reward:
    a phase's Python stays in the caches from one env to the next, where the physics
    between two steps evicts it (a third of the envs' own work; docs/learning/README.md).
    """
    for env, action in zip(envs, actions, strict=True):
        env._apply_action(action)
    for env in envs:
        env._simulate()
    return [env._outcome() for env in envs]

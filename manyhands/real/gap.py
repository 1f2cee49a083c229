"""The reality-gap twin: the task's scene as the real setup, with physics and sensing outside the training ranges.

:class:`RealityGap` holds every deliberate difference from the env a policy was
trained in (docs/sim2real/deploy.md names each value and why it lies beyond the
domain randomization). :class:`TwinScene` builds the task env's own scene (table,
object, target marker, the xarm6_allegro on its base), applies the gap to a copy,
and steps it in real time as a :class:`~manyhands.real.twin.Twin`, so the real
drivers and the safety layer run against it unchanged (:mod:`manyhands.real.twin_rig`).

The policy never sees the simulator's object state: :meth:`TwinScene.depth` renders
the scene from a depth camera placed where the calibration says, but off by the
gap's extrinsic error, and adds :class:`~manyhands.real.synthetic_depth.D435Noise`;
:class:`~manyhands.real.perception.ObjectPoseEstimator` turns that into the pose.
:meth:`TwinScene.true_object_pose` is for judging success only.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Self

import mujoco
import numpy as np

from manyhands.errors import UserError
from manyhands.geometry import axis_angle_quat, quat_to_mat
from manyhands.real.calibration import CameraIntrinsics, rigid
from manyhands.real.synthetic_depth import _MJ_TO_CV, CAMERA_POS, CAMERA_TARGET, D435Noise, d435_intrinsics
from manyhands.real.twin import Twin, TwinConfig, TwinGap
from manyhands.sim.dynamics import refresh_mass_constants
from manyhands.sim.scene import look_at_quat

TWIN_CAMERA = "twin_depth"


@dataclass(frozen=True)
class RealityGap:
    """The twin's differences from training (the DR ranges it exceeds: docs/sim2real/deploy.md)."""

    command_latency: tuple[float, float] = (0.030, 0.060)  # s, each command's delay, in order
    arm_kp_scale: float = 0.35  # arm servo stiffness: a slower arm than the model's
    hand_torque_scale: float = 0.4  # N m per PWM count vs assumed: weaker finger motors, slower PD
    hand_friction: float = 0.02  # N m dry friction on each finger joint (the model has none)
    hand_damping_scale: float = 2.0
    object_mass_scale: float = 2.5  # heavier object (training's density scales reach 2.0)
    object_friction_scale: float = 0.35  # slipperier object (training's friction scales go down to 0.5)
    cone: str = "pyramidal"  # training: elliptic
    solver_iterations: int = 15  # training: 50 (ls 20)
    warmstart: bool = True  # training: off
    contact_timeconst: float = 0.01  # s, contact solref time constant (MuJoCo's default 0.02)
    camera_noise: D435Noise = field(default_factory=lambda: replace(D435Noise(), subpixel=0.12, dropout=0.04))
    camera_offset: tuple[float, float, float] = (0.004, -0.003, 0.003)  # m, true camera - calibrated camera
    camera_tilt_deg: float = 0.8  # true camera turned this far from the calibrated one (about x of the camera)
    seed: int = 0

    def __post_init__(self) -> None:
        lo, hi = self.command_latency
        if not 0 <= lo <= hi:
            raise UserError(f"reality gap command_latency must be (low, high) with 0 <= low <= high, got {lo}, {hi}")
        if self.cone not in ("pyramidal", "elliptic"):
            raise UserError(f"reality gap cone must be pyramidal or elliptic, got {self.cone!r}")
        for name in ("object_mass_scale", "object_friction_scale", "contact_timeconst"):
            if not getattr(self, name) > 0:
                raise UserError(f"reality gap {name} must be positive, got {getattr(self, name)!r}")
        if not (isinstance(self.solver_iterations, int) and self.solver_iterations >= 1):
            raise UserError(f"reality gap solver_iterations must be a whole number >= 1, got {self.solver_iterations!r}")

    def twin_gap(self) -> TwinGap:
        """The robot's part of the gap, for :class:`~manyhands.real.twin.Twin`."""
        lo, hi = self.command_latency
        return TwinGap(hand_torque_scale=self.hand_torque_scale, hand_friction=self.hand_friction,
                       hand_damping_scale=self.hand_damping_scale, arm_kp_scale=self.arm_kp_scale,
                       command_latency=lo, latency_jitter=hi - lo, seed=self.seed)


NO_GAP = RealityGap(command_latency=(0.0, 0.0), arm_kp_scale=1.0, hand_torque_scale=1.0, hand_friction=0.0,
                    hand_damping_scale=1.0, object_mass_scale=1.0, object_friction_scale=1.0, cone="elliptic",
                    solver_iterations=50, warmstart=False, contact_timeconst=0.02, camera_offset=(0.0, 0.0, 0.0),
                    camera_tilt_deg=0.0)


def calibrated_camera(intrinsics: CameraIntrinsics | None = None) -> tuple[CameraIntrinsics, np.ndarray]:
    """The camera as calibration gives it: D435 depth intrinsics and camera-to-world (OpenCV axes, table frame)."""
    k = intrinsics or d435_intrinsics()
    quat = look_at_quat(CAMERA_POS, CAMERA_TARGET)
    return k, rigid(quat_to_mat(quat) @ _MJ_TO_CV, CAMERA_POS)


class TwinScene:
    """A task env's scene stepped in real time as the hardware, the gap applied; see the module docstring.

    ``env``: the raw task env (``gym.make(...).unwrapped``) whose ``spec_scene`` is copied;
    its model and data are left alone.
    """

    def __init__(self, env, gap: RealityGap = RealityGap(), arm_q0=None, hand_q0=None) -> None:
        self.gap = gap
        self.intrinsics, self.camera_to_world = calibrated_camera()
        spec = env.spec_scene.copy()
        opt = spec.option
        opt.cone = mujoco.mjtCone.mjCONE_PYRAMIDAL if gap.cone == "pyramidal" else mujoco.mjtCone.mjCONE_ELLIPTIC
        opt.iterations = gap.solver_iterations
        if gap.warmstart:
            opt.disableflags &= ~int(mujoco.mjtDisableBit.mjDSBL_WARMSTART)
        k = self.intrinsics
        glob = spec.visual.global_
        glob.offwidth, glob.offheight = max(glob.offwidth, k.width), max(glob.offheight, k.height)
        spec.visual.map.znear = 0.01  # of the extent: depth stays precise at 0.3-2 m
        pos, quat = self._true_camera()
        spec.worldbody.add_camera(name=TWIN_CAMERA, pos=list(pos), quat=list(quat),
                                  fovy=math.degrees(2.0 * math.atan(0.5 * k.height / k.fy)))
        config = TwinConfig(gap=gap.twin_gap(),
                            arm_q0=tuple(arm_q0) if arm_q0 is not None else TwinConfig().arm_q0,
                            hand_q0=None if hand_q0 is None else tuple(hand_q0))
        self.twin = Twin(config, spec=spec)
        m = self.twin.model
        # The object's own bodies and geoms (every task names its object body "object").
        obj = m.body("object").id
        geoms = np.flatnonzero(m.geom_bodyid == obj)
        m.body_mass[obj] *= gap.object_mass_scale
        m.body_inertia[obj] *= gap.object_mass_scale
        refresh_mass_constants(m, mujoco.MjData(m))  # else the object keeps its compiled mass matrix
        m.geom_friction[geoms, 0] *= gap.object_friction_scale
        m.geom_solref[:, 0] = gap.contact_timeconst
        self.object_joint = "object_joint"
        self._render_data = mujoco.MjData(m)
        self._renderer = None
        self._rng = np.random.default_rng(gap.seed)

    def _true_camera(self) -> tuple[np.ndarray, np.ndarray]:
        """The camera's real pose: the calibrated one moved and turned by the gap's extrinsic error."""
        pos = np.asarray(CAMERA_POS, float) + np.asarray(self.gap.camera_offset, float)
        quat = look_at_quat(CAMERA_POS, CAMERA_TARGET)
        tilt = axis_angle_quat(np.array([1.0, 0.0, 0.0]), math.radians(self.gap.camera_tilt_deg))
        from manyhands.geometry import quat_mul

        return pos, quat_mul(quat, tilt)

    # ------------------------------------------------------------------ sensing
    def depth(self) -> np.ndarray:
        """A D435-like depth frame (float32 m, 0: no data) of the scene as it is now."""
        if self._renderer is None:
            from manyhands.sim.rendering import offscreen_renderer

            self._renderer = offscreen_renderer(self.twin.model, self.intrinsics.height, self.intrinsics.width)
            self._renderer.enable_depth_rendering()
        d = self._render_data
        self.twin.snapshot(d)
        mujoco.mj_kinematics(self.twin.model, d)
        mujoco.mj_camlight(self.twin.model, d)
        self._renderer.update_scene(d, camera=TWIN_CAMERA)
        exact = np.asarray(self._renderer.render(), dtype=np.float32)
        return self.gap.camera_noise.apply(exact, self.intrinsics.fx, self._rng)

    # ------------------------------------------------------------------ setup and judging
    def place_object(self, pos, quat) -> None:
        """Put the object at a pose on the table (the episode's setup)."""
        self.twin.place_free_body(self.object_joint, pos, quat)

    def true_object_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """Where the object really is: for judging success, never for the policy."""
        return self.twin.body_pose("object")

    def close(self) -> None:
        """Release the GL context (the twin is closed by its rig)."""
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

"""Scene assembly for any registered hand: table, floor, lights, cameras, hand placement.

World layout (metres, z up): the table top is the plane z = 0 (a collision
plane, drawn as a 1.2 x 1.2 m board) with its centre at the origin; the operator stands at -x and looks along +x, so a right hand held
palm down over the table has its wrist frame aligned with the world (the frame
convention of :mod:`manyhands.robots.base`). Objects are placed around the
origin; a flying hand is put where the task wants the wrist; an arm-mounted hand
has its arm base on the table's near right corner (:data:`DEFAULT_ARM_BASE`), or
where its task puts it (:class:`ArmBase`, :func:`place_arm_base`).

The scene is built into a copy of the hand's own spec (no ``attach``), so every
name of the hand stays exactly as :class:`~manyhands.robots.base.RobotHand` lists it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import mujoco
import numpy as np

from manyhands.geometry import mat_to_quat
from manyhands.robots.base import RobotHand

TABLE_HALF_SIZE = (0.60, 0.60, 0.025)  # table top box, half extents (m)
TABLE_HEIGHT = 0.75  # table top above the floor
# An arm-mounted hand's base stands on the operator's right, at the table's near
# corner, turned towards the table centre (out of the operator camera's view).
ARM_BASE_POS = (-0.40, -0.45, 0.0)
ARM_BASE_YAW = float(np.arctan2(0.45, 0.40))
OPERATOR_CAMERA = "operator"
SIDE_CAMERA = "side"
TOP_CAMERA = "top"
TABLE_FRICTION = (0.8, 0.005, 0.0001)


@dataclass(frozen=True)
class PhysicsOptions:
    """Solver settings of every task scene (from the feasibility run, docs/feasibility.md)."""

    timestep: float = 0.004
    iterations: int = 50
    ls_iterations: int = 20
    integrator: mujoco.mjtIntegrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    cone: mujoco.mjtCone = mujoco.mjtCone.mjCONE_ELLIPTIC
    # Newton converges in 2-4 iterations from the smooth acceleration in these
    # scenes; the warm start's extra cost evaluation per substep did not pay for
    # itself (same solution within the solver tolerance; timings and the script
    # that measures them: docs/tasks/README.md#solver-settings).
    warmstart: bool = False
    # MuJoCo's "auto" picks dense constraint Jacobians below 60 DoFs, but the
    # 57-DoF customized hand's rows are mostly zeros, so sparse ones were chosen
    # (same solution; docs/tasks/README.md#solver-settings).
    jacobian: mujoco.mjtJacobian = mujoco.mjtJacobian.mjJAC_SPARSE


@dataclass(frozen=True)
class ArmBase:
    """Where an arm-mounted hand's base stands in a task scene: on the table plane, turned about z.

    The scene is the one home of this pose: the env's start pose (IK from the arm's
    home key), the translation's arm base frame, the real twin (a copy of the env's
    ``spec_scene``) and the deploy's observation (forward kinematics on the env's
    model) all read it from the scene's base body, never from this class or a constant.
    A task whose demos the default base cannot reach gives its own (Flip mug).
    """

    pos: tuple[float, float, float] = ARM_BASE_POS  # m, world; z = 0 stands it on the table top
    yaw: float = ARM_BASE_YAW  # rad about world z: the base's x axis (the arm's home direction)

    def __post_init__(self) -> None:
        if len(self.pos) != 3 or not all(math.isfinite(float(v)) for v in self.pos):
            raise ValueError(f"ArmBase.pos must be 3 finite numbers (m), got {self.pos!r}")
        if not math.isfinite(float(self.yaw)):
            raise ValueError(f"ArmBase.yaw must be a finite angle (rad), got {self.yaw!r}")

    @property
    def quat(self) -> np.ndarray:
        """The base's orientation, w-x-y-z."""
        return yaw_quat(self.yaw)


DEFAULT_ARM_BASE = ArmBase()


def yaw_quat(yaw: float) -> np.ndarray:
    """Quaternion of a rotation by ``yaw`` about the world z axis."""
    return np.array([np.cos(0.5 * yaw), 0.0, 0.0, np.sin(0.5 * yaw)])


def look_at_quat(pos, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """Orientation of a MuJoCo camera at ``pos`` looking at ``target`` (cameras look along -z, y up)."""
    forward = np.asarray(target, dtype=float) - np.asarray(pos, dtype=float)
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, up)
    right /= np.linalg.norm(right)
    cam_up = np.cross(right, forward)
    return mat_to_quat(np.column_stack([right, cam_up, -forward]))


def top_level_body(spec: mujoco.MjSpec, body: mujoco.MjsBody) -> mujoco.MjsBody:
    """The ancestor of ``body`` that hangs directly from the world body."""
    world = spec.worldbody
    while body.parent is not None and body.parent.name != world.name:
        body = body.parent
    return body


def arm_base_body(spec: mujoco.MjSpec, hand: RobotHand) -> mujoco.MjsBody:
    """The top-level body of an arm-mounted hand in ``spec``: its arm's base."""
    if hand.mounting != "arm":
        raise ValueError(f"hand {hand.name!r} is {hand.mounting}, it has no arm base")
    return top_level_body(spec, spec.site(hand.palm_site).parent)


def place_arm_base(spec: mujoco.MjSpec, hand: RobotHand, base: ArmBase) -> None:
    """Stand an arm-mounted hand's base at ``base`` in a scene spec (before it is compiled)."""
    body = arm_base_body(spec, hand)
    body.pos = np.asarray(base.pos, dtype=float)
    body.quat = base.quat


def new_scene(
    hand: RobotHand,
    wrist_pos,
    wrist_quat=(1.0, 0.0, 0.0, 0.0),
    physics: PhysicsOptions = PhysicsOptions(),
    width: int = 640,
    height: int = 480,
    keep_hand_sensors: bool = False,
) -> mujoco.MjSpec:
    """A scene spec holding ``hand`` (copied), the table, lights and cameras.

    A flying hand's root body (the wrist frame) is put at ``wrist_pos`` /
    ``wrist_quat``; an arm-mounted hand's base goes to :data:`DEFAULT_ARM_BASE`
    (a task that needs it elsewhere moves it with :func:`place_arm_base` in its
    ``_build_task``; the env then solves for the arm pose that puts the wrist
    there). Skyboxes of the hand's model are dropped for the scene's own, and so
    are its sensors unless ``keep_hand_sensors``.
    """
    spec = hand.spec.copy()
    spec.modelname = f"{hand.name}_scene"
    opt = spec.option
    opt.timestep = physics.timestep
    opt.integrator = physics.integrator
    opt.cone = physics.cone
    opt.iterations = physics.iterations
    opt.ls_iterations = physics.ls_iterations
    opt.noslip_iterations = 0
    opt.jacobian = physics.jacobian
    if not physics.warmstart:
        opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_WARMSTART)
    spec.compiler.autolimits = True

    if hand.mounting == "flying":
        root = spec.body(hand.root_body)
        root.pos = np.asarray(wrist_pos, dtype=float)
        root.quat = np.asarray(wrist_quat, dtype=float)
    else:
        place_arm_base(spec, hand, DEFAULT_ARM_BASE)
    if not keep_hand_sensors:
        # No task reads them and they cost time every substep (Adroit brings 61,
        # touch sensors among them); the tasks add the sensors they use.
        for sensor in list(spec.sensors):
            spec.delete(sensor)
    # The scene brings its own sky; a hand model's skybox (Shadow's is green) would win.
    for texture in list(spec.textures):
        if texture.type == mujoco.mjtTexture.mjTEXTURE_SKYBOX:
            spec.delete(texture)

    _add_visual_settings(spec, width, height)
    _add_table(spec)
    _add_lights_and_cameras(spec)
    return spec


def _add_visual_settings(spec: mujoco.MjSpec, width: int, height: int) -> None:
    glob = spec.visual.global_
    glob.offwidth = max(int(width), glob.offwidth)
    glob.offheight = max(int(height), glob.offheight)
    spec.visual.headlight.ambient = [0.3, 0.3, 0.3]
    spec.visual.headlight.diffuse = [0.4, 0.4, 0.4]
    spec.visual.headlight.specular = [0.1, 0.1, 0.1]
    spec.add_texture(
        name="scene_sky", type=mujoco.mjtTexture.mjTEXTURE_SKYBOX, builtin=mujoco.mjtBuiltin.mjBUILTIN_GRADIENT,
        rgb1=[0.55, 0.65, 0.75], rgb2=[0.1, 0.12, 0.15], width=64, height=64,
    )
    spec.add_texture(
        name="scene_floor", type=mujoco.mjtTexture.mjTEXTURE_2D, builtin=mujoco.mjtBuiltin.mjBUILTIN_CHECKER,
        rgb1=[0.25, 0.27, 0.30], rgb2=[0.20, 0.22, 0.25], width=64, height=64,
    )
    floor = spec.add_material(name="scene_floor", texrepeat=[6, 6], reflectance=0.05)
    floor.textures[mujoco.mjtTextureRole.mjTEXROLE_RGB] = "scene_floor"


def _add_table(spec: mujoco.MjSpec) -> None:
    # The table top collides as a plane: plane-primitive contacts are analytic
    # (a can rests on 3 still contacts, where a box top needs 4 jittering
    # general-convex ones at 7x the collision cost). The plane is unbounded; the
    # workspace keeps objects well inside the drawn top. Everything else of the
    # table (and the floor) is visual only.
    world = spec.worldbody
    hx, hy, hz = TABLE_HALF_SIZE
    world.add_geom(
        name="table_top", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[hx, hy, 0.05], rgba=[0.0, 0.0, 0.0, 0.0],
        friction=TABLE_FRICTION, condim=4, group=3,
    )
    world.add_geom(
        name="table_board", type=mujoco.mjtGeom.mjGEOM_BOX, size=[hx, hy, hz], pos=[0.0, 0.0, -hz],
        rgba=[0.62, 0.50, 0.38, 1.0], contype=0, conaffinity=0,
    )
    world.add_geom(
        name="floor", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[2.0, 2.0, 0.05], pos=[0, 0, -TABLE_HEIGHT],
        material="scene_floor", contype=0, conaffinity=0,
    )
    leg_h = 0.5 * (TABLE_HEIGHT - 2 * hz)
    for sx in (-1, 1):
        for sy in (-1, 1):
            world.add_geom(
                name=f"table_leg_{'n' if sx < 0 else 'p'}{'n' if sy < 0 else 'p'}", type=mujoco.mjtGeom.mjGEOM_BOX,
                size=[0.025, 0.025, leg_h], pos=[sx * (hx - 0.05), sy * (hy - 0.05), -2 * hz - leg_h],
                rgba=[0.45, 0.36, 0.28, 1.0], contype=0, conaffinity=0,
            )


def _add_lights_and_cameras(spec: mujoco.MjSpec) -> None:
    world = spec.worldbody
    world.add_light(
        name="key_light", type=mujoco.mjtLightType.mjLIGHT_DIRECTIONAL, pos=[-0.3, -0.3, 1.5],
        dir=[0.2, 0.2, -1.0], diffuse=[0.55, 0.55, 0.55], specular=[0.2, 0.2, 0.2], castshadow=True,
    )
    world.add_light(
        name="fill_light", pos=[0.6, 0.8, 1.2], dir=[-0.4, -0.5, -1.0], diffuse=[0.25, 0.25, 0.28], castshadow=False,
    )
    for name, pos, target in (
        (OPERATOR_CAMERA, (-0.58, 0.0, 0.50), (0.02, 0.0, 0.10)),
        (SIDE_CAMERA, (0.0, -0.95, 0.45), (0.0, 0.0, 0.12)),
        (TOP_CAMERA, (0.0, 0.0, 1.2), (0.0, 0.0, 0.0)),
    ):
        up = (1.0, 0.0, 0.0) if name == TOP_CAMERA else (0.0, 0.0, 1.0)
        world.add_camera(name=name, pos=list(pos), quat=look_at_quat(pos, target, up), fovy=50.0)

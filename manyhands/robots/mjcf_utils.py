"""Small helpers shared by the hand and arm builders (all on ``mujoco.MjSpec``).

They keep every model Menagerie-like: one root default class per robot with
nested ``visual`` (group 2, no contact, no mass) and ``collision`` (group 3,
primitives) classes; one class per joint type that sets the joint range and its
actuator's ``ctrlrange`` together; position actuators named ``<joint>_act``;
joint couplings as equality constraints so the physics honours them.

Poses follow MuJoCo's conventions: quaternions w-x-y-z, ``pos``/``quat`` of a
child expressed in its parent. URDF origins (xyz + fixed-axis roll-pitch-yaw)
map to a child body's ``pos``/``quat`` with :func:`rpy_to_quat`.
"""

from __future__ import annotations

import contextlib
import importlib.util
import warnings
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import mujoco
import numpy as np

from manyhands.errors import UserError
from manyhands.geometry import axis_angle_quat, mat_to_quat, quat_conj, quat_mul, quat_rotate

GROUP_VISUAL = 2
GROUP_COLLISION = 3
GROUP_SITE = 4

# Solver settings for a hand simulated on its own (values that worked for the
# customized hand in the feasibility run, docs/feasibility.md). Scenes may override them.
STANDALONE_TIMESTEP = 0.004
STANDALONE_ITERATIONS = 50

# Messages MuJoCo prints when we attach a model subtree with an empty prefix:
# we keep the source model's names on purpose and never save these specs as XML
# from the attached state (we copy the spec after attaching), so they are noise.
_BENIGN_ATTACH_WARNINGS = ("Attaching a spec with an empty prefix", "Attach conflict")


# --------------------------------------------------------------------------- poses
def rpy_to_quat(rpy: Sequence[float]) -> np.ndarray:
    """URDF roll-pitch-yaw (fixed axes x, then y, then z) to a w-x-y-z quaternion."""
    r, p, y = (float(a) for a in rpy)
    # Fixed-axis XYZ equals R = Rz(y) Ry(p) Rx(r).
    q = quat_mul(axis_angle_quat([0, 0, 1], y), axis_angle_quat([0, 1, 0], p))
    return quat_mul(q, axis_angle_quat([1, 0, 0], r))


def compose(pos_a, quat_a, pos_b, quat_b) -> tuple[np.ndarray, np.ndarray]:
    """Pose of frame b given in frame a, expressed in a's parent: T_a * T_b."""
    return np.asarray(pos_a, float) + quat_rotate(quat_a, pos_b), quat_mul(quat_a, quat_b)


def invert(pos, quat) -> tuple[np.ndarray, np.ndarray]:
    """Inverse of a rigid pose."""
    qi = quat_conj(quat)
    return -quat_rotate(qi, pos), qi


def parse_axis(text: str) -> np.ndarray:
    """Parse '+x', '-z', 'y' into a unit vector."""
    t = text.strip().lower()
    sign = -1.0 if t.startswith("-") else 1.0
    t = t.lstrip("+-")
    if t not in ("x", "y", "z"):
        raise UserError(f"axis {text!r}: expected one of +x, -x, +y, -y, +z, -z")
    v = np.zeros(3)
    v["xyz".index(t)] = sign
    return v


def wrist_mount(distal: Sequence[float], thumb: Sequence[float], wrist_pos=(0.0, 0.0, 0.0)):
    """Pose of a hand model's base frame inside our wrist frame.

    ``distal`` and ``thumb`` are the base-frame directions that point towards
    the fingers and towards the thumb; ``wrist_pos`` is where the wrist (our
    root origin) lies in base-frame coordinates. Returns (pos, quat) such that
    ``v_wrist = R v_base + pos`` maps distal -> +x, thumb -> +y, dorsal -> +z.
    """
    d = np.asarray(distal, float)
    t = np.asarray(thumb, float)
    d = d / np.linalg.norm(d)
    t = t - d * np.dot(t, d)  # tolerate a thumb direction that is not exactly orthogonal
    if np.linalg.norm(t) < 1e-9:
        raise UserError("the distal and thumb directions must not be parallel")
    t = t / np.linalg.norm(t)
    n = np.cross(d, t)
    rot = np.stack([d, t, n])  # rows: base-frame vectors of our x, y, z
    quat = mat_to_quat(rot)
    pos = -rot @ np.asarray(wrist_pos, float)
    return pos, quat


# --------------------------------------------------------------------------- classes
@dataclass
class HandClasses:
    """The default classes of one robot model."""

    main: mujoco.MjsDefault
    visual: mujoco.MjsDefault
    collision: mujoco.MjsDefault
    site: mujoco.MjsDefault


def prepare_spec(spec: mujoco.MjSpec, model_name: str) -> None:
    """Radians, auto limits and our standalone solver options on a new spec."""
    # MjSpec defaults to degrees (like MJCF); every figure we use is in radians.
    spec.compiler.degree = False
    spec.compiler.autolimits = True
    spec.modelname = model_name
    set_standalone_options(spec)


def set_standalone_options(spec: mujoco.MjSpec) -> None:
    """Options for simulating a hand on its own (scenes may override them)."""
    spec.option.timestep = STANDALONE_TIMESTEP
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    spec.option.cone = mujoco.mjtCone.mjCONE_ELLIPTIC
    spec.option.iterations = STANDALONE_ITERATIONS


def add_robot_classes(
    spec: mujoco.MjSpec,
    name: str,
    *,
    friction: Sequence[float] = (1.0, 0.005, 0.0001),
    condim: int = 4,
    armature: float = 0.001,
    damping: float = 0.01,
    visual_rgba: Sequence[float] = (0.2, 0.2, 0.2, 1.0),
    collision_rgba: Sequence[float] = (0.5, 0.6, 0.7, 0.4),
) -> HandClasses:
    """Add ``name``, ``name/visual``, ``name/collision`` and ``name/site`` default classes."""
    main = spec.add_default(name, spec.default)
    main.joint.armature = armature
    main.joint.damping = [damping, 0.0, 0.0]
    main.geom.friction = list(friction)
    main.geom.condim = condim

    visual = spec.add_default(f"{name}/visual", main)
    visual.geom.group = GROUP_VISUAL
    visual.geom.contype = 0
    visual.geom.conaffinity = 0
    visual.geom.density = 0.0  # inertia comes from the collision geoms only
    visual.geom.rgba = list(visual_rgba)

    collision = spec.add_default(f"{name}/collision", main)
    collision.geom.group = GROUP_COLLISION
    collision.geom.rgba = list(collision_rgba)

    site = spec.add_default(f"{name}/site", main)
    site.site.group = GROUP_SITE
    site.site.size = [0.005, 0.005, 0.005]
    site.site.rgba = [0.9, 0.2, 0.2, 0.6]
    return HandClasses(main, visual, collision, site)


def add_joint_class(
    spec: mujoco.MjSpec,
    parent: mujoco.MjsDefault,
    name: str,
    joint_range: Sequence[float],
    *,
    kp: float,
    dampratio: float = 1.0,
    forcerange: Sequence[float] | None = None,
    armature: float | None = None,
    damping: float | None = None,
) -> mujoco.MjsDefault:
    """One class per joint type: joint range and its position actuator (ctrlrange = range) together."""
    cls = spec.add_default(name, parent)
    cls.joint.range = list(joint_range)
    if armature is not None:
        cls.joint.armature = armature
    if damping is not None:
        cls.joint.damping = [damping, 0.0, 0.0]
    # dampratio: MuJoCo turns it into kv = 2*dampratio*sqrt(kp*M) with the joint's
    # reflected inertia at qpos0 (armature included), i.e. about critical damping.
    cls.actuator.set_to_position(kp=kp, dampratio=dampratio)
    cls.actuator.ctrlrange = list(joint_range)
    cls.actuator.ctrllimited = mujoco.mjtLimited.mjLIMITED_TRUE
    if forcerange is not None:
        cls.actuator.forcerange = list(forcerange)
        cls.actuator.forcelimited = mujoco.mjtLimited.mjLIMITED_TRUE
    return cls


# --------------------------------------------------------------------------- geometry
def box_volume(size: Sequence[float]) -> float:
    """Volume of a box given its half sizes."""
    return 8.0 * float(np.prod(size[:3]))


def capsule_volume(radius: float, half_length: float) -> float:
    """Volume of a capsule (radius, half length of its cylinder)."""
    return np.pi * radius**2 * (2.0 * half_length + 4.0 / 3.0 * radius)


def add_box(
    body: mujoco.MjsBody,
    classes: HandClasses,
    name: str,
    size: Sequence[float],
    pos: Sequence[float] = (0.0, 0.0, 0.0),
    quat: Sequence[float] = (1.0, 0.0, 0.0, 0.0),
    mass: float = 0.0,
    rgba: Sequence[float] | None = None,
) -> mujoco.MjsGeom:
    """A box link part (half sizes): collision geom carrying ``mass`` plus a twin visual geom."""
    col = body.add_geom(
        default=classes.collision, name=name, type=mujoco.mjtGeom.mjGEOM_BOX,
        size=list(size), pos=list(pos), quat=list(quat),
    )
    col.mass = mass
    vis = body.add_geom(
        default=classes.visual, name=f"{name}_visual", type=mujoco.mjtGeom.mjGEOM_BOX,
        size=list(size), pos=list(pos), quat=list(quat),
    )
    if rgba is not None:
        vis.rgba = list(rgba)
    return col


def add_capsule(
    body: mujoco.MjsBody,
    classes: HandClasses,
    name: str,
    start: Sequence[float],
    end: Sequence[float],
    radius: float,
    mass: float = 0.0,
    rgba: Sequence[float] | None = None,
) -> mujoco.MjsGeom:
    """A capsule link part between two points: collision geom carrying ``mass`` plus a visual twin."""
    fromto = list(start) + list(end)
    col = body.add_geom(
        default=classes.collision, name=name, type=mujoco.mjtGeom.mjGEOM_CAPSULE,
        fromto=fromto, size=[radius, 0.0, 0.0],
    )
    col.mass = mass
    vis = body.add_geom(
        default=classes.visual, name=f"{name}_visual", type=mujoco.mjtGeom.mjGEOM_CAPSULE,
        fromto=fromto, size=[radius, 0.0, 0.0],
    )
    if rgba is not None:
        vis.rgba = list(rgba)
    return col


def split_mass(total: float, volumes: Sequence[float]) -> list[float]:
    """Share a link's mass among its collision geoms in proportion to their volumes."""
    v = np.asarray(volumes, float)
    return list(total * v / v.sum())


# --------------------------------------------------------------------------- actuation
def add_position_actuator(
    spec: mujoco.MjSpec, joint: str, default: mujoco.MjsDefault, name: str | None = None
) -> mujoco.MjsActuator:
    """Position actuator ``<joint>_act`` on a joint; gains and ctrlrange come from the joint's class."""
    return spec.add_actuator(
        default=default, name=name or f"{joint}_act", target=joint, trntype=mujoco.mjtTrn.mjTRN_JOINT,
    )


def add_joint_coupling(
    spec: mujoco.MjSpec,
    joint: str,
    master: str,
    multiplier: float,
    offset: float = 0.0,
    solref: Sequence[float] = (0.01, 1.0),
    solimp: Sequence[float] = (0.95, 0.99, 0.001, 0.5, 2.0),
) -> mujoco.MjsEquality:
    """Equality q_joint = offset + multiplier * q_master (MuJoCo's joint polycoef)."""
    eq = spec.add_equality(
        name=f"{joint}_coupling", type=mujoco.mjtEq.mjEQ_JOINT, objtype=mujoco.mjtObj.mjOBJ_JOINT,
        name1=joint, name2=master,
    )
    data = np.zeros(12)  # mjNEQDATA
    data[0] = offset
    data[1] = multiplier
    eq.data = data
    eq.solref = list(solref)
    eq.solimp = list(solimp)
    return eq


# --------------------------------------------------------------------------- keyframes
def add_home_key(
    spec: mujoco.MjSpec, finger_joints: Sequence[Sequence[str]], base_qpos: Sequence[float] = ()
) -> None:
    """A 'home' keyframe: finger joints at the limit nearest to 0 (qpos0 may lie outside), first qpos = base_qpos."""
    model = spec.copy().compile()
    qpos = model.qpos0.copy()
    qpos[: len(base_qpos)] = base_qpos
    names = {j for joints in finger_joints for j in joints}
    for j in range(model.njnt):
        if model.joint(j).name in names and model.jnt_limited[j]:
            adr = model.jnt_qposadr[j]
            qpos[adr] = np.clip(qpos[adr], *model.jnt_range[j])
    spec.add_key(name="home", qpos=qpos)


# --------------------------------------------------------------------------- trees
def subtree(body: mujoco.MjsBody) -> list[mujoco.MjsBody]:
    """The body and all its descendants."""
    return [body] + list(body.find_all(mujoco.mjtObj.mjOBJ_BODY))


def set_gravcomp(body: mujoco.MjsBody, value: float = 1.0) -> None:
    """Gravity compensation on a whole subtree (a flying hand then hovers)."""
    for b in subtree(body):
        b.gravcomp = value


def set_root_inertia(body: mujoco.MjsBody, mass: float = 0.01, radius: float = 0.01) -> None:
    """Give an otherwise empty jointed body a small explicit inertia (MuJoCo rejects massless moving bodies)."""
    body.mass = mass
    body.inertia = [0.4 * mass * radius**2] * 3
    body.ipos = [0.0, 0.0, 0.0]
    body.explicitinertial = True


def exclude(spec: mujoco.MjSpec, body1: str, body2: str) -> None:
    """Explicit contact exclude between two bodies (for non-adjacent links that touch by design)."""
    spec.add_exclude(name=f"{body1}__{body2}", bodyname1=body1, bodyname2=body2)


def remove_joint(spec: mujoco.MjSpec, name: str) -> None:
    """Delete a joint with the actuators, tendons, sensors and equalities that use it (the link becomes rigid)."""
    joint = spec.joint(name)
    if joint is None:
        raise UserError(f"the model has no joint named {name!r}")
    tendons = [t for t in spec.tendons if any(_wrap_target(w) == name for w in t.path)]
    tendon_names = {t.name for t in tendons}
    actuators = [
        a for a in spec.actuators
        if a.target == name or (a.trntype == mujoco.mjtTrn.mjTRN_TENDON and a.target in tendon_names)
    ]
    removed = {name} | tendon_names | {a.name for a in actuators}
    sensors = [s for s in spec.sensors if s.objname in removed]
    equalities = [
        e for e in spec.equalities
        if e.type in (mujoco.mjtEq.mjEQ_JOINT, mujoco.mjtEq.mjEQ_TENDON) and (e.name1 in removed or e.name2 in removed)
    ]
    for element in [*sensors, *actuators, *tendons, *equalities]:
        spec.delete(element)
    spec.delete(joint)


def _wrap_target(wrap) -> str | None:
    target = wrap.target
    return getattr(target, "name", None) if target is not None else None


@contextlib.contextmanager
def quiet_attach() -> Iterator[None]:
    """Silence MuJoCo's known-benign attach messages; re-emit anything else as a Python warning."""
    previous = mujoco.get_mju_user_warning()

    def handler(msg: str) -> None:
        if not msg.startswith(_BENIGN_ATTACH_WARNINGS):
            warnings.warn(f"MuJoCo: {msg}", stacklevel=2)

    mujoco.set_mju_user_warning(handler)
    try:
        yield
    finally:
        mujoco.set_mju_user_warning(previous)


def package_path(module: str, relative: str = "") -> Path:
    """Directory of an installed Python package (without importing it), joined with ``relative``."""
    spec = importlib.util.find_spec(module)
    if spec is None or not spec.submodule_search_locations:
        raise UserError(f"Python package {module!r} is not installed")
    return Path(next(iter(spec.submodule_search_locations))) / relative


def gymnasium_robotics_asset(relative: str) -> Path:
    """Path of a model file shipped in gymnasium-robotics' ``envs/assets`` folder."""
    return package_path("gymnasium_robotics", f"envs/assets/{relative}")

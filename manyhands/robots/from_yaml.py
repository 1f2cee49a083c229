"""Add a hand: any MJCF or URDF model plus a small YAML becomes a manyhands :class:`RobotHand`.

The YAML names what the pipeline needs and the model cannot say by itself::

    name: shadow
    model: package://gymnasium_robotics/envs/assets/hand/reach.xml   # or a path relative to the YAML
    base_body: robot0:wrist          # the subtree that is the hand (everything else is dropped)
    palm_body: robot0:palm           # where the "palm" site goes ...
    palm_pos: [0.011, 0.0, 0.038]    # ... at this point of palm_body (its frame)
    frame:                           # the base body's axes that point ...
      distal: +z                     #   towards the fingers
      thumb: +x                      #   towards the thumb (right hand)
      wrist_pos: [0, 0, 0]           # where the wrist lies, in base_body coordinates
    remove_joints: [robot0:WRJ1, robot0:WRJ0]   # made rigid (the 6-DoF root moves the wrist)
    fingers:                         # thumb first, then index, middle, ring, little
      thumb: [robot0:THJ4, robot0:THJ3, robot0:THJ2, robot0:THJ1, robot0:THJ0]
      index: [robot0:FFJ3, robot0:FFJ2, robot0:FFJ1, robot0:FFJ0]
    keypoints:                       # a site, or a body (a site is added at its origin + pos)
      - {site: robot0:S_thtip, landmark: thumb_tip}
      - {body: robot0:thmiddle, landmark: thumb_mcp}
    couplings:                       # q_joint = multiplier * q_master + offset
      - {joint: robot0:FFJ0, master: robot0:FFJ1, multiplier: 1.1418, enforce: false}
    actuators: {kp: 1.0, dampratio: 1.0}   # for finger joints the model leaves unactuated

What the build does: load the model with ``mujoco.MjSpec.from_file`` (MuJoCo
reads URDF directly), make ``remove_joints`` rigid (with their actuators,
tendons and sensors), add the keypoint and palm sites, attach the ``base_body``
subtree under the 6-DoF root of :func:`add_flying_root` posed so that the frame
convention of :mod:`manyhands.robots.base` holds, add position actuators
(``<joint>_act``) where the model has none, set every finger actuator's
ctrlrange to its joint range, enforce couplings with joint equalities (unless
``enforce: false``, for models that already couple through tendons), give zero
armature a small value, and turn on gravity compensation so the flying hand
hovers. Element names of the source model are kept verbatim.

``shadow.yaml`` in ``manyhands/robots/hands/`` is the worked example.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import mujoco
import numpy as np

from manyhands.config_files import load_yaml
from manyhands.errors import UserError
from manyhands.hand.skeleton import FINGERS, LANDMARK_NAMES
from manyhands.robots import hand_yaml as hy
from manyhands.robots import mjcf_utils as mu
from manyhands.robots.base import ROOT_BODY, Coupling, Keypoint, RobotHand, add_flying_root
from manyhands.robots.registry import register_hand

HANDS_DIR = Path(__file__).parent / "hands"
_VALID_LANDMARKS = set(LANDMARK_NAMES) | {"palm"}
_TOP_KEYS = {
    "name", "description", "model", "base_body", "palm_body", "palm_pos", "frame", "remove_joints",
    "fingers", "dof_per_finger", "keypoints", "couplings", "actuators", "armature", "gravcomp", "root",
}


def _direction(value: Any, what: str) -> tuple[float, float, float]:
    vec = mu.parse_axis(value) if isinstance(value, str) else np.asarray(hy.vec3(value, what))
    if np.linalg.norm(vec) < 1e-9:
        raise UserError(f"{what}: the direction must not be zero")
    return tuple(float(v) for v in vec / np.linalg.norm(vec))  # type: ignore[return-value]


@dataclass(frozen=True)
class KeypointConfig:
    """A keypoint: an existing ``site``, or a ``body`` (a site is added at its origin + ``pos``)."""

    landmark: str  # one of manyhands.hand.skeleton.LANDMARK_NAMES
    site: str | None = None
    body: str | None = None
    pos: tuple[float, float, float] = (0.0, 0.0, 0.0)  # offset in the body's frame (body keypoints)
    name: str | None = None  # name of the added site (default: the landmark)

    def __post_init__(self) -> None:
        if self.landmark not in _VALID_LANDMARKS:
            raise UserError(
                f"keypoint {self.site or self.body!r}: unknown landmark {self.landmark!r} "
                f"(expected one of {', '.join(LANDMARK_NAMES)} or 'palm')"
            )
        if (self.site is None) == (self.body is None):
            raise UserError(f"keypoint for landmark {self.landmark!r}: give exactly one of 'site' or 'body'")

    @property
    def site_name(self) -> str:
        """Name of the site this keypoint ends up on."""
        return self.site if self.site is not None else (self.name or self.landmark)


@dataclass(frozen=True)
class CouplingConfig:
    """q_joint = multiplier * q_master + offset; ``enforce`` adds a joint equality constraint."""

    joint: str
    master: str
    multiplier: float = 1.0
    offset: float = 0.0
    enforce: bool = True  # False when the model already couples them (e.g. through a tendon)


@dataclass(frozen=True)
class ActuatorConfig:
    """Position-actuator gains for finger joints the model leaves unactuated."""

    kp: float = 1.0  # N m/rad
    dampratio: float = 1.0  # kv from MuJoCo's dampratio (critical damping = 1)
    force_limit: float | None = None  # N m; None: unlimited

    def __post_init__(self) -> None:
        if self.kp <= 0:
            raise UserError(f"actuators: kp must be positive, got {self.kp}")
        if self.dampratio < 0:
            raise UserError(f"actuators: dampratio must be >= 0, got {self.dampratio}")
        if self.force_limit is not None and self.force_limit <= 0:
            raise UserError(f"actuators: force_limit must be positive, got {self.force_limit}")


@dataclass(frozen=True)
class HandConfig:
    """Everything needed to turn a model file into a :class:`RobotHand` (see the module docstring)."""

    name: str  # registry name
    model: Path  # MJCF or URDF file (resolved, must exist)
    base_body: str  # the body whose subtree is the hand
    fingers: tuple[tuple[str, tuple[str, ...]], ...]  # (finger, joints proximal->distal), thumb first
    keypoints: tuple[KeypointConfig, ...]  # fingertips and middle phalanges (palm is added)
    palm_body: str | None = None  # body carrying the "palm" site (default: base_body)
    palm_pos: tuple[float, float, float] = (0.0, 0.0, 0.0)  # palm centre in palm_body's frame
    distal: tuple[float, float, float] = (0.0, 0.0, 1.0)  # base-body direction towards the fingers
    thumb: tuple[float, float, float] = (0.0, 1.0, 0.0)  # base-body direction towards the thumb
    wrist_pos: tuple[float, float, float] = (0.0, 0.0, 0.0)  # wrist in base-body coordinates
    remove_joints: tuple[str, ...] = ()  # joints made rigid (e.g. a wrist the root replaces)
    couplings: tuple[CouplingConfig, ...] = ()
    actuators: ActuatorConfig | None = None  # None: the model must actuate every free finger joint
    armature: float = 0.001  # given to finger joints whose armature is zero
    gravcomp: bool = True  # gravity compensation on every hand body
    root_kp_linear: float = 2000.0  # N/m, flying root slides
    root_kp_angular: float = 100.0  # N m/rad, flying root hinges
    dof_per_finger: tuple[int, ...] | None = None  # optional cross-check of the finger table
    description: str = ""

    def __post_init__(self) -> None:
        if not self.name or not isinstance(self.name, str):
            raise UserError("hand config: 'name' must be a non-empty string")
        where = f"hand {self.name!r}"
        if not Path(self.model).is_file():
            raise UserError(f"{where}: model file {str(self.model)!r} does not exist")
        names = [f for f, _ in self.fingers]
        if not 2 <= len(names) <= len(FINGERS):
            raise UserError(f"{where}: expected 2 to {len(FINGERS)} fingers (thumb first), got {len(names)}: {names}")
        unknown = [f for f in names if f not in FINGERS]
        if unknown:
            raise UserError(f"{where}: unknown finger names {unknown} (expected among {', '.join(FINGERS)})")
        if len(set(names)) != len(names):
            raise UserError(f"{where}: a finger is listed twice: {names}")
        if names[0] != "thumb":
            raise UserError(f"{where}: fingers must be listed thumb first, got {names}")
        if names != sorted(names, key=FINGERS.index):
            raise UserError(f"{where}: fingers must follow the order {', '.join(FINGERS)}, got {names}")
        for finger, joints in self.fingers:
            if not joints:
                raise UserError(f"{where}: finger {finger!r} has no joints")
        all_joints = [j for _, joints in self.fingers for j in joints]
        repeated = sorted({j for j in all_joints if all_joints.count(j) > 1})
        if repeated:
            raise UserError(f"{where}: joints listed in more than one place: {repeated}")
        if self.dof_per_finger is not None:
            if len(self.dof_per_finger) != len(self.fingers):
                raise UserError(
                    f"{where}: dof_per_finger lists {len(self.dof_per_finger)} fingers but 'fingers' has "
                    f"{len(self.fingers)}"
                )
            actual = tuple(len(j) for _, j in self.fingers)
            if tuple(self.dof_per_finger) != actual:
                raise UserError(f"{where}: dof_per_finger {list(self.dof_per_finger)} != joints per finger {list(actual)}")
        sites = [k.site_name for k in self.keypoints]
        if "palm" in sites or any(k.landmark == "palm" for k in self.keypoints):
            raise UserError(f"{where}: the palm keypoint is added from palm_body/palm_pos; do not list it")
        if len(set(sites)) != len(sites):
            raise UserError(f"{where}: two keypoints use the same site: {sites}")
        landmarks = [k.landmark for k in self.keypoints]
        if len(set(landmarks)) != len(landmarks):
            raise UserError(f"{where}: a landmark is used by two keypoints: {landmarks}")
        coupled = [c.joint for c in self.couplings]
        bad = [c for c in coupled if c not in all_joints]
        if bad:
            raise UserError(f"{where}: coupled joints {bad} are not finger joints")
        if len(set(coupled)) != len(coupled):
            raise UserError(f"{where}: a joint is coupled twice: {coupled}")
        overlap = sorted(set(self.remove_joints) & set(all_joints))
        if overlap:
            raise UserError(f"{where}: finger joints {overlap} are also in remove_joints")
        if self.armature < 0:
            raise UserError(f"{where}: armature must be >= 0")
        if abs(np.dot(self.distal, self.thumb)) > 0.99:
            raise UserError(f"{where}: frame.distal and frame.thumb must not be parallel")

    @property
    def finger_names(self) -> tuple[str, ...]:
        """Finger names, thumb first."""
        return tuple(f for f, _ in self.fingers)

    @classmethod
    def from_dict(cls, data: dict, source_dir: Path | None = None) -> HandConfig:
        """Build a config from a parsed YAML mapping (relative model paths resolve against source_dir)."""
        if not isinstance(data, dict):
            raise UserError(f"hand config: expected a mapping, got {type(data).__name__}")
        where = f"hand config {str(data.get('name'))[:40]!r}"
        hy.mapping(data, where, _TOP_KEYS)
        for key in ("name", "model", "base_body", "fingers", "keypoints"):
            if key not in data:
                raise UserError(f"{where}: missing required key {key!r}")
        name = hy.text(data["name"], "hand config 'name'")
        h = f"hand {name!r}"
        fingers_raw = data["fingers"]
        if not isinstance(fingers_raw, dict):
            raise UserError(f"{h}: 'fingers' must map finger name -> list of joints")
        fingers = tuple(
            (hy.text(f, f"{h} finger name"), hy.names(joints, f"{h} fingers.{f}")) for f, joints in fingers_raw.items()
        )
        frame = hy.mapping(data.get("frame"), f"{h} 'frame'", {"distal", "thumb", "wrist_pos"})
        keypoints = []
        for item in hy.items(data["keypoints"], f"{h} 'keypoints'"):
            if not isinstance(item, dict) or "landmark" not in item:
                raise UserError(f"{h}: every keypoint needs a 'landmark' (got {str(item)[:60]})")
            hy.mapping(item, f"{h} keypoint {item.get('landmark')!r}", {"landmark", "site", "body", "pos", "name"})
            kp = f"{h} keypoint {str(item['landmark'])[:40]!r}"
            keypoints.append(KeypointConfig(
                landmark=hy.text(item["landmark"], f"{kp} landmark"), site=hy.optional_text(item.get("site"), f"{kp} site"),
                body=hy.optional_text(item.get("body"), f"{kp} body"), pos=hy.vec3(item.get("pos", (0, 0, 0)), f"{kp} pos"),
                name=hy.optional_text(item.get("name"), f"{kp} name"),
            ))
        couplings = []
        for item in hy.items(data.get("couplings"), f"{h} 'couplings'"):
            c = hy.mapping(item, f"{h} coupling", {"joint", "master", "multiplier", "offset", "enforce"})
            if "joint" not in c or "master" not in c:
                raise UserError(f"{h}: a coupling needs 'joint' and 'master' (got {str(item)[:60]})")
            cw = f"{h} coupling of {str(c['joint'])[:40]!r}"
            couplings.append(CouplingConfig(
                joint=hy.text(c["joint"], f"{cw} joint"), master=hy.text(c["master"], f"{cw} master"),
                multiplier=hy.number(c.get("multiplier", 1.0), f"{cw} multiplier"),
                offset=hy.number(c.get("offset", 0.0), f"{cw} offset"), enforce=hy.flag(c.get("enforce", True), f"{cw} enforce"),
            ))
        actuators = None
        if data.get("actuators") is not None:
            a = hy.mapping(data["actuators"], f"{h} 'actuators'", {"kp", "dampratio", "force_limit"})
            actuators = ActuatorConfig(
                kp=hy.number(a.get("kp", 1.0), f"{h} actuators.kp"),
                dampratio=hy.number(a.get("dampratio", 1.0), f"{h} actuators.dampratio"),
                force_limit=None if a.get("force_limit") is None else hy.number(a["force_limit"], f"{h} actuators.force_limit"),
            )
        root = hy.mapping(data.get("root"), f"{h} 'root'", {"kp_linear", "kp_angular"})
        dof = data.get("dof_per_finger")
        if dof is not None:
            dof = tuple(hy.whole_number(n, f"{h} dof_per_finger") for n in hy.items(dof, f"{h} dof_per_finger"))
        return cls(
            name=name,
            model=resolve_model_path(hy.text(data["model"], f"{h} 'model'"), source_dir),
            base_body=hy.text(data["base_body"], f"{h} 'base_body'"),
            palm_body=hy.optional_text(data.get("palm_body"), f"{h} 'palm_body'"),
            palm_pos=hy.vec3(data.get("palm_pos", (0, 0, 0)), f"{h} palm_pos"),
            distal=_direction(frame.get("distal", "+z"), f"{h} frame.distal"),
            thumb=_direction(frame.get("thumb", "+y"), f"{h} frame.thumb"),
            wrist_pos=hy.vec3(frame.get("wrist_pos", (0, 0, 0)), f"{h} frame.wrist_pos"),
            remove_joints=hy.names(data.get("remove_joints"), f"{h} 'remove_joints'"),
            fingers=fingers,
            keypoints=tuple(keypoints),
            couplings=tuple(couplings),
            actuators=actuators,
            armature=hy.number(data.get("armature", 0.001), f"{h} 'armature'"),
            gravcomp=hy.flag(data.get("gravcomp", True), f"{h} 'gravcomp'"),
            root_kp_linear=hy.number(root.get("kp_linear", 2000.0), f"{h} root.kp_linear"),
            root_kp_angular=hy.number(root.get("kp_angular", 100.0), f"{h} root.kp_angular"),
            dof_per_finger=dof,
            description=str(data.get("description", "") or ""),
        )


def resolve_model_path(text: str, source_dir: Path | None = None) -> Path:
    """``package://<python package>/<path>``, an absolute path, or a path relative to the YAML."""
    if text.startswith("package://"):
        package, _, rest = text[len("package://"):].partition("/")
        return mu.package_path(package, rest)
    path = Path(text).expanduser()
    if not path.is_absolute() and source_dir is not None:
        path = source_dir / path
    return path


def load_hand_config(yaml_path: str | Path) -> HandConfig:
    """Read and validate a hand YAML (raises ValueError naming the problem)."""
    path = Path(yaml_path)
    return HandConfig.from_dict(load_yaml(path, "hand config"), source_dir=path.parent)


def build_from_config(config: HandConfig, **overrides: Any) -> RobotHand:
    """Build the flying :class:`RobotHand` a config describes (overrides replace config fields)."""
    if overrides:
        config = HandConfig(**{**config.__dict__, **overrides})
    where = f"hand {config.name!r}"
    try:
        src = mujoco.MjSpec.from_file(str(config.model))
    except ValueError as exc:  # MuJoCo's own message lacks the file name
        raise UserError(f"{where}: could not load {str(config.model)!r}: {exc}") from None
    _check_model(src, config)

    for joint in config.remove_joints:
        mu.remove_joint(src, joint)
    palm_body = config.palm_body or config.base_body
    src.body(palm_body).add_site(name="palm", pos=list(config.palm_pos), group=mu.GROUP_SITE, size=[0.005] * 3)
    for kp in config.keypoints:
        if kp.body is not None:
            src.body(kp.body).add_site(name=kp.site_name, pos=list(kp.pos), group=mu.GROUP_SITE, size=[0.005] * 3)

    spec = mujoco.MjSpec()
    mu.prepare_spec(spec, config.name)
    for size in ("nuser_body", "nuser_jnt", "nuser_geom", "nuser_site", "nuser_cam", "nuser_tendon",
                 "nuser_actuator", "nuser_sensor"):
        setattr(spec, size, getattr(src, size))  # keep the source's user data (avoids attach conflicts)
    root = add_flying_root(spec, kp_linear=config.root_kp_linear, kp_angular=config.root_kp_angular)
    mu.set_root_inertia(root)
    with mu.quiet_attach():
        base = root.add_frame().attach_body(src.body(config.base_body), "", "")
    base.pos, base.quat = mu.wrist_mount(config.distal, config.thumb, config.wrist_pos)
    base.alt.type = mujoco.mjtOrientation.mjORIENTATION_QUAT
    # A copy forgets the attach bookkeeping (and its warnings) but keeps the elements.
    spec = spec.copy()
    root = spec.body(ROOT_BODY)

    finger_joints = tuple(joints for _, joints in config.fingers)
    coupled = {c.joint for c in config.couplings}
    finger_actuators = _finger_actuators(spec, config, finger_joints, coupled)
    for c in config.couplings:
        if c.enforce and not _has_joint_equality(spec, c.joint, c.master):
            mu.add_joint_coupling(spec, c.joint, c.master, c.multiplier, c.offset)
    for name in (j for joints in finger_joints for j in joints):
        joint = spec.joint(name)
        if joint.armature <= 0:
            joint.armature = config.armature
    if config.gravcomp:
        mu.set_gravcomp(root)
    mu.add_home_key(spec, finger_joints)

    finger_set = {j for joints in finger_joints for j in joints}
    root_joint_names = tuple(j.name for j in root.joints)
    other_joints = tuple(
        j.name for b in mu.subtree(root) for j in b.joints if j.name not in finger_set and j.name not in root_joint_names
    )
    root_actuators = tuple(f"{j}_act" for j in root_joint_names)
    other_actuators = tuple(
        a.name for a in spec.actuators if a.name not in finger_actuators and a.name not in root_actuators
    )
    return RobotHand(
        name=config.name,
        spec=spec,
        fingers=config.finger_names,
        finger_joints=finger_joints,
        finger_actuators=finger_actuators,
        root_joints=root_joint_names,
        root_actuators=root_actuators,
        keypoints=(Keypoint("palm", "palm"), *(Keypoint(k.site_name, k.landmark) for k in config.keypoints)),
        couplings=tuple(Coupling(c.joint, c.master, c.multiplier, c.offset) for c in config.couplings),
        mounting="flying",
        description=config.description,
        extra={"source": str(config.model), "other_joints": other_joints, "other_actuators": other_actuators},
    )


def register_hand_from_yaml(path: str | Path, name: str | None = None, overwrite: bool = False) -> str:
    """Validate a hand YAML (by building it once) and register it; returns the registered name."""
    config = load_hand_config(path)
    if name is not None:
        config = HandConfig(**{**config.__dict__, "name": name})
    build_from_config(config)  # surface model errors (missing bodies, joints, sites) now

    def builder(**overrides: Any) -> RobotHand:
        return build_from_config(config, **overrides)

    register_hand(config.name, builder, overwrite=overwrite)
    return config.name


# --------------------------------------------------------------------------- checks
def _check_model(src: mujoco.MjSpec, config: HandConfig) -> None:
    """Every name the config uses exists in the model, inside the hand's subtree."""
    where = f"hand {config.name!r} ({Path(config.model).name})"
    base = src.body(config.base_body)
    if base is None:
        raise UserError(f"{where}: the model has no body named {config.base_body!r} (base_body)")
    inside = {b.name for b in mu.subtree(base)}
    joints_inside = {j.name for b in mu.subtree(base) for j in b.joints}
    sites_inside = {s.name for b in mu.subtree(base) for s in b.sites}

    def need_body(name: str, role: str) -> None:
        if src.body(name) is None:
            raise UserError(f"{where}: the model has no body named {name!r} ({role})")
        if name not in inside:
            raise UserError(f"{where}: body {name!r} ({role}) is not inside base_body {config.base_body!r}")

    def need_joint(name: str, role: str) -> None:
        if src.joint(name) is None:
            raise UserError(f"{where}: the model has no joint named {name!r} ({role})")
        if name not in joints_inside:
            raise UserError(f"{where}: joint {name!r} ({role}) is not inside base_body {config.base_body!r}")

    need_body(config.palm_body or config.base_body, "palm_body")
    for finger, joints in config.fingers:
        for j in joints:
            need_joint(j, f"finger {finger}")
            if src.joint(j).type not in (mujoco.mjtJoint.mjJNT_HINGE, mujoco.mjtJoint.mjJNT_SLIDE):
                raise UserError(f"{where}: finger joint {j!r} must be a hinge or slide")
    for j in config.remove_joints:
        need_joint(j, "remove_joints")
    for c in config.couplings:
        need_joint(c.master, f"master of {c.joint}")
    for kp in config.keypoints:
        if kp.body is not None:
            need_body(kp.body, f"keypoint {kp.landmark}")
            if src.site(kp.site_name) is not None:
                raise UserError(f"{where}: the model already has a site named {kp.site_name!r}; give the keypoint a 'name'")
        else:
            if src.site(kp.site) is None:
                raise UserError(f"{where}: the model has no site named {kp.site!r} (keypoint {kp.landmark})")
            if kp.site not in sites_inside:
                raise UserError(f"{where}: site {kp.site!r} is not inside base_body {config.base_body!r}")
    if src.site("palm") is not None:
        raise UserError(f"{where}: the model already has a site named 'palm'")


def _finger_actuators(
    spec: mujoco.MjSpec, config: HandConfig, finger_joints: tuple[tuple[str, ...], ...], coupled: set[str]
) -> tuple[str, ...]:
    """Finger actuators in finger-joint order: the model's own, plus ``<joint>_act`` where it has none."""
    by_joint: dict[str, mujoco.MjsActuator] = {}
    for act in spec.actuators:
        if act.trntype == mujoco.mjtTrn.mjTRN_JOINT:
            by_joint.setdefault(act.target, act)
    missing = [j for joints in finger_joints for j in joints if j not in by_joint and j not in coupled]
    if missing and config.actuators is None:
        raise UserError(
            f"hand {config.name!r}: finger joints {missing} have no actuator and are not coupled; "
            "give 'actuators' gains in the YAML"
        )
    names = []
    for joints in finger_joints:
        for j in joints:
            joint = spec.joint(j)
            joint_range = _range_in_si(joint)
            if j in by_joint:
                act = by_joint[j]
                names.append(act.name)
            elif j not in coupled:
                assert config.actuators is not None
                act = spec.add_actuator(name=f"{j}_act", target=j, trntype=mujoco.mjtTrn.mjTRN_JOINT)
                act.set_to_position(kp=config.actuators.kp, dampratio=config.actuators.dampratio)
                names.append(act.name)
            else:
                continue
            if joint_range is not None:
                # targets are normalised over joint limits (DESIGN §3): ctrlrange = joint range
                act.ctrlrange = list(joint_range)
                act.ctrllimited = mujoco.mjtLimited.mjLIMITED_TRUE
            if j not in by_joint:
                assert config.actuators is not None
                if config.actuators.force_limit is not None:
                    act.forcerange = [-config.actuators.force_limit, config.actuators.force_limit]
                    act.forcelimited = mujoco.mjtLimited.mjLIMITED_TRUE
    return tuple(names)


def _range_in_si(joint: mujoco.MjsJoint) -> tuple[float, float] | None:
    """A limited joint's range in rad (or m); None when the joint is unlimited."""
    lo, hi = (float(v) for v in joint.range)
    if joint.limited == mujoco.mjtLimited.mjLIMITED_FALSE or hi <= lo:
        return None
    # Ranges stay in the source file's units until compiled; MJCF defaults to degrees.
    if joint.type == mujoco.mjtJoint.mjJNT_HINGE and joint.compiler.degree:
        lo, hi = np.radians(lo), np.radians(hi)
    return lo, hi


def _has_joint_equality(spec: mujoco.MjSpec, joint: str, master: str) -> bool:
    return any(
        e.type == mujoco.mjtEq.mjEQ_JOINT and {e.name1, e.name2} == {joint, master} for e in spec.equalities
    )


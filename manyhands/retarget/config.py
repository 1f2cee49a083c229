"""Per-hand retargeting configuration: validated dataclasses, one per concern, defaults derived from the RobotHand.

A :class:`RetargetConfig` names its hand, which keypoints to match and how much to
scale the source; the rest is grouped by concern:

* ``keypoint_weights`` (:class:`KeypointWeights`): how much each keypoint weighs;
* ``solver`` (:class:`SolverConfig`): smoothness and the offline per-frame solver;
* ``online`` (:class:`OnlineConfig`): the live solver's limits per frame;
* ``pinch`` (:class:`PinchConfig`): the DexPilot cost's pinch switching;
* ``root`` (:class:`RootConfig`): root slack (shift and turn) of a flying hand, the arm's origin and wrist pose weight;
* ``object_clearance`` (:class:`ClearanceConfig`): the offline object-clearance term;
* ``contact`` (:class:`ContactConfig`): the offline contact-preserving term;
* ``table_clearance`` (:class:`TableClearanceConfig`): the offline table-clearance term.

Fields left ``None`` (keypoints, scale, palm_offset) are filled from the hand by
:meth:`RetargetConfig.resolve`:

* keypoints: the hand's own keypoint map (palm, fingertips, middle-phalanx
  origins), keeping only fingers the hand has -- a four-finger hand drops the
  little finger's landmarks.
* scale: the robot's palm-to-middle-tip length at its flat pose (qpos0) over the
  human's (the average operator, ``HandShape()``, flat): Allegro ~1.38, Adroit
  ~1.10, SVH ~1.03. Source keypoints are scaled about the palm centre by it, so a
  big hand reaches as far, relative to its size, as the operator did, and its palm
  stays where the operator's palm was (where the grasp happens).
* palm_offset: where the source palm centre lands relative to the robot's palm
  site (root frame): the weighted mean mismatch of the two flat hands' keypoints
  about their palms, since hands place their palm sites differently.

YAML (:meth:`RetargetConfig.from_yaml`) nests the groups (``solver: {tol: 1e-5}``),
as :meth:`RetargetConfig.to_dict` writes them. The earlier flat form
(``tol: 1e-5``, ``online_max_iters: 8``, ... -- :data:`FLAT_KEYS`) is still read,
and accepted as keyword arguments, so existing files and calls keep working.
"""

from __future__ import annotations

import dataclasses
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from manyhands.errors import UserError
from manyhands.hand.shape import HandShape
from manyhands.hand.skeleton import LANDMARK_NAMES
from manyhands.retarget.defaults import default_palm_offset, default_scale, landmark_finger
from manyhands.robots.base import RobotHand

MODES = ("position", "vector", "dexpilot")


def is_tip(landmark: str) -> bool:
    """Whether a landmark is a fingertip."""
    return landmark.endswith("_tip")


def _check(condition: bool, message: str) -> None:
    if not condition:
        raise UserError(message)


@dataclass(frozen=True)
class KeypointWeights:
    """Keypoint weights by kind, with per-landmark overrides."""

    tip: float = 1.0  # fingertips (they decide grasps)
    middle: float = 0.25  # middle-phalanx keypoints (finger posture)
    palm: float = 1.0  # the palm (fixed by the root, so it only shows in the error)
    overrides: dict[str, float] = field(default_factory=dict)  # landmark -> weight, over the three above

    def __post_init__(self) -> None:
        for name in ("tip", "middle", "palm"):
            _check(getattr(self, name) >= 0, f"RetargetConfig.keypoint_weights.{name} must be >= 0, got {getattr(self, name)}")
        for landmark, weight in self.overrides.items():
            _check(landmark in LANDMARK_NAMES or landmark == "palm",
                   f"RetargetConfig.keypoint_weights.overrides: unknown landmark {landmark!r}")
            _check(weight >= 0, f"RetargetConfig.keypoint_weights.overrides[{landmark!r}] must be >= 0, got {weight}")

    def of(self, landmark: str) -> float:
        """Weight of a keypoint by its landmark (overrides first, then tip / palm / middle)."""
        if landmark in self.overrides:
            return self.overrides[landmark]
        if landmark == "palm":
            return self.palm
        return self.tip if is_tip(landmark) else self.middle


@dataclass(frozen=True)
class SolverConfig:
    """Smoothness (offline and online) and the offline per-frame solver."""

    # Smoothness alpha in alpha ||q_t - q_{t-1}||^2 (m^2 per rad^2): a 0.1 rad jump
    # costs as much as 1.4 mm of fingertip error.
    alpha: float = 2e-4
    max_iters: int = 30  # iterations per frame (a warm start needs 2-6)
    tol: float = 1e-5  # stop when an accepted step moves no joint more than this (rad)
    rtol: float = 1e-6  # ... or when it lowers the cost by less than this fraction
    # When a frame's weighted RMS keypoint error exceeds this (m) and 1.5x the
    # previous frame's, cold starts are tried too (the source jumped).
    rescue_error: float = 0.015
    cold_iters: int = 100  # iterations for a frame without a warm start (each of three starts; online too)

    def __post_init__(self) -> None:
        for name in ("alpha", "rescue_error"):
            _check(getattr(self, name) >= 0, f"RetargetConfig.solver.{name} must be >= 0, got {getattr(self, name)}")
        for name in ("max_iters", "cold_iters"):
            _check(int(getattr(self, name)) >= 1, f"RetargetConfig.solver.{name} must be >= 1, got {getattr(self, name)}")
        for name in ("tol", "rtol"):
            _check(getattr(self, name) > 0, f"RetargetConfig.solver.{name} must be > 0, got {getattr(self, name)}")


@dataclass(frozen=True)
class OnlineConfig:
    """The live solver's limits per frame (they bound the time a frame takes)."""

    max_iters: int = 8  # iterations per frame
    tol: float = 2e-4  # the step tolerance (rad); 2e-4 rad moves a tip ~0.02 mm
    rtol: float = 1e-4  # the relative-decrease tolerance
    time_budget_ms: float | None = 1.5  # no new iteration once a frame took this long (None: no limit)

    def __post_init__(self) -> None:
        _check(int(self.max_iters) >= 1, f"RetargetConfig.online.max_iters must be >= 1, got {self.max_iters}")
        for name in ("tol", "rtol"):
            _check(getattr(self, name) > 0, f"RetargetConfig.online.{name} must be > 0, got {getattr(self, name)}")
        _check(self.time_budget_ms is None or self.time_budget_ms > 0,
               "RetargetConfig.online.time_budget_ms must be > 0 or None")


@dataclass(frozen=True)
class PinchConfig:
    """DexPilot's pinch switching (the ``dexpilot`` cost), with hysteresis."""

    threshold: float = 0.03  # a thumb-finger pair closer than this (m) starts a pinch
    release: float = 0.04  # ... which lasts until the pair is farther apart than this (m)
    distance: float = 0.005  # robot thumb-finger distance (m) aimed at during a pinch
    weight: float = 4.0  # weight of a thumb-finger vector during a pinch, times the tip weight (1 otherwise)

    def __post_init__(self) -> None:
        for name in ("threshold", "distance"):
            _check(getattr(self, name) >= 0, f"RetargetConfig.pinch.{name} must be >= 0, got {getattr(self, name)}")
        _check(self.release >= self.threshold,
               f"RetargetConfig.pinch.release must be >= threshold ({self.threshold}), got {self.release}")
        _check(self.weight > 0, f"RetargetConfig.pinch.weight must be > 0, got {self.weight}")


@dataclass(frozen=True)
class RootConfig:
    """The root: a flying hand's slack (shift, turn) off the wrist anchor, an arm-mounted hand's origin and pose weight."""

    # How far the palm may shift (m, per root-frame axis) off where the wrist and
    # palm_offset put it, so that a hand whose fingers cannot curl like the
    # operator's still reaches the grasp (0: the root follows the wrist exactly).
    slack: float = 0.0
    slack_weight: float = 1.0  # cost of the shift per m^2, on the keypoint errors' scale
    # How far the root may turn (rad, each x-y-z Euler angle of the turn in the root
    # frame, about the wrist) off the wrist's orientation, so that a hand whose thumb
    # sits differently from the operator's can still put it where the operator's went
    # (0: the root keeps the wrist's orientation).
    rotation_slack: float = 0.0
    # Cost of the turn per rad^2 (the sum of its squared Euler angles: its squared angle,
    # to second order), on the keypoint errors' scale: 0.01 makes 0.1 rad cost as much
    # as a 1 cm fingertip error.
    rotation_slack_weight: float = 0.01
    # Arm-mounted hands: the source world origin in the arm base frame (m); None:
    # shift so that the first frame's root pose lands at the arm's start (home) pose.
    arm_origin: tuple[float, float, float] | None = None
    # Arm-mounted hands (one chain with the fingers): the weight of each of the four root
    # frame points, per m^2 as a fingertip's 1 -- high, so the wrist follows the operator's
    # as a flying root does, while limits and reach still trade off against the keypoints.
    arm_pose_weight: float = 10.0

    def __post_init__(self) -> None:
        for name in ("slack", "slack_weight", "rotation_slack", "rotation_slack_weight", "arm_pose_weight"):
            _check(getattr(self, name) >= 0, f"RetargetConfig.root.{name} must be >= 0, got {getattr(self, name)}")
        # Below a quarter turn per angle, the middle (y) angle stays off the Euler triple's gimbal lock at pi/2.
        _check(self.rotation_slack < 0.5 * np.pi,
               f"RetargetConfig.root.rotation_slack must be below pi/2 rad, got {self.rotation_slack}")
        _check(self.arm_origin is None or len(self.arm_origin) == 3, "RetargetConfig.root.arm_origin is a 3-vector")


@dataclass(frozen=True)
class ClearanceConfig:
    """Object clearance (offline, when the object's track is given; see manyhands.retarget.clearance)."""

    # On frames where the operator's hand is clear of the object, the robot keeps as
    # clear, up to this much (m); 0 turns the term off.
    margin: float = 0.01
    weight: float = 30.0  # cost per m^2 of clearance missing, on the keypoint errors' scale
    # Per hand part (palm, each finger) and on every frame, contact frames included: each robot part keeps the
    # distance the operator's part kept at its finger targets, up to the margin -- inside the object no deeper
    # than the operator's targets went (needs the track's per-part distances).
    per_part: bool = False

    def __post_init__(self) -> None:
        for name in ("margin", "weight"):
            _check(getattr(self, name) >= 0,
                   f"RetargetConfig.object_clearance.{name} must be >= 0, got {getattr(self, name)}")


@dataclass(frozen=True)
class ContactConfig:
    """Contact preservation (offline, when the object's track has the operator's fingertip contacts; see
    manyhands.retarget.contacts)."""

    # On frames where an operator fingertip touched the object, the robot's fingertip is pulled onto the
    # touched surface point with this weight per m^2 (the keypoints' scale: a tip weighs 1); 0 turns it off.
    weight: float = 0.0

    def __post_init__(self) -> None:
        _check(self.weight >= 0, f"RetargetConfig.contact.weight must be >= 0, got {self.weight}")


@dataclass(frozen=True)
class TableClearanceConfig:
    """Table clearance (offline, when the object's track is given: it carries the table top; see
    manyhands.retarget.clearance)."""

    # On every frame each robot hand geom keeps this far above the table top (m); 0 turns the term off.
    margin: float = 0.0
    weight: float = 30.0  # cost per m^2 of clearance missing, on the keypoint errors' scale

    def __post_init__(self) -> None:
        for name in ("margin", "weight"):
            _check(getattr(self, name) >= 0,
                   f"RetargetConfig.table_clearance.{name} must be >= 0, got {getattr(self, name)}")
        _check(self.margin <= 0.05, f"RetargetConfig.table_clearance.margin is at most 0.05 m, got {self.margin}")


_GROUPS: dict[str, type] = {
    "keypoint_weights": KeypointWeights,
    "solver": SolverConfig,
    "online": OnlineConfig,
    "pinch": PinchConfig,
    "root": RootConfig,
    "object_clearance": ClearanceConfig,
    "contact": ContactConfig,
    "table_clearance": TableClearanceConfig,
}

# The earlier flat field names -> (group, field): still read from YAML and accepted as keywords.
FLAT_KEYS: dict[str, tuple[str, str]] = {
    "tip_weight": ("keypoint_weights", "tip"),
    "middle_weight": ("keypoint_weights", "middle"),
    "palm_weight": ("keypoint_weights", "palm"),
    "weights": ("keypoint_weights", "overrides"),
    "alpha": ("solver", "alpha"),
    "max_iters": ("solver", "max_iters"),
    "tol": ("solver", "tol"),
    "rtol": ("solver", "rtol"),
    "rescue_error": ("solver", "rescue_error"),
    "cold_iters": ("solver", "cold_iters"),
    "online_max_iters": ("online", "max_iters"),
    "online_tol": ("online", "tol"),
    "online_rtol": ("online", "rtol"),
    "online_time_budget_ms": ("online", "time_budget_ms"),
    "pinch_threshold": ("pinch", "threshold"),
    "pinch_distance": ("pinch", "distance"),
    "pinch_weight": ("pinch", "weight"),
    "root_slack": ("root", "slack"),
    "root_slack_weight": ("root", "slack_weight"),
    "root_rotation_slack": ("root", "rotation_slack"),
    "root_rotation_slack_weight": ("root", "rotation_slack_weight"),
    "arm_origin": ("root", "arm_origin"),
    "clearance": ("object_clearance", "margin"),
    "clearance_weight": ("object_clearance", "weight"),
    "clearance_per_part": ("object_clearance", "per_part"),
    "contact_weight": ("contact", "weight"),
    "table_margin": ("table_clearance", "margin"),
    "table_weight": ("table_clearance", "weight"),
}


@dataclass(frozen=True, init=False)
class RetargetConfig:
    """How one hand is retargeted; see the module docstring for the groups and the derived defaults."""

    hand: str  # registry name of the target hand
    keypoints: tuple[tuple[str, str], ...] | None = None  # (robot site, landmark) pairs; None: the hand's map
    scale: float | None = None  # source scale about the palm; None: palm-to-middle-tip length ratio
    # Where the source palm centre maps, relative to the robot's palm site, in the
    # root frame (m); None: the weighted mean flat-pose finger keypoint mismatch.
    palm_offset: tuple[float, float, float] | None = None
    keypoint_weights: KeypointWeights = field(default_factory=KeypointWeights)
    solver: SolverConfig = field(default_factory=SolverConfig)
    online: OnlineConfig = field(default_factory=OnlineConfig)
    pinch: PinchConfig = field(default_factory=PinchConfig)
    root: RootConfig = field(default_factory=RootConfig)
    object_clearance: ClearanceConfig = field(default_factory=ClearanceConfig)
    contact: ContactConfig = field(default_factory=ContactConfig)
    table_clearance: TableClearanceConfig = field(default_factory=TableClearanceConfig)

    def __init__(
        self,
        hand: str,
        keypoints: tuple[tuple[str, str], ...] | None = None,
        scale: float | None = None,
        palm_offset: tuple[float, float, float] | None = None,
        keypoint_weights: KeypointWeights | None = None,
        solver: SolverConfig | None = None,
        online: OnlineConfig | None = None,
        pinch: PinchConfig | None = None,
        root: RootConfig | None = None,
        object_clearance: ClearanceConfig | None = None,
        contact: ContactConfig | None = None,
        table_clearance: TableClearanceConfig | None = None,
        **flat: Any,
    ) -> None:
        given = {"keypoint_weights": keypoint_weights, "solver": solver, "online": online, "pinch": pinch,
                 "root": root, "object_clearance": object_clearance, "contact": contact,
                 "table_clearance": table_clearance}
        groups = {name: value if value is not None else cls() for (name, cls), value in
                  zip(_GROUPS.items(), given.values())}
        changes: dict[str, dict[str, Any]] = {}
        for key, value in flat.items():  # the flat keywords of earlier versions
            if key not in FLAT_KEYS:
                raise TypeError(f"RetargetConfig got an unexpected keyword argument {key!r}")
            group, name = FLAT_KEYS[key]
            changes.setdefault(group, {})[name] = value
        for group, values in changes.items():
            groups[group] = dataclasses.replace(groups[group], **values)
        for name, value in (("hand", hand), ("keypoints", keypoints), ("scale", scale),
                            ("palm_offset", palm_offset), *groups.items()):
            object.__setattr__(self, name, value)
        self.__post_init__()

    def __post_init__(self) -> None:
        _check(bool(self.hand), "RetargetConfig.hand must name a hand")
        _check(self.scale is None or self.scale > 0, f"RetargetConfig.scale must be > 0, got {self.scale}")
        _check(self.palm_offset is None or len(self.palm_offset) == 3, "RetargetConfig.palm_offset is a 3-vector")
        for name, cls in _GROUPS.items():
            _check(isinstance(getattr(self, name), cls), f"RetargetConfig.{name} must be a {cls.__name__}")
        if self.keypoints is not None:
            _check(bool(self.keypoints), "RetargetConfig.keypoints is empty")
            for pair in self.keypoints:
                _check(len(pair) == 2, f"RetargetConfig.keypoints: {pair!r} is not a (site, landmark) pair")
                _check(pair[1] in LANDMARK_NAMES or pair[1] == "palm",
                       f"RetargetConfig.keypoints: unknown landmark {pair[1]!r}")
            _check(any(lm == "palm" for _, lm in self.keypoints),
                   "RetargetConfig.keypoints must include the palm (it anchors the root)")

    def __getattr__(self, name: str) -> Any:
        """The earlier flat field names, read through to their group (``config.tol`` is ``config.solver.tol``)."""
        if name in FLAT_KEYS:
            group, field_name = FLAT_KEYS[name]
            return getattr(getattr(self, group), field_name)
        raise AttributeError(f"{type(self).__name__!r} object has no attribute {name!r}")

    # ------------------------------------------------------------------ loading

    @classmethod
    def from_dict(cls, data: dict[str, Any], what: str = "RetargetConfig") -> RetargetConfig:
        """Build from a plain dict (YAML/JSON; nested groups or the flat keys), rejecting unknown keys and wrong types."""
        if not isinstance(data, dict):
            raise UserError(f"{what}: a retarget config is a mapping of field names")
        top = {"hand", "keypoints", "scale", "palm_offset"}
        unknown = sorted(map(str, set(data) - top - set(_GROUPS) - set(FLAT_KEYS)))
        if unknown:
            raise UserError(f"{what}: unknown fields {unknown}")
        if "hand" not in data:
            raise UserError(f"{what}: missing 'hand' (the registered hand it is for)")
        if not isinstance(data["hand"], str):
            raise UserError(f"{what}: 'hand' must be a hand name, got {data['hand']!r:.60}")
        out: dict[str, Any] = {"hand": data["hand"]}
        if data.get("keypoints") is not None:
            out["keypoints"] = _keypoint_pairs(data["keypoints"], what)
        if data.get("scale") is not None:
            out["scale"] = _number(data["scale"], "scale", what)
        if data.get("palm_offset") is not None:
            out["palm_offset"] = _vector(data["palm_offset"], "palm_offset", what)
        groups: dict[str, dict[str, Any]] = {}
        labels: dict[tuple[str, str], str] = {}  # a flat key's value is reported under the key the user wrote
        for name in _GROUPS:
            if name in data:
                value = data[name]
                if not isinstance(value, dict):
                    raise UserError(f"{what}: {name!r} must be a mapping of its fields, got {value!r:.60}")
                groups[name] = dict(value)
        for key, (group, name) in FLAT_KEYS.items():
            if key in data:
                if name in groups.get(group, {}):
                    raise UserError(f"{what}: {key!r} and {group}.{name} give the same setting twice")
                groups.setdefault(group, {})[name] = data[key]
                labels[group, name] = key
        for group, values in groups.items():
            out[group] = _group_from_dict(_GROUPS[group], values, group, what, labels)
        return cls(**out)

    @classmethod
    def from_yaml(cls, path: str | Path) -> RetargetConfig:
        """Load a config from a YAML file (the nested groups, or the earlier flat field names)."""
        from manyhands.config_files import load_yaml

        data = load_yaml(path, "retarget config")
        return cls.from_dict(data if data is not None else {}, f"retarget config {str(path)!r}")

    def to_dict(self) -> dict[str, Any]:
        """Plain-dict form with nested groups (round-trips through :meth:`from_dict`)."""
        out = dataclasses.asdict(self)
        for key in ("keypoints", "palm_offset"):
            if out[key] is not None:
                out[key] = [list(p) if isinstance(p, tuple) else p for p in out[key]]
        if out["root"]["arm_origin"] is not None:
            out["root"]["arm_origin"] = list(out["root"]["arm_origin"])
        return out

    # -------------------------------------------------------------- defaults

    @classmethod
    def for_hand(cls, hand: RobotHand, operator: HandShape | None = None, **overrides: Any) -> RetargetConfig:
        """The default config of a hand, resolved (keypoints, scale and palm_offset filled in)."""
        return cls(hand=hand.name, **overrides).resolve(hand, operator)

    def resolve(self, hand: RobotHand, operator: HandShape | None = None) -> RetargetConfig:
        """Fill the ``None`` fields (keypoints, scale, palm_offset) from the hand and check the sites exist.

        ``operator``: the shape of the hand the source comes from (default: the
        average operator); scale and palm offset are derived against it, so a big
        operator's grasp is shrunk more onto a small robot hand.
        """
        if hand.name != self.hand:
            raise UserError(f"config is for hand {self.hand!r}, not {hand.name!r}")
        keypoints = self.keypoints
        if keypoints is None:
            keypoints = tuple((k.site, k.landmark) for k in hand.keypoints)
        # A landmark of a finger the hand lacks has nothing to match.
        keypoints = tuple(
            (s, lm)
            for s, lm in keypoints
            if landmark_finger(lm) is None or landmark_finger(lm) in hand.fingers
        )
        if not any(lm == "palm" for _, lm in keypoints):
            raise UserError(f"hand {hand.name!r}: no palm keypoint to anchor the root")
        missing = [s for s, _ in keypoints if hand.spec.site(s) is None]
        if missing:
            raise UserError(f"hand {hand.name!r}: the model has no site named {missing}")
        scale = self.scale if self.scale is not None else default_scale(hand, keypoints, operator)
        offset = self.palm_offset
        if offset is None:
            weights = [self.weight_of(lm) for _, lm in keypoints]
            offset = default_palm_offset(hand, keypoints, scale, weights, operator)
        return dataclasses.replace(self, keypoints=keypoints, scale=scale, palm_offset=tuple(offset))

    def weight_of(self, landmark: str) -> float:
        """Weight of a keypoint by its landmark (see :meth:`KeypointWeights.of`)."""
        return self.keypoint_weights.of(landmark)


def _group_from_dict(
    cls: type, values: dict[str, Any], group: str, what: str, labels: dict[tuple[str, str], str]
) -> Any:
    """One group's dataclass from a dict, each value checked against the field's type."""
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(map(str, set(values) - set(fields)))
    if unknown:
        raise UserError(f"{what}: unknown fields {unknown} in {group!r}")
    hints = typing.get_type_hints(cls)
    out: dict[str, Any] = {}
    for name, value in values.items():
        label = labels.get((group, name), f"{group}.{name}")
        hint = hints[name]
        optional = isinstance(hint, types.UnionType) and type(None) in typing.get_args(hint)
        if optional:
            hint = next(a for a in typing.get_args(hint) if a is not type(None))
        if value is None and optional:
            out[name] = None
        elif hint is bool:
            if not isinstance(value, bool):
                raise UserError(f"{what}: {label!r} must be true or false, got {value!r:.60}")
            out[name] = value
        elif hint is int:
            out[name] = int(_number(value, label, what, integer=True))
        elif hint is float:
            out[name] = _number(value, label, what)
        elif typing.get_origin(hint) is dict:  # landmark -> weight
            if not isinstance(value, dict):
                raise UserError(f"{what}: {label!r} must map landmark names to numbers, got {value!r:.60}")
            out[name] = {str(k): _number(v, f"{label}[{k!r}]", what) for k, v in value.items()}
        else:  # a 3-vector
            out[name] = _vector(value, label, what)
    return cls(**out)


def _vector(value: Any, name: str, what: str) -> tuple[float, float, float]:
    """Three finite numbers."""
    if not isinstance(value, list | tuple) or len(value) != 3:
        raise UserError(f"{what}: {name!r} must be three numbers, got {value!r:.60}")
    return tuple(_number(v, f"{name}[{i}]", what) for i, v in enumerate(value))


def _number(value: Any, name: str, what: str, integer: bool = False) -> float:
    """A config value that must be a finite number (YAML reads ``1e-5`` as a string: that is accepted)."""
    if isinstance(value, str) and not integer:
        try:
            value = float(value)
        except ValueError:
            pass
    ok = isinstance(value, int) if integer else isinstance(value, int | float)
    if isinstance(value, bool) or not ok or not np.isfinite(value):
        expected = "a whole number" if integer else "a finite number"
        raise UserError(f"{what}: {name!r} must be {expected}, got {value!r:.60}")
    return value


def _keypoint_pairs(value: Any, what: str) -> tuple[tuple[str, str], ...]:
    """``keypoints`` as (site, landmark) string pairs, from a {site: landmark} mapping or a list of pairs."""
    items = value.items() if isinstance(value, dict) else value
    if not isinstance(items, list | tuple) and not isinstance(value, dict):
        raise UserError(f"{what}: 'keypoints' must map sites to landmarks or list [site, landmark] pairs")
    pairs = []
    for pair in items:
        if not isinstance(pair, list | tuple) or len(pair) != 2 or not all(isinstance(x, str) for x in pair):
            raise UserError(f"{what}: keypoint {pair!r:.60} is not a [site, landmark] pair of names")
        pairs.append((pair[0], pair[1]))
    return tuple(pairs)

"""Per-hand retargeting configuration: one validated dataclass, defaults derived from the RobotHand.

A config names its hand and says which keypoints to match, how much each weighs,
how much to scale the source, how smooth the result must be and how hard the
solver may work. Fields left ``None`` (keypoints, scale, palm_offset) are filled
from the hand by :meth:`RetargetConfig.resolve`:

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

Load from YAML with :meth:`RetargetConfig.from_yaml` (keys are the field names).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from manyhands.errors import UserError
from manyhands.hand.shape import HandShape
from manyhands.hand.skeleton import FINGERS, LANDMARK_NAMES
from manyhands.robots.base import RobotHand

MODES = ("position", "vector", "dexpilot")


def landmark_finger(landmark: str) -> str | None:
    """The finger a landmark belongs to (None for the wrist and the palm)."""
    finger = landmark.split("_")[0]
    return finger if finger in FINGERS else None


def is_tip(landmark: str) -> bool:
    """Whether a landmark is a fingertip."""
    return landmark.endswith("_tip")


@dataclass(frozen=True)
class RetargetConfig:
    """How one hand is retargeted; see the module docstring for the derived defaults."""

    hand: str  # registry name of the target hand
    keypoints: tuple[tuple[str, str], ...] | None = None  # (robot site, landmark) pairs; None: the hand's map
    scale: float | None = None  # source scale about the palm; None: palm-to-middle-tip length ratio
    # Where the source palm centre maps, relative to the robot's palm site, in the
    # root frame (m); None: the weighted mean flat-pose finger keypoint mismatch.
    palm_offset: tuple[float, float, float] | None = None
    tip_weight: float = 1.0  # weight of fingertip keypoints (they decide grasps)
    middle_weight: float = 0.25  # weight of middle-phalanx keypoints (finger posture)
    palm_weight: float = 1.0  # weight of the palm (fixed by the root, so it only shows in the error)
    weights: dict[str, float] = field(default_factory=dict)  # per-landmark overrides of the three above
    # Root slack (m): how far the palm may shift (per root-frame axis) off where the
    # wrist and palm_offset put it, so that a hand whose fingers cannot curl like the
    # operator's still reaches the grasp (0: the root follows the wrist exactly).
    root_slack: float = 0.0
    root_slack_weight: float = 1.0  # cost of the shift per m^2, on the keypoint errors' scale
    # Object clearance (m; offline, when the object's track is given): on frames where the
    # operator's hand is clear of the object, the robot keeps as clear, up to this much
    # (see manyhands.retarget.clearance); 0 turns it off.
    clearance: float = 0.01
    clearance_weight: float = 30.0  # cost per m^2 of clearance missing, on the keypoint errors' scale
    # Smoothness alpha in alpha ||q_t - q_{t-1}||^2 (m^2 per rad^2): a 0.1 rad jump
    # costs as much as 1.4 mm of fingertip error.
    alpha: float = 2e-4
    max_iters: int = 30  # offline iterations per frame (a warm start needs 2-6)
    tol: float = 1e-5  # offline: stop when an accepted step moves no joint more than this (rad)
    rtol: float = 1e-6  # offline: ... or when it lowers the cost by less than this fraction
    # Offline: when a frame's weighted RMS keypoint error exceeds this (m) and 1.5x the
    # previous frame's, cold starts are tried too (the source jumped).
    rescue_error: float = 0.015
    cold_iters: int = 100  # iterations for a frame without a warm start (each of three starts)
    # Arm-mounted hands: the source world origin in the arm base frame (m); None:
    # shift so that the first frame's root pose lands at the arm's home position.
    arm_origin: tuple[float, float, float] | None = None
    online_max_iters: int = 8  # online iterations per frame (bounds the time per frame)
    online_tol: float = 2e-4  # online: the step tolerance (rad); 2e-4 rad moves a tip ~0.02 mm
    online_rtol: float = 1e-4  # online: the relative-decrease tolerance
    online_time_budget_ms: float | None = 1.5  # online: no new iteration once a frame took this long
    pinch_threshold: float = 0.03  # dexpilot: thumb-finger distance (m) below which a pinch is enforced
    pinch_distance: float = 0.005  # dexpilot: robot thumb-finger distance (m) aimed at during a pinch
    pinch_weight: float = 4.0  # dexpilot: weight of a thumb-finger vector during a pinch (1 otherwise)

    def __post_init__(self) -> None:
        if not self.hand:
            raise UserError("RetargetConfig.hand must name a hand")
        for name in (
            "tip_weight",
            "middle_weight",
            "palm_weight",
            "alpha",
            "pinch_threshold",
            "pinch_distance",
            "rescue_error",
            "root_slack",
            "root_slack_weight",
            "clearance",
            "clearance_weight",
        ):
            if getattr(self, name) < 0:
                raise UserError(f"RetargetConfig.{name} must be >= 0, got {getattr(self, name)}")
        if self.scale is not None and not self.scale > 0:
            raise UserError(f"RetargetConfig.scale must be > 0, got {self.scale}")
        if self.pinch_weight <= 0:
            raise UserError(f"RetargetConfig.pinch_weight must be > 0, got {self.pinch_weight}")
        for name in ("max_iters", "cold_iters", "online_max_iters"):
            if int(getattr(self, name)) < 1:
                raise UserError(f"RetargetConfig.{name} must be >= 1, got {getattr(self, name)}")
        for name in ("tol", "rtol", "online_tol", "online_rtol"):
            if not getattr(self, name) > 0:
                raise UserError(f"RetargetConfig.{name} must be > 0, got {getattr(self, name)}")
        if self.online_time_budget_ms is not None and self.online_time_budget_ms <= 0:
            raise UserError("RetargetConfig.online_time_budget_ms must be > 0 or None")
        if any(v is not None and len(v) != 3 for v in (self.palm_offset, self.arm_origin)):
            raise UserError("RetargetConfig.palm_offset and arm_origin are 3-vectors")
        for landmark, weight in self.weights.items():
            if landmark not in LANDMARK_NAMES and landmark != "palm":
                raise UserError(f"RetargetConfig.weights: unknown landmark {landmark!r}")
            if weight < 0:
                raise UserError(f"RetargetConfig.weights[{landmark!r}] must be >= 0, got {weight}")
        if self.keypoints is not None:
            if not self.keypoints:
                raise UserError("RetargetConfig.keypoints is empty")
            for pair in self.keypoints:
                if len(pair) != 2:
                    raise UserError(f"RetargetConfig.keypoints: {pair!r} is not a (site, landmark) pair")
                if pair[1] not in LANDMARK_NAMES and pair[1] != "palm":
                    raise UserError(f"RetargetConfig.keypoints: unknown landmark {pair[1]!r}")
            if not any(lm == "palm" for _, lm in self.keypoints):
                raise UserError("RetargetConfig.keypoints must include the palm (it anchors the root)")

    # ------------------------------------------------------------------ loading

    @classmethod
    def from_dict(cls, data: dict[str, Any], what: str = "RetargetConfig") -> RetargetConfig:
        """Build from a plain dict (YAML/JSON), rejecting unknown keys and values of the wrong type."""
        if not isinstance(data, dict):
            raise UserError(f"{what}: a retarget config is a mapping of field names")
        fields = {f.name: f for f in dataclasses.fields(cls)}
        unknown = sorted(map(str, set(data) - set(fields)))
        if unknown:
            raise UserError(f"{what}: unknown fields {unknown}")
        if "hand" not in data:
            raise UserError(f"{what}: missing 'hand' (the registered hand it is for)")
        out: dict[str, Any] = {}
        for name, value in data.items():
            kind = str(fields[name].type)
            if value is None and kind.endswith("| None"):
                out[name] = None
            elif name == "hand":
                if not isinstance(value, str):
                    raise UserError(f"{what}: 'hand' must be a hand name, got {value!r:.60}")
                out[name] = value
            elif name == "keypoints":
                out[name] = _keypoint_pairs(value, what)
            elif name in ("palm_offset", "arm_origin"):
                if not isinstance(value, list | tuple) or len(value) != 3:
                    raise UserError(f"{what}: {name!r} must be three numbers, got {value!r:.60}")
                out[name] = tuple(_number(v, f"{name}[{i}]", what) for i, v in enumerate(value))
            elif name == "weights":
                if not isinstance(value, dict):
                    raise UserError(f"{what}: 'weights' must map landmark names to numbers, got {value!r:.60}")
                out[name] = {str(k): _number(v, f"weights[{k!r}]", what) for k, v in value.items()}
            elif kind == "int":
                out[name] = int(_number(value, name, what, integer=True))
            else:  # float and float | None fields
                out[name] = _number(value, name, what)
        return cls(**out)

    @classmethod
    def from_yaml(cls, path: str | Path) -> RetargetConfig:
        """Load a config from a YAML file whose keys are the field names."""
        from manyhands.config_files import load_yaml

        data = load_yaml(path, "retarget config")
        return cls.from_dict(data if data is not None else {}, f"retarget config {str(path)!r}")

    def to_dict(self) -> dict[str, Any]:
        """Plain-dict form (round-trips through :meth:`from_dict`)."""
        out = dataclasses.asdict(self)
        if self.keypoints is not None:
            out["keypoints"] = [list(p) for p in self.keypoints]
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
        """Weight of a keypoint by its landmark (overrides first, then tip / palm / middle)."""
        if landmark in self.weights:
            return self.weights[landmark]
        if landmark == "palm":
            return self.palm_weight
        return self.tip_weight if is_tip(landmark) else self.middle_weight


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


def human_flat_keypoints(operator: HandShape | None = None) -> dict[str, np.ndarray]:
    """An operator's (default: the average one's) flat hand: every landmark and the palm centre (3,) in the wrist frame."""
    from manyhands.hand.kinematics import forward_kinematics
    from manyhands.hand.limits import flat_pose
    from manyhands.retarget.optimizer import palm_point

    shape = operator if operator is not None else HandShape()
    landmarks = forward_kinematics(shape.rest_skeleton(), flat_pose()[None])[0]
    out = {name: landmarks[i] for i, name in enumerate(LANDMARK_NAMES)}
    out["palm"] = palm_point(landmarks[None])[0]
    return out


def robot_flat_keypoints(hand: RobotHand, keypoints: tuple[tuple[str, str], ...]) -> dict[str, np.ndarray]:
    """The robot's keypoints (3,) in its root frame at its rest pose (qpos0 moved into the joint ranges), by landmark."""
    import mujoco

    model = hand.compile()
    data = mujoco.MjData(model)
    limited = model.jnt_limited.astype(bool) & (model.jnt_type >= int(mujoco.mjtJoint.mjJNT_SLIDE))
    qpos = model.qpos0.copy()
    adr = model.jnt_qposadr[limited]
    qpos[adr] = np.clip(qpos[adr], model.jnt_range[limited, 0], model.jnt_range[limited, 1])
    data.qpos[:] = qpos
    mujoco.mj_kinematics(model, data)
    root = model.body(hand.root_body).id
    pos, rot = data.xpos[root], data.xmat[root].reshape(3, 3)
    return {lm: (data.site(s).xpos - pos) @ rot for s, lm in keypoints}


def default_scale(
    hand: RobotHand, keypoints: tuple[tuple[str, str], ...], operator: HandShape | None = None
) -> float:
    """Robot over human (``operator``, default the average) palm-to-middle-tip length at the flat pose, rounded to 0.01."""
    if "middle_tip" not in {lm for _, lm in keypoints}:
        return 1.0
    robot = robot_flat_keypoints(hand, keypoints)
    human = human_flat_keypoints(operator)
    ratio = np.linalg.norm(robot["middle_tip"] - robot["palm"]) / np.linalg.norm(
        human["middle_tip"] - human["palm"]
    )
    return round(float(ratio), 2)


def default_palm_offset(
    hand: RobotHand,
    keypoints: tuple[tuple[str, str], ...],
    scale: float,
    weights: list[float],
    operator: HandShape | None = None,
) -> tuple[float, float, float]:
    """Weighted mean mismatch of the flat hands' finger keypoints about their palms, rounded to 0.1 mm.

    Hands define their palm site differently (the Allegro's and SVH's sit in the
    finger plane or on the back, the human's on the palmar surface), so matching
    palm site to palm centre would leave every finger keypoint 1-2 cm off even at
    the flat pose; this offset (root frame) removes that constant part.
    """
    robot = robot_flat_keypoints(hand, keypoints)
    human = human_flat_keypoints(operator)
    diffs, ws = [], []
    for (_, lm), w in zip(keypoints, weights):
        # The thumb is left out: thumb bases differ most between hands, and the offset
        # is meant to fix where the finger plane sits, not to compromise with the thumb.
        if lm != "palm" and landmark_finger(lm) != "thumb" and w > 0:
            diffs.append(robot[lm] - robot["palm"] - scale * (human[lm] - human["palm"]))
            ws.append(w)
    if not ws:
        return (0.0, 0.0, 0.0)
    offset = np.average(np.array(diffs), axis=0, weights=np.array(ws))
    return tuple(round(float(v), 4) for v in offset)

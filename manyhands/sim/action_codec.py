"""``ActionCodec``: the one map between a task env's normalized actions and its actuator targets.

An action is ``6 + n_f`` numbers in [-1, 1] (see :class:`~manyhands.sim.env.ManyHandsEnv`):

* entries 0-5, the palm twist (world frame): times :attr:`ActionCodec.twist_scale`
  (m/s, rad/s) and the control period, a palm displacement and a rotation vector.
  A flying wrist (:class:`~manyhands.sim.flying_root.FlyingRoot`) applies them
  exactly to the pose of its current root targets -- the rotation vector to the
  target rotation, the displacement to the palm site -- and takes the hinges'
  Euler angles nearest the current ones: no linearization, no wrap, no clip at
  +-pi (the hinges are unlimited; a flip turns the wrist past pi). An arm-mounted
  hand goes through damped least squares on the palm Jacobian. Either way the
  result is clipped to the root limits (a flying wrist's position also to the
  world workspace box);
* entries 6.., the finger targets: ``mid + a * half`` over each finger
  actuator's range.

``ManyHandsEnv.step`` decodes every action with its ``action_codec``;
translation (:mod:`manyhands.retarget.actions`) encodes with the same object and
replay checks it, so a change of the scaling reaches every user at once.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field, fields

import mujoco
import numpy as np

from manyhands.errors import UserError
from manyhands.geometry import quat_to_mat
from manyhands.robots.base import PALM_ANGULAR_SPEED, PALM_LINEAR_SPEED, RobotHand
from manyhands.sim.controllers import PALM_DLS_DAMPING, DampedLeastSquares
from manyhands.sim.flying_root import FlyingRoot


@dataclass(frozen=True)
class RootFrame:
    """A flying hand's root frame in the world and the world box its wrist target stays in."""

    origin: np.ndarray  # (3,) root body position
    rot: np.ndarray  # (3, 3) root body orientation
    workspace_low: np.ndarray  # (3,) world box, m
    workspace_high: np.ndarray


@dataclass(frozen=True, eq=False)
class ActionCodec:
    """Normalized actions <-> actuator targets of one task env (``env.unwrapped.action_codec``).

    ``root_low``/``root_high`` hold the root target limits; for a flying hand
    whose root frame is not turned, the workspace box is already folded into
    them, otherwise ``root_frame`` carries the box, checked in the world.
    """

    twist_scale: np.ndarray  # (6,) palm speed of a unit action entry: m/s x 3, then rad/s x 3
    control_dt: float  # s per action
    finger_low: np.ndarray  # (n_f,) finger actuator target ranges (ctrlrange, else the joint range)
    finger_high: np.ndarray
    root_low: np.ndarray  # (6,) root actuator target limits
    root_high: np.ndarray
    damping: float = PALM_DLS_DAMPING  # of the twist -> root velocity solve (arm-mounted hands)
    root_frame: RootFrame | None = None  # a flying hand with a turned root frame
    flying: FlyingRoot | None = None  # a flying hand: twists are applied to its wrist pose exactly
    finger_mid: np.ndarray = field(init=False, repr=False)
    finger_half: np.ndarray = field(init=False, repr=False)
    twist_step: np.ndarray = field(init=False, repr=False)  # twist_scale * control_dt

    def __post_init__(self) -> None:
        for name in ("twist_scale", "finger_low", "finger_high", "root_low", "root_high"):
            value = np.array(getattr(self, name), dtype=float)
            value.flags.writeable = False  # shared by the env and every translation: no silent edits
            object.__setattr__(self, name, value)
        if self.twist_scale.shape != (6,) or self.root_low.shape != (6,) or self.root_high.shape != (6,):
            raise UserError("twist_scale, root_low and root_high must have 6 entries")
        if self.finger_low.shape != self.finger_high.shape or self.finger_low.ndim != 1:
            raise UserError("finger_low and finger_high must be vectors of one length")
        if not np.all(self.twist_scale > 0) or not self.control_dt > 0:
            raise UserError("twist_scale and control_dt must be positive")
        derived = {
            "finger_mid": 0.5 * (self.finger_low + self.finger_high),
            "finger_half": 0.5 * (self.finger_high - self.finger_low),
            "twist_step": self.twist_scale * self.control_dt,
        }
        for name, value in derived.items():
            value.flags.writeable = False
            object.__setattr__(self, name, value)
        # Scratch space of the per-step solve (the env steps from one thread).
        object.__setattr__(self, "_dls", DampedLeastSquares(self.damping))
        object.__setattr__(self, "_twist", np.zeros(6))
        # The same figures as plain floats, for the flying hands' per-step path (flying_targets).
        object.__setattr__(self, "_twist_step_values", tuple(self.twist_step.tolist()))
        object.__setattr__(self, "_root_limit_values", tuple(zip(self.root_low.tolist(), self.root_high.tolist())))
        # A zero-width range (a fixed finger) divides by 1 when encoding: any action gives mid.
        object.__setattr__(self, "_half_or_one", np.where(self.finger_half > 0, self.finger_half, 1.0))

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_env(cls, env) -> ActionCodec:
        """The codec ``env`` (a gymnasium env, wrapped or not) steps with: the same object, not a copy."""
        raw = env.unwrapped
        codec = raw.action_codec if hasattr(raw, "action_codec") else None
        if not isinstance(codec, cls):  # refused, never guessed: a wrong scaling would go unnoticed
            raise UserError(f"{type(raw).__name__} is not a manyhands task env (it has no action_codec)")
        return codec

    @classmethod
    def from_model(
        cls, model: mujoco.MjModel, hand: RobotHand, control_dt: float,
        workspace_low: np.ndarray, workspace_high: np.ndarray,
        linear_speed: float = PALM_LINEAR_SPEED, angular_speed: float = PALM_ANGULAR_SPEED,
    ) -> ActionCodec:
        """The codec of ``hand`` in a compiled task scene (ranges from the model, the workspace for a flying hand).

        ``linear_speed`` / ``angular_speed``: the palm speeds (m/s, rad/s) of a unit action entry.
        """
        m = model
        finger = np.array([m.actuator(n).id for n in hand.finger_actuators], dtype=np.intp)
        root = np.array([m.actuator(n).id for n in hand.root_actuators], dtype=np.intp)
        lo = m.actuator_ctrlrange[finger, 0].copy()
        hi = m.actuator_ctrlrange[finger, 1].copy()
        # An unlimited actuator on a joint gets that joint's range (actions need a range to scale to).
        for k in np.flatnonzero(~m.actuator_ctrllimited[finger].astype(bool)):
            a = finger[k]
            if m.actuator_trntype[a] != int(mujoco.mjtTrn.mjTRN_JOINT) or not m.jnt_limited[m.actuator_trnid[a, 0]]:
                raise UserError(f"hand {hand.name!r}: finger actuator {m.actuator(a).name!r} needs a ctrlrange")
            lo[k], hi[k] = m.jnt_range[m.actuator_trnid[a, 0]]

        # Root target limits: actuator ctrlrange if any, for an arm also the joint range.
        rlo, rhi = np.full(6, -np.inf), np.full(6, np.inf)
        for k, a in enumerate(root):
            if m.actuator_ctrllimited[a]:
                rlo[k], rhi[k] = m.actuator_ctrlrange[a]
            j = m.actuator_trnid[a, 0]
            if m.jnt_limited[j]:
                rlo[k], rhi[k] = max(rlo[k], m.jnt_range[j, 0]), min(rhi[k], m.jnt_range[j, 1])
        frame = flying = None
        if hand.mounting == "flying":
            # The hinges' Euler angles are not clipped (unlimited hinges, continuous targets: see
            # flying_root); the wrist position goes through the world box.
            body = m.body(hand.root_body).id
            origin, rot = m.body_pos[body].copy(), quat_to_mat(m.body_quat[body])
            flying = FlyingRoot(origin, rot, _palm_in_root(m, body, m.site(hand.palm_site).id))
            ws_low, ws_high = np.asarray(workspace_low, dtype=float), np.asarray(workspace_high, dtype=float)
            if np.allclose(rot, np.eye(3), atol=1e-12):
                # With an unrotated root the world box is a box of slide targets:
                # fold it into the target limits, one clip for all six.
                rlo[:3] = np.maximum(rlo[:3], ws_low - origin)
                rhi[:3] = np.minimum(rhi[:3], ws_high - origin)
            else:
                frame = RootFrame(origin, rot, ws_low, ws_high)
        twist_scale = np.array([float(linear_speed)] * 3 + [float(angular_speed)] * 3)
        return cls(twist_scale, float(control_dt), lo, hi, rlo, rhi, PALM_DLS_DAMPING, frame, flying)

    # ------------------------------------------------------------------ shape
    @property
    def n_fingers(self) -> int:
        """Finger entries of an action."""
        return len(self.finger_low)

    @property
    def n_actions(self) -> int:
        """Length of an action: 6 palm twist entries, then the fingers."""
        return 6 + self.n_fingers

    def __eq__(self, other: object) -> bool:
        """Same scaling, ranges, limits and damping (array fields compared by value)."""
        if not isinstance(other, ActionCodec):
            return NotImplemented
        if (self.root_frame is None) != (other.root_frame is None) or self.flying != other.flying:
            return False
        pairs = [(getattr(self, f.name), getattr(other, f.name)) for f in fields(self)
                 if f.name not in ("root_frame", "flying")]
        if self.root_frame is not None:
            pairs += [(getattr(self.root_frame, f.name), getattr(other.root_frame, f.name)) for f in fields(RootFrame)]
        return all(np.array_equal(a, b) for a, b in pairs)

    __hash__ = None  # mutable-looking array fields: compare, do not hash

    # ------------------------------------------------------------------ decode: action -> targets
    def clip_root(self, target: np.ndarray) -> np.ndarray:
        """Clip root targets (6,) to their limits and a flying wrist to the workspace; in place, returned."""
        np.maximum(target, self.root_low, out=target)
        np.minimum(target, self.root_high, out=target)
        return self._clip_to_frame(target)

    def _clip_to_frame(self, target: np.ndarray) -> np.ndarray:
        """Keep a turned root frame's wrist target (6,) in the world box; in place, returned."""
        frame = self.root_frame
        if frame is not None:
            # Slides along a turned root: map the wrist to the world, keep it in the box.
            world = frame.origin + frame.rot @ target[:3]
            np.maximum(world, frame.workspace_low, out=world)
            np.minimum(world, frame.workspace_high, out=world)
            target[:3] = frame.rot.T @ (world - frame.origin)
        return target

    def clip_absolute_root(self, target: np.ndarray) -> np.ndarray:
        """:meth:`clip_root` for absolute root targets (``env.step_targets``, teleoperation); in place, returned.

        A flying wrist's hinge targets are also kept within +-pi there, as they
        always were: the scripted operators' motions were tuned with it (the flip
        script commands the roll past pi and relies on the stop). Palm twists
        (:meth:`decode_root`) are not clipped so.
        """
        self.clip_root(target)
        if self.flying is not None:
            np.clip(target[3:], -math.pi, math.pi, out=target[3:])
        return target

    def decode_root(
        self, action: np.ndarray, root_ctrl: np.ndarray, jac: np.ndarray, out: np.ndarray | None = None
    ) -> np.ndarray:
        """Root targets (6,) after one control period of the palm twist in ``action[:6]`` (already in [-1, 1]).

        ``root_ctrl``: the root targets now; ``jac``: the palm Jacobian (6, 6)
        over the root DoFs; ``out``: a (6,) float64 buffer.
        """
        if self.flying is not None:  # applied to the wrist pose exactly (jac unused)
            out = np.empty(6) if out is None else out
            out[:] = self.flying_targets(np.asarray(action[:6], dtype=float).tolist(),
                                         np.asarray(root_ctrl, dtype=float).tolist())
            return self._clip_to_frame(out)
        # The twist scaled by the control period: a palm displacement and a rotation vector.
        twist = np.multiply(action[:6], self.twist_step, out=self._twist)
        dq = self._dls.solve(jac, twist, out)
        dq += root_ctrl
        return self.clip_root(dq)

    def flying_targets(self, action: Sequence[float], root_ctrl: Sequence[float]) -> list[float]:
        """A flying hand's root targets from its twist entries ``action`` (6 floats in [-1, 1]) and ``root_ctrl`` (6 floats).

        :meth:`decode_root` on plain floats, the env's per-step path (no array
        operation; the same numbers): the twist step applied by
        :meth:`FlyingRoot.step_values`, then clipped to the root limits. A turned
        root frame's world box is not applied here (:meth:`decode_root` applies it).
        """
        ts = self._twist_step_values  # the twist times the control period: a displacement, a rotation vector
        step = (action[0] * ts[0], action[1] * ts[1], action[2] * ts[2],
                action[3] * ts[3], action[4] * ts[4], action[5] * ts[5])
        out = []
        # max(v, low) then min(., high), as clip_root's np.maximum / np.minimum (NaN kept).
        for v, (low, high) in zip(self.flying.step_values(root_ctrl, step), self._root_limit_values):
            out.append(min(max(v, low), high))  # ties and NaN keep v, as numpy's do
        return out

    def decode_fingers(self, action: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """Finger actuator targets of ``action[..., 6:]`` (already in [-1, 1]); ``out``: a buffer to write into."""
        return self.decode_finger_entries(action[..., 6:], out)

    def decode_finger_entries(self, entries: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """:meth:`decode_fingers` of the finger entries alone (``action[..., 6:]``, e.g. a view kept by the env)."""
        out = np.multiply(entries, self.finger_half, out=out)
        np.add(out, self.finger_mid, out=out)
        return out

    def decode(self, action: np.ndarray, root_ctrl: np.ndarray, jac: np.ndarray) -> np.ndarray:
        """Actuator targets (6 + n_f,), root then fingers, that ``env.step(action)`` sets (action clipped to [-1, 1])."""
        a = np.clip(np.asarray(action, dtype=float), -1.0, 1.0)
        if a.shape != (self.n_actions,):
            raise UserError(f"an action must have shape ({self.n_actions},), got {a.shape}")
        return np.r_[self.decode_root(a, np.asarray(root_ctrl, dtype=float), jac), self.decode_fingers(a)]

    # ------------------------------------------------------------------ encode: targets -> action
    def twist_action(self, twist: np.ndarray) -> np.ndarray:
        """Action entries (..., 6), not clipped, of a palm twist (m/s, rad/s)."""
        return np.asarray(twist, dtype=float) / self.twist_scale

    def root_twist(self, jac: np.ndarray, root_velocity: np.ndarray) -> np.ndarray:
        """The palm twist whose root velocity, as the env's DLS solve maps it, is ``root_velocity`` (6,).

        The arm-mounted hands' inverse; a flying hand's exact one is :meth:`twist_to`.
        """
        return self._dls.twist_for(jac, root_velocity)

    def twist_to(self, root_ctrl: np.ndarray, target: np.ndarray, jac: np.ndarray) -> np.ndarray:
        """The palm twist (m/s, rad/s) whose decoding from root targets ``root_ctrl`` gives ``target`` (6,).

        Exact for a flying hand (a pose difference: any Euler triple of the target
        rotation will do); through the DLS inverse for an arm-mounted one.
        """
        root_ctrl, target = np.asarray(root_ctrl, dtype=float), np.asarray(target, dtype=float)
        if self.flying is not None:
            return self.flying.twist_between(root_ctrl, target) / self.control_dt
        return self.root_twist(jac, (target - root_ctrl) / self.control_dt)

    def encode_fingers(self, targets: np.ndarray) -> np.ndarray:
        """Finger action entries (..., n_f), not clipped, that command these finger targets."""
        return (np.asarray(targets, dtype=float) - self.finger_mid) / self._half_or_one

    def encode(self, targets: np.ndarray, root_ctrl: np.ndarray, jac: np.ndarray) -> np.ndarray:
        """The action (float32, clipped to [-1, 1]) whose :meth:`decode` from ``root_ctrl`` is ``targets`` (root, fingers).

        Exact up to rounding where the targets lie within the limits and one
        control period's reach (else the clipped action gets as near as it can).
        """
        targets = np.asarray(targets, dtype=float)
        if targets.shape != (self.n_actions,):
            raise UserError(f"targets must have shape ({self.n_actions},), got {targets.shape}")
        raw = np.r_[self.twist_action(self.twist_to(root_ctrl, targets[:6], jac)), self.encode_fingers(targets[6:])]
        return np.clip(raw, -1.0, 1.0).astype(np.float32)


def _palm_in_root(model: mujoco.MjModel, root_body: int, palm_site: int) -> np.ndarray:
    """The palm site's position in the root body's frame; refused unless the site moves rigidly with the root body."""
    body = int(model.site_bodyid[palm_site])
    while body != root_body:
        if model.body_jntnum[body] > 0 or body == 0:
            raise UserError(f"the palm site {model.site(palm_site).name!r} must move with the root body "
                            "(no joint between them) for a flying hand")
        body = int(model.body_parentid[body])
    data = mujoco.MjData(model)
    mujoco.mj_kinematics(model, data)
    rot = data.xmat[root_body].reshape(3, 3)
    return rot.T @ (data.site_xpos[palm_site] - data.xpos[root_body])

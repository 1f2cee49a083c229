"""Teleoperation of a task env with absolute targets: the paper's filtered, confidence-weighted PD.

:class:`TeleopDriver` wraps a :class:`~manyhands.sim.env.ManyHandsEnv` for the
teleop loop (:mod:`manyhands.teleop.session`, the scripted operator) and for
re-simulating a recording (:mod:`manyhands.retarget`): each :meth:`TeleopDriver.step`
takes a wrist pose (or root joint values) and every finger target, low-pass
filters them (the env's ``teleop_filter_hz``, 5 Hz), switches the finger
actuators to the law u = p Kp e + Kd de/dt (:class:`ConfidenceWeightedPD`),
steps the env once and puts the nominal gains back. Outside a driver step the
model always holds its nominal gains, so ``env.step`` and ``env.reset`` know
nothing of teleoperation. It lives in ``sim`` because both the teleop and the
retarget layers use it.
"""

from __future__ import annotations

import math
from typing import Any

import mujoco
import numpy as np

from manyhands.errors import UserError
from manyhands.filters import LowPassFilter


class ConfidenceWeightedPD:
    """The paper's teleop law ``u = p Kp (x - q) + Kd (dx/dt - dq/dt)`` on position actuators.

    MuJoCo's position actuator gives ``kp (ctrl - q) - kv dq/dt`` with the damping
    integrated implicitly (stable at any gain). Scaling its ``kp`` by the
    confidence ``p`` gives the first term; the target-rate term ``Kd dx/dt`` is a
    generalised force written to ``qfrc_applied``. Only joint-transmission
    actuators are supported (the customized hand: one actuator per joint).
    """

    def __init__(self, model: mujoco.MjModel, actuator_ids: np.ndarray) -> None:
        ids = np.asarray(actuator_ids, dtype=np.intp)
        if np.any(model.actuator_trntype[ids] != int(mujoco.mjtTrn.mjTRN_JOINT)):
            raise UserError("confidence-weighted PD needs joint actuators")
        self.actuator_ids = ids
        self.dof_ids = model.jnt_dofadr[model.actuator_trnid[ids, 0]]
        self.gear = model.actuator_gear[ids, 0].copy()
        self._nominal: tuple[np.ndarray, np.ndarray] | None = None

    def apply(
        self, model: mujoco.MjModel, data: mujoco.MjData, confidence: float, target_rate: np.ndarray | None
    ) -> None:
        """Scale the P gains by ``confidence`` and write the feed-forward ``Kd dx/dt``; :meth:`restore` undoes it."""
        if self._nominal is not None:
            raise RuntimeError("apply() twice without restore(): the nominal gains would be lost")
        ids = self.actuator_ids
        # The gains as they are now are the nominal ones (a reset may have rescaled them).
        kp, bias_p = model.actuator_gainprm[ids, 0].copy(), model.actuator_biasprm[ids, 1].copy()
        kd = -model.actuator_biasprm[ids, 2]
        self._nominal = (kp, bias_p)
        p = min(max(float(confidence), 0.0), 1.0)
        model.actuator_gainprm[ids, 0] = p * kp
        model.actuator_biasprm[ids, 1] = -p * kp
        if target_rate is not None:
            data.qfrc_applied[self.dof_ids] = kd * self.gear * target_rate

    def restore(self, model: mujoco.MjModel, data: mujoco.MjData) -> None:
        """Back to the gains :meth:`apply` found and no feed-forward force."""
        if self._nominal is not None:
            kp, bias_p = self._nominal
            model.actuator_gainprm[self.actuator_ids, 0] = kp
            model.actuator_biasprm[self.actuator_ids, 1] = bias_p
            self._nominal = None
        data.qfrc_applied[self.dof_ids] = 0.0


class TeleopDriver:
    """Steps a task env (wrapped or not) with absolute teleop targets; see the module docstring.

    Make one per env; :meth:`reset` starts an episode (the env's reset and fresh
    filters). Its steps go to the unwrapped env, so a ``TimeLimit`` wrapper does
    not count them.
    """

    def __init__(self, env) -> None:
        self.env = env.unwrapped
        raw = self.env
        self.pd = ConfidenceWeightedPD(raw.model, raw.finger_actuator_ids)
        # The env's teleop_filter_hz uses 0 for "off" (recordings store it so); the filter says it with None.
        cutoff = raw.teleop_filter_hz if raw.teleop_filter_hz > 0 else None
        self.root_filter = LowPassFilter(cutoff, dt=raw.control_dt)
        self.finger_filter = LowPassFilter(cutoff, dt=raw.control_dt)

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[np.ndarray, dict]:
        """Reset the env (as ``env.reset``) and forget the filtered targets."""
        out = self.env.reset(seed=seed, options=options)
        self.restart()
        return out

    def restart(self) -> None:
        """Forget the filtered targets: the next step's targets pass unfiltered (after an env reset made elsewhere)."""
        self.root_filter.reset()
        self.finger_filter.reset()

    def step(
        self, root_target: np.ndarray, finger_targets: np.ndarray, confidence: float = 1.0
    ) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """One control period of teleoperation; returns what ``env.step`` returns.

        ``root_target``: the wrist pose in the world, ``[x, y, z, qw, qx, qy, qz]``
        (7,), or the root joint values (6,). ``finger_targets``: one value per
        finger actuator (for the customized hand: every finger joint, in
        ``hand.finger_joints`` order), rad. ``confidence`` in [0, 1] scales the
        finger P gains.
        """
        env = self.env
        codec = env.action_codec
        root_target = np.asarray(root_target, dtype=float)
        fingers = np.asarray(finger_targets, dtype=float)
        if fingers.shape != (codec.n_fingers,):
            raise UserError(f"finger_targets must have shape ({codec.n_fingers},), got {fingers.shape}")
        if root_target.shape == (7,):
            root_q = env.wrist_pose_to_root(root_target[:3], root_target[3:])
        elif root_target.shape == (6,):
            root_q = root_target
        else:
            raise UserError(f"root_target must be a pose (7,) or root joint values (6,), got {root_target.shape}")
        if self.root_filter.value is not None and env.hand.mounting == "flying":
            # Unwrap the Euler angles next to the filter state so the filter never swings a full turn.
            prev = self.root_filter.value[3:]
            root_q = root_q.copy()
            root_q[3:] = prev + (root_q[3:] - prev + math.pi) % (2 * math.pi) - math.pi
        root_f = self.root_filter(root_q)
        finger_f = self.finger_filter(np.clip(fingers, codec.finger_low, codec.finger_high))
        self.pd.apply(env.model, env.data, confidence, self.finger_filter.rate)
        try:
            return env.step_targets(root_f, finger_f)
        finally:
            self.pd.restore(env.model, env.data)

"""The xArm twin: an object with the SDK's ``XArmAPI`` method names and return codes, backed by the MuJoCo twin.

It mirrors what the controller and the SDK do that the driver depends on (the SDK has
no offline simulator): servo commands only in mode 1 after ``motion_enable`` and
``set_state(0)``, the SDK's joint-range check (-8), return code 1 while a controller
error is held (until ``clean_error``), a speed fault (controller error 24) on a servo
step faster than the joint speed limit, 7-element joint lists, ``emergency_stop``
leaving state 4. Every call is kept in :attr:`XArmTwinAPI.calls`.
"""

from __future__ import annotations

import math
import time

import numpy as np

from manyhands.real import xarm
from manyhands.real.twin import Twin

STATE_MOVING, STATE_READY, STATE_STOPPED = 1, 2, 4
NOT_READY_TO_MOVE = 9


class XArmTwinAPI:
    """Answers the SDK calls :class:`~manyhands.real.xarm.XArm` makes, from a (started) :class:`Twin`."""

    axis = 6

    def __init__(self, twin: Twin, check_joint_limit: bool = True) -> None:
        self.twin = twin
        self.check_joint_limit = check_joint_limit
        self.connected = True
        self.mode = 0
        self.state = STATE_STOPPED
        self.error_code = 0
        self.warn_code = 0
        self.collision_sensitivity = 3
        self.calls: list[tuple[str, tuple]] = []
        self._enabled = False
        self._pending_mode = 0
        self._last_cmd: tuple[float, np.ndarray] | None = None

    # ------------------------------------------------------------------ helpers
    def _log(self, name: str, *args) -> None:
        self.calls.append((name, args))

    def inject_error(self, code: int) -> None:
        """Raise a controller error as the arm would (e.g. 31, collision current): the arm stops."""
        self.error_code = code
        self.state = STATE_STOPPED
        self.twin.hold_arm()

    def _fault(self, code: int) -> int:
        self.inject_error(code)
        self.twin.record("arm_fault", (code,))
        return xarm.HAS_ERROR

    # ------------------------------------------------------------------ SDK surface
    def motion_enable(self, enable=True, servo_id=None) -> int:
        """Enable (or disable) the joint motors."""
        self._log("motion_enable", enable)
        if not self.connected:
            return -1
        self._enabled = bool(enable)
        return 0

    def set_mode(self, mode=0, detection_param=0) -> int:
        """Choose the motion mode; it takes effect with the next ``set_state(0)``, as on the controller."""
        self._log("set_mode", mode)
        if not self.connected:
            return -1
        self._pending_mode = mode
        return 0

    def set_state(self, state=0) -> int:
        """0: ready to move; 4: stop."""
        self._log("set_state", state)
        if not self.connected:
            return -1
        if state == 4:
            self.state = STATE_STOPPED
            self.twin.hold_arm()
        elif state == 0 and self._enabled and not self.error_code:
            self.mode = self._pending_mode
            self.state = STATE_READY
            self._last_cmd = None
        return 0

    def set_collision_sensitivity(self, value, wait=True) -> int:
        """Set the collision-detection sensitivity (0-5)."""
        self._log("set_collision_sensitivity", value)
        self.collision_sensitivity = value
        return 0

    def get_err_warn_code(self, show=False, lang="en"):
        """(code, [error_code, warn_code])."""
        if not self.connected:
            return -1, "xArm is not connect"
        return 0, [self.error_code, self.warn_code]

    def clean_error(self) -> int:
        """Clear the held error; the arm still needs ``motion_enable`` and ``set_state(0)``."""
        self._log("clean_error")
        self.error_code = 0
        self.state = STATE_STOPPED
        return 0

    def emergency_stop(self) -> None:
        """Stop now (state 4); the SDK returns nothing here."""
        self._log("emergency_stop")
        self.state = STATE_STOPPED
        self.twin.hold_arm()
        self.twin.record("arm_stop")

    def set_servo_angle_j(self, angles, speed=None, mvacc=None, mvtime=None, is_radian=None, **kwargs) -> int:
        """One servo-mode target; only the latest runs."""
        self._log("set_servo_angle_j", tuple(angles))
        if not self.connected:
            return -1
        q = np.array(angles[:self.axis], dtype=float) * (1.0 if is_radian else math.pi / 180.0)
        if self.check_joint_limit and (np.any(q < xarm.LOWER - 1e-3) or np.any(q > xarm.UPPER + 1e-3)):
            return -8  # the SDK's own range check, before anything is sent
        if self.error_code:
            return xarm.HAS_ERROR
        if not self._enabled or self.state == STATE_STOPPED or self.mode != xarm.SERVO_MODE:
            return NOT_READY_TO_MOVE
        now = time.monotonic()
        if self._last_cmd is not None:
            t_prev, q_prev = self._last_cmd
            dt = max(now - t_prev, 1.0 / xarm.MAX_RATE_HZ)
            if np.max(np.abs(q - q_prev)) / dt > xarm.VELOCITY_LIMIT:
                return self._fault(24)
        else:
            # The first step is from where the arm stands.
            q_now = self.twin.arm_state()[0]
            if np.max(np.abs(q - q_now)) * xarm.MAX_RATE_HZ > xarm.VELOCITY_LIMIT:
                return self._fault(24)
        self._last_cmd = (now, q)
        self.state = STATE_MOVING
        self.twin.command_arm(q)
        return 0

    def get_joint_states(self, is_radian=None, num=3):
        """(code, [position, velocity, effort]), 7 entries each (the 7th unused on an xArm6)."""
        if not self.connected:
            return -1, "xArm is not connect"
        q, dq = self.twin.arm_state()
        scale = 1.0 if is_radian else 180.0 / math.pi
        return 0, [list(q * scale) + [0.0], list(dq * scale) + [0.0], [0.0] * 7]

    def get_servo_angle(self, servo_id=None, is_radian=None, is_real=False):
        """(code, 7 joint angles)."""
        if not self.connected:
            return -1, "xArm is not connect"
        q = self.twin.arm_state()[0] * (1.0 if is_radian else 180.0 / math.pi)
        return 0, list(q) + [0.0]

    def disconnect(self) -> None:
        """Close the connection."""
        self._log("disconnect")
        self.connected = False

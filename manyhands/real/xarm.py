"""The UFactory xArm6 through the vendor's ``xarm-python-sdk``: servo mode, joint targets streamed at 100 Hz or more.

The driver talks to an ``api`` object with the SDK's method names and return
conventions: :class:`xarm.wrapper.XArmAPI` on the real arm (:meth:`XArm.connect`), or
:class:`manyhands.real.twin_xarm.XArmTwinAPI` in the tests. Everything above that
boundary (start-up sequence, return-code handling, error and warning surfacing, the
250 Hz cap) is this module's code and runs the same against either.

SDK facts used (docs/sim2real/robots.md): ``motion_enable(True)``, ``set_mode(1)``
(servo mode, needed by ``set_servo_angle_j``), ``set_state(0)``; ``set_servo_angle_j``
runs only the latest command, accepts at most 250 Hz and ignores speed / acc / time;
API return codes -1 not connected, -2 not ready, -8 out of range, -9 e-stop, 1 the
controller holds an error, 2 a warning, 9 not ready to move; controller error codes
such as 22 self-collision, 23 joint limit, 24 speed, 31 collision current, 35 safety
boundary, whose titles come from the SDK's own tables when it is installed.
"""

from __future__ import annotations

import contextlib
import importlib
import io
import math
import time
from typing import Any

import numpy as np

from manyhands.errors import UserError
from manyhands.real.robot import ArmTarget, HandTarget, JointState, RobotError, RobotStopped

N_JOINTS = 6
MAX_RATE_HZ = 250.0  # the controller accepts servo commands at most this often
SERVO_MODE = 1
# Joint limits (rad): the SDK's XARM6_X4 table intersected with its 1305 variant, so
# either arm's controller accepts every target the safety layer lets through.
LOWER = np.array([-2 * math.pi, -2.042035, -3.822271, -2 * math.pi, -1.692969, -2 * math.pi])
UPPER = np.array([2 * math.pi, 2.024581, 0.174532, 2 * math.pi, math.pi, 2 * math.pi])
VELOCITY_LIMIT = 4.0  # rad/s, the controller's default joint speed limit

# API return codes (xarm.x3.code.APIState, x_config.UxbusState).
API_CODES = {
    -1: "not connected", -2: "not ready (enable motion, set the mode and the state)", -3: "API exception",
    -7: "joint angle limit", -8: "out of range", -9: "emergency stop",
    1: "the controller has an uncleared error", 2: "the controller has an uncleared warning",
    3: "reply timed out", 9: "not ready to move", 10: "result invalid", 11: "other error", 12: "parameter error",
}
# Controller error titles for when the SDK is absent; the SDK's own table is preferred.
CONTROLLER_ERRORS = {
    1: "emergency stop button on the controller pushed", 2: "emergency IO triggered",
    3: "emergency stop of the three-state switch pressed", 22: "self-collision", 23: "joint angle exceeds limit",
    24: "speed exceeds limit", 31: "collision caused abnormal current", 35: "safety boundary limit",
}
HAS_ERROR, HAS_WARN = 1, 2


def _sdk(module: str):
    """An SDK module, or None without the SDK; quietly (the SDK prints its version on import)."""
    try:
        with contextlib.redirect_stdout(io.StringIO()):
            return importlib.import_module(module)
    except ImportError:
        return None


def error_title(code: int) -> str:
    """The controller error's title, from the SDK's table when installed."""
    codes = _sdk("xarm.core.config.x_code")
    return codes.ControllerError(code).title["en"] if codes else CONTROLLER_ERRORS.get(code, "controller error")


def warn_title(code: int) -> str:
    """The controller warning's title, from the SDK's table when installed."""
    codes = _sdk("xarm.core.config.x_code")
    return codes.ControllerWarn(code).title["en"] if codes else "controller warning"


class XArm:
    """The xArm6 in servo mode, answering the :class:`~manyhands.real.robot.Robot` protocol."""

    n_hand = 0
    n_arm = N_JOINTS

    def __init__(self, api: Any, rate_hz: float = 100.0, collision_sensitivity: int | None = 3) -> None:
        if not 0 < rate_hz <= MAX_RATE_HZ:
            raise UserError(f"xArm servo rate must be in (0, {MAX_RATE_HZ:g}] Hz, got {rate_hz!r}")
        if collision_sensitivity is not None and collision_sensitivity not in range(6):
            raise UserError(f"xArm collision sensitivity must be 0-5, got {collision_sensitivity!r}")
        self.api = api
        self.rate_hz = rate_hz
        self.collision_sensitivity = collision_sensitivity
        self.warnings: list[str] = []  # controller warnings seen, newest last
        self.error: RobotError | None = None
        self._last_send = -math.inf
        self._stopped = False
        self._last_state: JointState | None = None

    @classmethod
    def connect(cls, ip: str, **kwargs) -> XArm:
        """Connect to the arm's controller at ``ip`` with the SDK (radians throughout)."""
        wrapper = _sdk("xarm.wrapper")
        if wrapper is None:
            raise UserError("the xArm driver needs the SDK: pip install 'manyhands[real]'")
        try:
            api = wrapper.XArmAPI(ip, is_radian=True)
        except Exception as exc:  # noqa: BLE001 -- the SDK raises a bare Exception for a refused socket
            raise UserError(f"no xArm controller at {ip} (TCP 502): {exc}") from None
        if not api.connected:
            raise UserError(f"cannot reach the xArm controller at {ip} (TCP 502)")
        return cls(api, **kwargs)

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> JointState:
        """Check for errors, then enable motion, servo mode, ready state; returns the first state."""
        self._check_controller("start")
        if self.collision_sensitivity is not None:
            self._call("set_collision_sensitivity", self.collision_sensitivity)
        self._call("motion_enable", True)
        self._call("set_mode", SERVO_MODE)
        self._call("set_state", 0)
        return self.read()

    def recover(self) -> JointState:
        """Clear a controller error and come back to servo mode (the SDK's clean-error sequence)."""
        self._call("clean_error")
        self.error, self._stopped = None, False
        return self.start()

    def stop(self) -> None:
        """The SDK's emergency stop (state 4: halt, drop the queued command); later commands raise."""
        self._stopped = True
        self.api.emergency_stop()

    def close(self) -> None:
        """Disconnect from the controller."""
        self.api.disconnect()

    # ------------------------------------------------------------------ Robot protocol
    def read(self) -> JointState:
        """Joint positions and velocities (``get_joint_states``; positions only on old firmware)."""
        code, values = self.api.get_joint_states(is_radian=True)
        now = time.monotonic()
        if code == 0:
            q, dq = np.asarray(values[0][:N_JOINTS], float), np.asarray(values[1][:N_JOINTS], float)
        else:
            # get_joint_states needs firmware >= 1.9.0; the positions alone are still worth having.
            code, angles = self.api.get_servo_angle(is_radian=True)
            if code != 0:
                raise self._fail("read", code)
            q = np.asarray(angles[:N_JOINTS], float)
            prev = self._last_state
            dq = (q - prev.arm_q) / (now - prev.stamp) if prev and now > prev.stamp else np.zeros(N_JOINTS)
        self._last_state = JointState(q, dq, JointState.empty(), JointState.empty(), now)
        return self._last_state

    def send_arm(self, target: ArmTarget) -> None:
        """Stream one servo target; waits out the 250 Hz cap; raises RobotError on a controller error."""
        q = ArmTarget.of(target.q, N_JOINTS).q
        if self._stopped:
            raise RobotStopped("the xArm is stopped")
        wait = self._last_send + 1.0 / MAX_RATE_HZ - time.monotonic()
        if wait > 0:
            time.sleep(wait)  # faster commands would be dropped by the controller
        code = self.api.set_servo_angle_j([float(v) for v in q], is_radian=True)
        self._last_send = time.monotonic()
        if code == HAS_WARN:
            self._note_warning()
        elif code != 0:
            raise self._fail("set_servo_angle_j", code)

    def send_hand(self, target: HandTarget) -> None:
        """The xArm carries no hand of its own."""
        raise UserError("the xArm has no hand joints; pair it with a hand in ArmHand")

    # ------------------------------------------------------------------ codes
    def _call(self, name: str, *args) -> None:
        code = getattr(self.api, name)(*args)
        if code == HAS_WARN:
            self._note_warning()
        elif code not in (0, None):
            raise self._fail(name, code)

    def _check_controller(self, what: str) -> None:
        code, values = self.api.get_err_warn_code()
        if code != 0:
            raise self._fail(what, code)
        err, warn = values[:2]
        if warn:
            self.warnings.append(f"xArm warning {warn}: {warn_title(warn)}")
        if err:
            self.error = RobotError(
                f"xArm {what}: controller error {err}: {error_title(err)}; clear it on the arm, then recover()",
                code=err,
            )
            raise self.error

    def _note_warning(self) -> None:
        code, values = self.api.get_err_warn_code()
        warn = values[1] if code == 0 else 0
        if warn:
            self.warnings.append(f"xArm warning {warn}: {warn_title(warn)}")

    def _fail(self, what: str, code: int) -> RobotError:
        """A RobotError for an API return code; a held controller error is named with its own code."""
        if code == HAS_ERROR:
            ret, values = self.api.get_err_warn_code()
            err = values[0] if ret == 0 else 0
            if err:
                self.error = RobotError(f"xArm {what}: controller error {err}: {error_title(err)}", code=err)
                return self.error
        self.error = RobotError(f"xArm {what}: API code {code}: {API_CODES.get(code, 'unknown code')}", code=code)
        return self.error

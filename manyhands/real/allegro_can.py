"""The Allegro hand v4 over CAN (python-can): the hand's published protocol and a driver with a software PD.

Protocol (docs/sim2real/robots.md, from the vendor's ROS driver ``candef.h`` /
``pcan.cpp`` / ``AllegroHandDrv.cpp``): 1 Mbit/s, standard 11-bit ids, arbitration
id = ``(msg_id << 2) | device_id``. The hand streams each finger's four joint
positions (int16 little-endian, raw x 333.3 / 65536 degrees) every 3 ms once the
position period is set; the host answers each full set with four torque frames
(int16 LE PWM counts, PWM = normalized torque x 1200 on the 12 V v4). The hand has
no position loop of its own that we use: :class:`AllegroCAN` closes a PD in software
on every position set, so position targets become PWM at the hand's rate.

Joint order is the hand's CAN order: index 0-3, middle 4-7, ring 8-11, thumb 12-15
(CAN finger 3 is the thumb); :data:`JOINT_NAMES` gives the manyhands model's joint
for each.
"""

from __future__ import annotations

import math
import struct
import threading
import time
from dataclasses import dataclass, field

import can
import numpy as np

from manyhands.errors import UserError
from manyhands.real.robot import ArmTarget, HandTarget, JointState, RobotError, RobotStopped

N_JOINTS = 16
BITRATE = 1_000_000
# Joint i of the CAN order is this joint of the manyhands Allegro model (manyhands.robots.allegro).
JOINT_NAMES: tuple[str, ...] = tuple(f"{f}j{i}" for f in ("ff", "mf", "rf", "th") for i in range(4))

# Message ids (candef.h); the arbitration id adds the device id in the low 2 bits.
MSG_SERVO_ON = 0x40
MSG_SERVO_OFF = 0x41
MSG_TORQUE = 0x60  # + finger 0..3
MSG_POSITION = 0x20  # + finger 0..3
MSG_IMU = 0x30
MSG_TEMPERATURE = 0x38  # + sensor 0..3
MSG_SET_PERIOD = 0x81
MSG_INFO = 0x80
MSG_SERIAL = 0x88

POSITION_PERIOD_MS = 3  # the vendor driver's stream period (333 Hz)
RAW_TO_RAD = 333.3 / 65536.0 * math.pi / 180.0
TORQUE_TO_PWM = {4: 1200.0, 3: 800.0}  # normalized torque -> PWM by hardware version (12 V / 8 V)
INT16 = (-32768, 32767)

# Per-joint PWM clamps (AllegroHandDrv.cpp: PWM_LIMIT_* x 1.5), CAN order.
_FINGER_PWM = (375.0, 675.0, 450.0, 285.0)  # roll, near, middle, far
_THUMB_PWM = (525.0, 405.0, 270.0, 270.0)
PWM_LIMIT = np.array(_FINGER_PWM * 3 + _THUMB_PWM)

# Right-hand joint limits (rad), CAN order; velocity limit (rad/s) of the URDF.
_FINGER_LOWER, _FINGER_UPPER = (-0.47, -0.196, -0.174, -0.227), (0.47, 1.61, 1.709, 1.618)
_THUMB_LOWER, _THUMB_UPPER = (0.263, -0.105, -0.189, -0.162), (1.396, 1.163, 1.644, 1.719)
LOWER = np.array(_FINGER_LOWER * 3 + _THUMB_LOWER)
UPPER = np.array(_FINGER_UPPER * 3 + _THUMB_UPPER)
VELOCITY_LIMIT = 7.0


def arbitration_id(msg_id: int, device_id: int = 0) -> int:
    """The 11-bit CAN id of ``msg_id`` for hand ``device_id`` (0-3)."""
    return ((msg_id << 2) | (device_id & 0x3)) & 0x7FF


def split_id(arb_id: int) -> tuple[int, int]:
    """(msg_id, device_id) of an arbitration id."""
    return arb_id >> 2, arb_id & 0x3


def frame(msg_id: int, data: bytes = b"", device_id: int = 0, remote: bool = False) -> can.Message:
    """A standard-id frame of the Allegro protocol (python-can defaults to extended ids, the hand does not)."""
    return can.Message(
        arbitration_id=arbitration_id(msg_id, device_id), is_extended_id=False, data=data,
        is_remote_frame=remote, dlc=0 if remote else len(data),
    )


def pack_int16(values) -> bytes:
    """Four values as int16 little-endian, saturated to the int16 range."""
    ints = np.clip(np.rint(np.asarray(values, dtype=float)), *INT16).astype(int)
    return struct.pack("<4h", *ints)


def unpack_int16(data: bytes) -> np.ndarray:
    """Four int16 little-endian values."""
    return np.array(struct.unpack("<4h", bytes(data[:8])), dtype=float)


def pack_periods(position_ms: int, imu_ms: int = 0, temperature_ms: int = 0) -> bytes:
    """The payload of MSG_SET_PERIOD: stream periods in ms (0 stops that stream)."""
    return struct.pack("<3H", position_ms, imu_ms, temperature_ms)


def raw_to_rad(raw) -> np.ndarray:
    """Encoder counts to radians."""
    return np.asarray(raw, dtype=float) * RAW_TO_RAD


def rad_to_raw(q) -> np.ndarray:
    """Radians to encoder counts (int16-saturated)."""
    return np.clip(np.rint(np.asarray(q, dtype=float) / RAW_TO_RAD), *INT16)


def clamp_pwm(pwm) -> np.ndarray:
    """PWM counts clamped per joint to :data:`PWM_LIMIT`, as integers."""
    return np.rint(np.clip(np.asarray(pwm, dtype=float), -PWM_LIMIT, PWM_LIMIT))


@dataclass(frozen=True)
class PDGains:
    """Software PD gains in PWM counts per rad (kp) and per rad/s (kd), CAN order."""

    kp: tuple[float, ...]
    kd: tuple[float, ...]

    def __post_init__(self) -> None:
        for name in ("kp", "kd"):
            values = getattr(self, name)
            if len(values) != N_JOINTS or not all(math.isfinite(v) and v >= 0 for v in values):
                raise UserError(f"PD gains {name}: expected {N_JOINTS} non-negative numbers, got {values!r}")

    @classmethod
    def v4(cls) -> PDGains:
        """The ROS 2 driver's v4 gains (pd_gains.yaml, normalized torque x 1200)."""
        finger_p, finger_d = (500.0, 800.0, 900.0, 500.0), (25.0, 50.0, 55.0, 40.0)
        thumb_p, thumb_d = (1000.0, 700.0, 600.0, 600.0), (50.0, 50.0, 50.0, 40.0)
        return cls(finger_p * 3 + thumb_p, finger_d * 3 + thumb_d)

    def pwm(self, target, q, dq) -> np.ndarray:
        """Clamped PWM of the PD law kp (target - q) - kd dq."""
        return clamp_pwm(np.asarray(self.kp) * (target - q) - np.asarray(self.kd) * dq)


@dataclass(frozen=True)
class HandInfo:
    """The hand's answer to MSG_INFO."""

    hardware_version: int
    firmware_version: int
    right: bool
    temperature: int
    servo_on: bool
    status: int

    @classmethod
    def decode(cls, data: bytes) -> HandInfo:
        """Parse the 7-byte payload (hw u16, fw u16, type, temperature, status)."""
        if len(data) < 7:
            raise RobotError(f"Allegro hand info frame too short ({len(data)} bytes)")
        hw, fw, kind, temp, status = struct.unpack("<HHBBB", bytes(data[:7]))
        return cls(hw, fw, kind == 0, temp, bool(status & 0x01), status)


@dataclass
class _Stream:
    """Position-stream bookkeeping (guarded by AllegroCAN._lock)."""

    q: np.ndarray = field(default_factory=lambda: np.zeros(N_JOINTS))
    dq: np.ndarray = field(default_factory=lambda: np.zeros(N_JOINTS))
    stamp: float = -math.inf
    mask: int = 0  # fingers received since the last complete set
    sets: int = 0


class AllegroCAN:
    """The Allegro hand v4 on a python-can bus, answering the :class:`~manyhands.real.robot.Robot` protocol.

    ``send_hand`` sets PD position targets: on every complete position set from the hand
    the PD computes PWM (clamped per joint) and sends the four torque frames, so the
    loop runs at the hand's 333 Hz whatever rate targets arrive at. ``send_torque``
    commands raw PWM instead (the PD then stays off until the next ``send_hand``).
    """

    n_arm = 0
    n_hand = N_JOINTS
    rate_hz = 1000.0 / POSITION_PERIOD_MS

    def __init__(
        self,
        bus: can.BusABC,
        device_id: int = 0,
        gains: PDGains | None = None,
        velocity_alpha: float = 0.3,
        period_ms: int = POSITION_PERIOD_MS,
    ) -> None:
        if device_id not in range(4):
            raise UserError(f"Allegro device id must be 0-3, got {device_id!r}")
        if not 0 < velocity_alpha <= 1:
            raise UserError(f"velocity_alpha must be in (0, 1], got {velocity_alpha!r}")
        self.bus, self.device_id = bus, device_id
        self.gains = gains or PDGains.v4()
        self.velocity_alpha = velocity_alpha  # low-pass weight of the newest finite-difference velocity
        self.period_ms = period_ms
        self.info: HandInfo | None = None
        self.serial: str | None = None
        self.temperatures = np.zeros(4)
        self.imu_raw = np.zeros(3)
        self.torque_to_pwm = TORQUE_TO_PWM[4]
        self.last_pwm = np.zeros(N_JOINTS)
        self.fault: BaseException | None = None
        self._stream = _Stream()
        self._target: np.ndarray | None = None
        self._pwm_hold: np.ndarray | None = None  # raw PWM in torque mode
        self._stopped = False
        self._q_at_last_set = np.zeros(N_JOINTS)
        # Re-entrant: stop() may run from a SIGINT handler that interrupted this thread inside a lock.
        self._lock = threading.RLock()
        self._tx_lock = threading.RLock()  # one writer of torque frames at a time, and none after stop()
        self._first_set = threading.Event()
        self._got_info = threading.Event()
        self._notifier: can.Notifier | None = None

    # ------------------------------------------------------------------ lifecycle
    def start(self, timeout: float = 1.0) -> JointState:
        """Open the stream as the vendor driver does (servo off, info, serial, period, servo on); wait for a state."""
        self._notifier = can.Notifier(self.bus, [self._on_message], timeout=0.01)
        self._send(MSG_SERVO_OFF)
        self._send(MSG_INFO, remote=True)
        self._send(MSG_SERIAL, remote=True)
        self._send(MSG_SET_PERIOD, pack_periods(self.period_ms))
        self._send(MSG_SERVO_ON)
        if not self._first_set.wait(timeout):
            self.close()
            raise RobotError(
                f"no joint positions from the Allegro hand (device {self.device_id}) within {timeout:.2f} s: "
                "check the CAN channel, its 1 Mbit/s bitrate and the hand's power"
            )
        return self.read()

    def close(self) -> None:
        """Stop listening (the bus stays open: its owner shuts it down)."""
        if self._notifier is not None:
            self._notifier.stop()
            self._notifier = None

    def stop(self) -> None:
        """Zero torque on every joint, servo off, stop the stream; later commands raise RobotStopped."""
        with self._tx_lock:
            with self._lock:
                self._stopped = True
                self._target = self._pwm_hold = None
            # Zero torques before servo-off, so no PWM is left applied whatever the firmware does.
            try:
                self._send_pwm(np.zeros(N_JOINTS))
                self._send(MSG_SERVO_OFF)
                self._send(MSG_SET_PERIOD, pack_periods(0))
            except can.CanError as exc:
                raise RobotError(f"Allegro stop: CAN write failed ({exc})") from exc

    # ------------------------------------------------------------------ Robot protocol
    def read(self) -> JointState:
        """The latest complete position set and its filtered velocity."""
        self._raise_fault()
        with self._lock:
            s = self._stream
            return JointState(JointState.empty(), JointState.empty(), s.q.copy(), s.dq.copy(), s.stamp)

    def send_arm(self, target: ArmTarget) -> None:
        """The hand has no arm."""
        raise UserError("the Allegro hand has no arm joints")

    def send_hand(self, target: HandTarget) -> None:
        """Set the PD position targets (rad, CAN order); the PD acts on the next position set."""
        q = HandTarget.of(target.q).q
        self._raise_fault()
        with self._lock:
            if self._stopped:
                raise RobotStopped("the Allegro hand is stopped")
            self._target, self._pwm_hold = q, None

    def send_torque(self, pwm) -> np.ndarray:
        """Command raw PWM counts (clamped per joint) now and on every set; returns what went out."""
        arr = HandTarget.of(pwm).q
        with self._tx_lock:
            with self._lock:
                if self._stopped:
                    raise RobotStopped("the Allegro hand is stopped")
                self._target, self._pwm_hold = None, clamp_pwm(arr)
            return self._send_pwm(self._pwm_hold)

    def wait_info(self, timeout: float = 0.5) -> HandInfo:
        """The hand info (asks again once if it has not come)."""
        if not self._got_info.wait(timeout / 2):
            self._send(MSG_INFO, remote=True)
            if not self._got_info.wait(timeout / 2):
                raise RobotError("the Allegro hand did not answer the info request")
        return self.info

    # ------------------------------------------------------------------ bus side
    def _send(self, msg_id: int, data: bytes = b"", remote: bool = False) -> None:
        self.bus.send(frame(msg_id, data, self.device_id, remote))

    def _send_pwm(self, pwm: np.ndarray) -> np.ndarray:
        pwm = clamp_pwm(pwm)
        for finger in range(4):
            self._send(MSG_TORQUE + finger, pack_int16(pwm[4 * finger: 4 * finger + 4]))
        self.last_pwm = pwm
        return pwm

    def _on_message(self, msg: can.Message) -> None:
        """Notifier callback: decode, and close the PD on every complete position set."""
        try:
            self._handle(msg)
        except Exception as exc:  # noqa: BLE001 -- a bad frame must not kill the listener thread silently
            self.fault = exc

    def _handle(self, msg: can.Message) -> None:
        if msg.is_extended_id or msg.is_remote_frame or msg.is_error_frame:
            return
        msg_id, device = split_id(msg.arbitration_id)
        if device != self.device_id:
            return
        if MSG_POSITION <= msg_id < MSG_POSITION + 4:
            self._on_position(msg_id - MSG_POSITION, msg.data)
        elif msg_id == MSG_INFO:
            self.info = HandInfo.decode(msg.data)
            self.torque_to_pwm = TORQUE_TO_PWM.get(self.info.hardware_version >> 8, TORQUE_TO_PWM[4])
            self._got_info.set()
        elif msg_id == MSG_SERIAL:
            self.serial = bytes(msg.data).decode("ascii", errors="replace")
        elif MSG_TEMPERATURE <= msg_id < MSG_TEMPERATURE + 4:
            self.temperatures[msg_id - MSG_TEMPERATURE] = struct.unpack("<i", bytes(msg.data[:4]))[0]
        elif msg_id == MSG_IMU:
            self.imu_raw = np.array(struct.unpack("<3H", bytes(msg.data[:6])), dtype=float)

    def _on_position(self, finger: int, data: bytes) -> None:
        now = time.monotonic()
        pwm = None
        with self._lock:
            s = self._stream
            q = s.q.copy()
            q[4 * finger: 4 * finger + 4] = raw_to_rad(unpack_int16(data))
            s.mask |= 1 << finger
            if s.mask != 0xF:
                s.q = q
                return
            # A complete set: velocity by finite difference, low-passed (encoder steps are 0.09 mrad).
            if s.sets > 0 and now > s.stamp:
                raw_dq = (q - self._q_at_last_set) / (now - s.stamp)
                s.dq = (1 - self.velocity_alpha) * s.dq + self.velocity_alpha * raw_dq
            s.q, s.stamp, s.mask = q, now, 0
            s.sets += 1
            self._q_at_last_set = q.copy()
            if not self._stopped:
                if self._target is not None:
                    pwm = self.gains.pwm(self._target, q, s.dq)
                elif self._pwm_hold is not None:
                    pwm = self._pwm_hold
        self._first_set.set()
        if pwm is not None:
            with self._tx_lock:
                if not self._stopped:  # stop() may have come between the PD and this write
                    self._send_pwm(pwm)

    def _raise_fault(self) -> None:
        if self.fault is not None:
            raise RobotError(f"Allegro CAN listener failed: {self.fault!r}")

"""The Allegro twin: answers the hand's CAN protocol on a python-can bus from the MuJoCo twin.

It plays the hand's side of :mod:`manyhands.real.allegro_can`: servo on / off, the
info and serial replies to remote frames, the position stream at the period the host
sets, and torque frames turned into finger torques. On python-can's ``virtual``
interface the driver and the twin share one process and one channel, so the tests run
the real driver's code unchanged.
"""

from __future__ import annotations

import struct

import can
import numpy as np

from manyhands.real import allegro_can as ac
from manyhands.real.twin import Twin

HARDWARE_VERSION = 0x0400  # v4 (the driver reads the major version from the high byte)
FIRMWARE_VERSION = 0x0100
SERIAL = "TWIN0001"  # 8 ASCII bytes, as the hand's serial frame carries
TEMPERATURE_C = 35


class AllegroTwin:
    """The hand's side of the CAN link, backed by a :class:`Twin` (which must be started)."""

    def __init__(self, twin: Twin, bus: can.BusABC, device_id: int = 0) -> None:
        self.twin, self.bus, self.device_id = twin, bus, device_id
        self.servo_on = False
        self.muted = False  # True: the hand goes silent (a cut cable, for the watchdog tests)
        self.period_ms = 0
        self.frames_in = 0
        self._pwm = np.zeros(ac.N_JOINTS)
        self._notifier = can.Notifier(bus, [self._on_message], timeout=0.01)
        self._name = f"allegro-{id(self)}"

    def close(self) -> None:
        """Stop streaming and listening (the bus stays open)."""
        self.twin.every(self._name, None)
        self._notifier.stop()

    def _send(self, msg_id: int, data: bytes) -> None:
        if not self.muted:
            self.bus.send(ac.frame(msg_id, data, self.device_id))

    def _on_message(self, msg: can.Message) -> None:
        if msg.is_extended_id or msg.is_error_frame:
            return
        msg_id, device = ac.split_id(msg.arbitration_id)
        if device != self.device_id:
            return
        self.frames_in += 1
        if msg.is_remote_frame:
            self._answer(msg_id)
        elif msg_id == ac.MSG_SERVO_ON:
            self.servo_on = True
            self.twin.record("hand_servo", (1,))
        elif msg_id == ac.MSG_SERVO_OFF:
            self.servo_on = False
            self._pwm[:] = 0.0
            self.twin.record("hand_servo", (0,))
            self.twin.command_hand_pwm(self._pwm)
        elif ac.MSG_TORQUE <= msg_id < ac.MSG_TORQUE + 4:
            # Torque frames while the servo is off are ignored, as the motors are unpowered.
            if self.servo_on:
                finger = msg_id - ac.MSG_TORQUE
                self._pwm[4 * finger: 4 * finger + 4] = ac.unpack_int16(msg.data)
                self.twin.command_hand_pwm(self._pwm)
        elif msg_id == ac.MSG_SET_PERIOD:
            position_ms = struct.unpack("<3H", bytes(msg.data[:6]))[0]
            self.period_ms = position_ms
            self.twin.record("hand_period", (position_ms,))
            self.twin.every(self._name, position_ms / 1000.0 if position_ms else None, self._stream)

    def _answer(self, msg_id: int) -> None:
        if msg_id == ac.MSG_INFO:
            status = 0x01 if self.servo_on else 0x00
            self._send(msg_id, struct.pack("<HHBBB", HARDWARE_VERSION, FIRMWARE_VERSION, 0, TEMPERATURE_C, status))
        elif msg_id == ac.MSG_SERIAL:
            self._send(msg_id, SERIAL.encode("ascii"))
        elif ac.MSG_POSITION <= msg_id < ac.MSG_POSITION + 4:
            self._send_finger(msg_id - ac.MSG_POSITION, self.twin.hand_state()[0])
        elif ac.MSG_TEMPERATURE <= msg_id < ac.MSG_TEMPERATURE + 4:
            self._send(msg_id, struct.pack("<i", TEMPERATURE_C))

    def _send_finger(self, finger: int, q: np.ndarray) -> None:
        self._send(ac.MSG_POSITION + finger, ac.pack_int16(ac.rad_to_raw(q[4 * finger: 4 * finger + 4])))

    def _stream(self) -> None:
        q = self.twin.hand_state()[0]
        for finger in range(4):
            self._send_finger(finger, q)

"""One robot interface: the ``Robot`` protocol, its typed state and targets, and a fixed-rate loop.

Every real driver (:class:`manyhands.real.xarm.XArm`, :class:`manyhands.real.allegro_can.AllegroCAN`),
their pairing (:class:`ArmHand`) and the safety layer (:class:`manyhands.real.safety.SafeRobot`)
answer the same four calls: ``read()`` the joint state, ``send_arm`` / ``send_hand`` joint
targets, and ``stop()``. A part a robot lacks (the hand of a bare arm) has zero joints:
its arrays in :class:`JointState` are empty and sending to it is a :class:`UserError`.

Units: radians, radians per second, seconds of :func:`time.monotonic`. Hand joints are in
the Allegro's CAN order (index 0-3, middle 4-7, ring 8-11, thumb 12-15), see
:data:`manyhands.real.allegro_can.JOINT_NAMES`.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np

from manyhands.errors import UserError


class RobotError(RuntimeError):
    """The robot (or its controller) reported a fault; the message names its code and meaning."""

    def __init__(self, message: str, code: int | None = None) -> None:
        super().__init__(message)
        self.code = code


class RobotStopped(RobotError):
    """A command reached a robot that was stopped (e-stop, watchdog or ``stop()``)."""


def _vector(values, n: int, what: str) -> np.ndarray:
    """``values`` as a finite float vector of length ``n`` or a one-line UserError."""
    try:
        arr = np.asarray(values, dtype=float).reshape(-1)
    except (TypeError, ValueError):
        raise UserError(f"{what}: expected {n} numbers, got {values!r}") from None
    if arr.shape != (n,):
        raise UserError(f"{what}: expected {n} values, got {arr.size}")
    if not np.all(np.isfinite(arr)):
        raise UserError(f"{what}: values must be finite, got {arr.tolist()}")
    return arr


@dataclass(frozen=True)
class JointState:
    """Measured joint positions and velocities of arm and hand, stamped with the time they were measured."""

    arm_q: np.ndarray
    arm_dq: np.ndarray
    hand_q: np.ndarray
    hand_dq: np.ndarray
    stamp: float  # time.monotonic() of the measurement (the newest part's)

    @staticmethod
    def empty() -> np.ndarray:
        """A zero-length vector, the state of a part a robot lacks."""
        return np.zeros(0)


@dataclass(frozen=True)
class ArmTarget:
    """Arm joint position targets (rad)."""

    q: np.ndarray

    @classmethod
    def of(cls, values, n: int = 6) -> ArmTarget:
        """A checked target of ``n`` finite values."""
        return cls(_vector(values, n, "arm target"))


@dataclass(frozen=True)
class HandTarget:
    """Hand joint position targets (rad, CAN order)."""

    q: np.ndarray

    @classmethod
    def of(cls, values, n: int = 16) -> HandTarget:
        """A checked target of ``n`` finite values."""
        return cls(_vector(values, n, "hand target"))


@runtime_checkable
class Robot(Protocol):
    """Read joint state, send arm and hand joint targets at a fixed rate, stop."""

    n_arm: int
    n_hand: int
    rate_hz: float  # the rate targets are meant to be streamed at

    def read(self) -> JointState:
        """The latest measured joint state."""
        ...

    def send_arm(self, target: ArmTarget) -> None:
        """Command arm joint positions (the newest command wins)."""
        ...

    def send_hand(self, target: HandTarget) -> None:
        """Command hand joint positions (the newest command wins)."""
        ...

    def stop(self) -> None:
        """Stop moving now and refuse further commands."""
        ...


class ArmHand:
    """An arm and a hand driven as one :class:`Robot` (e.g. the xArm6 carrying the Allegro)."""

    def __init__(self, arm: Robot, hand: Robot) -> None:
        if arm.n_arm == 0 or hand.n_hand == 0:
            raise UserError("ArmHand needs a robot with arm joints and one with hand joints")
        self.arm, self.hand = arm, hand
        self.n_arm, self.n_hand = arm.n_arm, hand.n_hand
        self.rate_hz = min(arm.rate_hz, hand.rate_hz)

    def read(self) -> JointState:
        """Arm state from the arm, hand state from the hand; stamped with the older of the two."""
        a, h = self.arm.read(), self.hand.read()
        # The older stamp, so a stalled part shows as a stale state to a watchdog.
        return JointState(a.arm_q, a.arm_dq, h.hand_q, h.hand_dq, min(a.stamp, h.stamp))

    def send_arm(self, target: ArmTarget) -> None:
        """Pass to the arm."""
        self.arm.send_arm(target)

    def send_hand(self, target: HandTarget) -> None:
        """Pass to the hand."""
        self.hand.send_hand(target)

    def stop(self) -> None:
        """Stop both, the arm first (it carries the most energy); a fault in one still stops the other."""
        try:
            self.arm.stop()
        finally:
            self.hand.stop()


@dataclass
class RateLoop:
    """Keep a loop at ``rate_hz``: ``tick()`` sleeps to the next deadline and counts overruns.

    A tick that finds its deadline already passed by more than one period counts an
    overrun and restarts the schedule from now instead of bursting to catch up
    (a burst of stale commands is worse than a missed one).
    """

    rate_hz: float
    clock: Callable[[], float] = time.monotonic
    sleep: Callable[[float], None] = time.sleep
    overruns: int = 0
    ticks: int = 0
    _next: float | None = field(default=None, repr=False)

    def __post_init__(self) -> None:
        if not (self.rate_hz > 0 and np.isfinite(self.rate_hz)):
            raise UserError(f"rate must be a positive number of hertz, got {self.rate_hz!r}")

    @property
    def period(self) -> float:
        """Seconds between ticks."""
        return 1.0 / self.rate_hz

    def tick(self) -> float:
        """Wait for the next deadline; returns the time it woke up."""
        now = self.clock()
        if self._next is None:
            self._next = now
        delay = self._next - now
        if delay > 0:
            self.sleep(delay)
            now = self.clock()
        elif -delay > self.period:
            self.overruns += 1
            self._next = now
        self._next += self.period
        self.ticks += 1
        return now

    def run(self, step: Callable[[float], bool | None], duration: float) -> None:
        """Call ``step(t)`` every period for ``duration`` seconds, or until it returns False."""
        end = self.clock() + duration
        while True:
            t = self.tick()
            if t >= end or step(t) is False:
                return

"""The whole twin setup in one object: twin, virtual CAN bus, hand and arm twins, and the real drivers on them."""

from __future__ import annotations

import itertools
from typing import Self

import can

from manyhands.real.allegro_can import AllegroCAN, PDGains
from manyhands.real.robot import ArmHand
from manyhands.real.twin import Twin, TwinConfig
from manyhands.real.twin_allegro import AllegroTwin
from manyhands.real.twin_xarm import XArmTwinAPI
from manyhands.real.xarm import XArm

_channels = itertools.count()


class TwinRig:
    """A started :class:`Twin` with :class:`AllegroCAN` on a virtual bus and :class:`XArm` on the SDK twin.

    ``robot`` is the :class:`ArmHand` of the two real drivers, as ``manyhands deploy``
    would build it on the hardware; the twin's parts stay reachable for tests.
    """

    def __init__(self, config: TwinConfig | None = None, gains: PDGains | None = None,
                 arm_rate_hz: float = 100.0, start: bool = True, twin: Twin | None = None) -> None:
        # ``twin``: one built already (e.g. a task scene's, :class:`~manyhands.real.gap.TwinScene`); config unused then.
        self.twin = (twin or Twin(config)).start()
        # A fresh channel per rig: virtual buses on one channel name share traffic process-wide.
        channel = f"manyhands-twin-{next(_channels)}"
        self.twin_bus = can.Bus(channel=channel, interface="virtual")
        self.driver_bus = can.Bus(channel=channel, interface="virtual")
        self.allegro_twin = AllegroTwin(self.twin, self.twin_bus)
        self.xarm_api = XArmTwinAPI(self.twin)
        self.hand = AllegroCAN(self.driver_bus, gains=gains)
        self.arm = XArm(self.xarm_api, rate_hz=arm_rate_hz)
        self.robot = ArmHand(self.arm, self.hand)
        if start:
            self.hand.start()
            self.arm.start()

    def close(self) -> None:
        """Stop every thread and shut both buses down."""
        self.hand.close()
        self.allegro_twin.close()
        self.twin.close()
        self.twin_bus.shutdown()
        self.driver_bus.shutdown()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

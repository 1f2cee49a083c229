"""The task environments: Relocate, Flip mug, Open door."""

from manyhands.sim.tasks.flip_mug import FlipMugEnv
from manyhands.sim.tasks.open_door import OpenDoorEnv
from manyhands.sim.tasks.relocate import RelocateEnv

__all__ = ["FlipMugEnv", "OpenDoorEnv", "RelocateEnv"]

"""manyhands: teleoperate once with your own hand, train many robot hands.

Importing the package registers the Gymnasium environments
``manyhands/Relocate-v0``, ``manyhands/FlipMug-v0`` and ``manyhands/OpenDoor-v0``
(by entry-point strings: MuJoCo and the task code load on ``gymnasium.make``).
"""

from manyhands.sim.registration import register_envs as _register_envs

__version__ = "0.1.0"

_register_envs()

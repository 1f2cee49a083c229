"""Simulated task scenes and their Gymnasium environments.

Modules:

* :mod:`~manyhands.sim.objects` -- YCB objects as primitives with real sizes and
  masses, the mug, the door with its latch;
* :mod:`~manyhands.sim.ycb` -- real YCB meshes from a directory in the official layout;
* :mod:`~manyhands.sim.scene` -- table, lights, cameras, hand placement for any hand;
* :mod:`~manyhands.sim.controllers` -- palm-velocity control (damped least squares), pose IK;
* :mod:`~manyhands.sim.action_codec` -- :class:`~manyhands.sim.action_codec.ActionCodec`,
  normalized actions <-> actuator targets (used by ``step``, translation and replay);
* :mod:`~manyhands.sim.teleop_driver` -- :class:`~manyhands.sim.teleop_driver.TeleopDriver`,
  the filtered, confidence-weighted PD teleoperation that wraps an env;
* :mod:`~manyhands.sim.dynamics` -- per-reset dynamics randomization;
* :mod:`~manyhands.sim.observation` -- the observation's parts and bounds;
* :mod:`~manyhands.sim.env` -- :class:`~manyhands.sim.env.ManyHandsEnv`, the common machinery;
* :mod:`~manyhands.sim.tasks` -- Relocate, Flip mug, Open door;
* :mod:`~manyhands.sim.registration` -- the Gymnasium ids (registered on ``import manyhands``).

Nothing here is imported by ``import manyhands``; ``gymnasium.make`` loads the
env classes on demand.
"""

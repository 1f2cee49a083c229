"""Dynamics randomization of a task env: object friction and density, finger PD gains, drawn per reset.

Each scale is a positive float (fixed) or a ``(low, high)`` range, from which
every reset draws a fresh value with the env's ``np_random``. The scales live in
the model (not in the MuJoCo state), so a replay from a state needs an env with
the same drawn values (``env.dynamics``).

Writing ``body_mass`` / ``body_inertia`` is not enough on its own: MuJoCo derives
constants from them at compile time (``dof_M0``, ``body_invweight0``,
``dof_invweight0``, ``body_subtreemass``), and for a *simple* body such as a free
object it takes the mass matrix straight from ``dof_M0``. Left stale, a 2x denser
object weighs twice as much (gravity reads ``body_mass``) but accelerates like the
nominal one under every contact force, which blew up grasps under domain
randomization (issue #16; docs/sim2real/training.md#the-mass-matrix-of-a-randomized-object).
:func:`refresh_mass_constants` recomputes them.
"""

from __future__ import annotations

import mujoco
import numpy as np

from manyhands.errors import UserError

Scale = float | tuple[float, float]

# The scales, in the order a reset draws them.
SCALE_NAMES = ("object_friction", "object_density", "finger_kp", "finger_kd")


def check_scale(name: str, value: Scale) -> Scale:
    """Validate a dynamics scale: a positive float or a (low, high) range."""
    if isinstance(value, (tuple, list)):
        if len(value) != 2 or not 0 < value[0] <= value[1]:
            raise UserError(f"{name}: a range must be (low, high) with 0 < low <= high, got {value!r}")
        return (float(value[0]), float(value[1]))
    if not value > 0:
        raise UserError(f"{name}: a scale must be positive, got {value!r}")
    return float(value)


def refresh_mass_constants(model: mujoco.MjModel, scratch: mujoco.MjData) -> None:
    """Recompute the constants MuJoCo derives from masses, inertias and armature (``mj_setConst``).

    ``scratch`` is an ``MjData`` of ``model`` that holds no state anyone needs:
    ``mj_setConst`` works in it at ``qpos0``. On an unchanged model it changes nothing.
    """
    mujoco.mj_setConst(model, scratch)


class DynamicsRandomizer:
    """Applies the scales to the nominal model values they multiply (read once, from the compiled model)."""

    def __init__(
        self, model: mujoco.MjModel, scales: dict[str, Scale],
        object_geoms: np.ndarray, object_bodies: np.ndarray, finger_actuators: np.ndarray,
    ) -> None:
        if tuple(scales) != SCALE_NAMES:
            raise UserError(f"dynamics scales must be {SCALE_NAMES}, got {tuple(scales)}")
        self.scales = dict(scales)
        self._geoms, self._bodies, self._fingers = object_geoms, object_bodies, finger_actuators
        m = model
        self._scratch: mujoco.MjData | None = None  # made when a draw first changes the masses
        self._nominal = {
            "friction": m.geom_friction[object_geoms].copy(),
            "mass": m.body_mass[object_bodies].copy(),
            "inertia": m.body_inertia[object_bodies].copy(),
            "gain": m.actuator_gainprm[finger_actuators, 0].copy(),
            "bias_p": m.actuator_biasprm[finger_actuators, 1].copy(),
            "bias_d": m.actuator_biasprm[finger_actuators, 2].copy(),
        }

    def draw(self, model: mujoco.MjModel, rng: np.random.Generator) -> dict[str, float]:
        """Draw the scales (a range draws from ``rng``), write them into ``model`` (the one given at init); the values drawn."""
        m, nominal = model, self._nominal
        values = {}
        for name, scale in self.scales.items():
            values[name] = rng.uniform(*scale) if isinstance(scale, tuple) else scale
        m.geom_friction[self._geoms] = nominal["friction"] * values["object_friction"]
        mass, inertia = nominal["mass"] * values["object_density"], nominal["inertia"] * values["object_density"]
        # Only when they change (a fixed scale, the common case, writes the same values every
        # reset): the mass matrix must follow them, but mj_setConst is not free.
        if not (np.array_equal(m.body_mass[self._bodies], mass) and np.array_equal(m.body_inertia[self._bodies], inertia)):
            m.body_mass[self._bodies], m.body_inertia[self._bodies] = mass, inertia
            if self._scratch is None:
                self._scratch = mujoco.MjData(model)  # for refresh_mass_constants, never the env's data
            refresh_mass_constants(m, self._scratch)  # else the object keeps its compiled mass matrix
        # Position actuators: force = gain * ctrl + bias_p * q + bias_d * qdot, with
        # gain = kp = -bias_p and bias_d = -kd.
        m.actuator_gainprm[self._fingers, 0] = nominal["gain"] * values["finger_kp"]
        m.actuator_biasprm[self._fingers, 1] = nominal["bias_p"] * values["finger_kp"]
        m.actuator_biasprm[self._fingers, 2] = nominal["bias_d"] * values["finger_kd"]
        return values

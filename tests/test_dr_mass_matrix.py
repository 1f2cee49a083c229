"""A randomized object's mass is the mass MuJoCo integrates with (issue #16: blow-ups under --dr real).

The free object is a *simple* body: MuJoCo takes its mass matrix from the constant
``dof_M0``, not from ``body_mass``. Before the fix the density and size draws wrote
only ``body_mass`` / ``body_inertia``, so a 2x denser can weighed twice as much but
accelerated like the nominal one under every contact force, and grasps blew up.
"""

from __future__ import annotations

import gymnasium as gym
import mujoco
import numpy as np
import pytest

import manyhands  # noqa: F401  (registers the envs)
from manyhands.sim.dynamics import refresh_mass_constants
from manyhands.sim.randomization import DomainRandomization, make

RELOCATE = "manyhands/Relocate-v0"
# The draws of the demo that blew up first (docs/sim2real/training.md#the-mass-matrix-of-a-randomized-object).
DENSITY, SIZE = 1.72, 1.078


def _free_accelerations(env, force: float, torque: float) -> tuple[float, float, float, float]:
    """The object's vertical and yaw accelerations under an applied force and torque, alone in the air."""
    u = env.unwrapped
    m = u.model
    obj = u.object_body_id
    d = mujoco.MjData(m)  # a fresh state: the env's own is left alone
    d.qpos[:] = m.qpos0
    joint = m.body_jntadr[obj]
    qadr, vadr = m.jnt_qposadr[joint], m.jnt_dofadr[joint]
    d.qpos[qadr : qadr + 3] = (0.0, 0.0, 1.5)  # far above the table and the hand: no contact
    d.qpos[qadr + 3 : qadr + 7] = (1.0, 0.0, 0.0, 0.0)
    d.qfrc_applied[vadr + 2] = force
    d.qfrc_applied[vadr + 5] = torque  # about the body's z axis (the can's axis)
    mujoco.mj_forward(m, d)
    assert d.ncon == 0
    return d.qacc[vadr + 2], d.qacc[vadr + 5], m.body_mass[obj], m.body_inertia[obj, 2]


@pytest.mark.parametrize(("dr", "mass_scale"), [
    (DomainRandomization(object_density_scale=(DENSITY, DENSITY)), DENSITY),
    (DomainRandomization(object_size_scale=(SIZE, SIZE)), SIZE**3),
    (DomainRandomization(object_density_scale=(DENSITY, DENSITY), object_size_scale=(SIZE, SIZE)), DENSITY * SIZE**3),
])
def test_the_object_accelerates_by_its_randomized_mass_and_inertia(dr, mass_scale):
    env = make(RELOCATE, dr, seed=0, object="tomato_soup_can")
    nominal_mass = gym.make(RELOCATE, object="tomato_soup_can").unwrapped
    nominal_mass = nominal_mass.model.body_mass[nominal_mass.object_body_id]
    for seed in (0, 1):  # every reset, not only the first
        env.reset(seed=seed)
        force, torque = 10.0, 1e-3
        acc, yaw_acc, mass, izz = _free_accelerations(env, force, torque)
        assert mass == pytest.approx(mass_scale * nominal_mass)
        g = -env.unwrapped.model.opt.gravity[2]
        # Before the fix: (F - m g) / m_nominal, 2.5x too fast for a can 2.15x heavier (and gravity 2.15 g).
        assert acc == pytest.approx(force / mass - g, rel=1e-9)
        assert yaw_acc == pytest.approx(torque / izz, rel=1e-9)
    env.close()


def test_the_mass_matrix_follows_the_env_s_own_density_scale():
    env = gym.make(RELOCATE, object="tomato_soup_can", object_density_scale=2.0)
    u = env.unwrapped
    env.reset(seed=0)
    m, d = u.model, u.data
    mujoco.mj_forward(m, d)
    full = np.zeros((m.nv, m.nv))
    mujoco.mj_fullM(m, d, full)
    vadr = m.jnt_dofadr[m.body_jntadr[u.object_body_id]]
    obj = u.object_body_id
    np.testing.assert_allclose(np.diag(full)[vadr : vadr + 6], np.r_[[m.body_mass[obj]] * 3, m.body_inertia[obj]])
    env.close()


def test_refreshing_an_unchanged_model_changes_nothing():
    # The nominal (no-DR) physics stays bit for bit what it was.
    u = gym.make(RELOCATE, hand="xarm6_allegro", object="tomato_soup_can").unwrapped
    m = u.model
    fields = [f for f in dir(m) if not f.startswith("_") and isinstance(getattr(m, f), np.ndarray)]
    before = {f: getattr(m, f).copy() for f in fields}
    refresh_mass_constants(m, mujoco.MjData(m))
    changed = [f for f in fields if not np.array_equal(getattr(m, f), before[f])]
    assert changed == []

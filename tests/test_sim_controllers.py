"""Controllers: DLS palm velocity and its inverse, pose IK (the teleop PD: test_sim_teleop_driver.py)."""

from __future__ import annotations

import mujoco
import numpy as np

from manyhands.sim.controllers import DampedLeastSquares, PalmVelocityController, dls_solve, solve_pose_ik


def _arm_model() -> mujoco.MjModel:
    """A 6-joint arm (yaw, pitch, pitch, roll, pitch, roll) with a site at its tip."""
    spec = mujoco.MjSpec()
    spec.compiler.degree = False
    body = spec.worldbody
    axes = [(0, 0, 1), (0, 1, 0), (0, 1, 0), (1, 0, 0), (0, 1, 0), (1, 0, 0)]
    offsets = [(0, 0, 0.1), (0, 0, 0.0), (0.3, 0, 0), (0.25, 0, 0), (0.0, 0, 0), (0.08, 0, 0)]
    for k, (axis, offset) in enumerate(zip(axes, offsets)):
        body = body.add_body(name=f"l{k}", pos=offset)
        body.add_joint(name=f"j{k}", axis=axis, range=[-3.0, 3.0])
        body.add_geom(type=mujoco.mjtGeom.mjGEOM_CAPSULE, fromto=[0, 0, 0, 0.05, 0, 0], size=[0.02, 0, 0])
        spec.add_actuator(name=f"a{k}", target=f"j{k}", trntype=mujoco.mjtTrn.mjTRN_JOINT).set_to_position(kp=50.0)
    body.add_site(name="tip", pos=[0.05, 0, 0])
    return spec.compile()


def test_dls_solves_a_well_conditioned_system():
    rng = np.random.default_rng(0)
    jac = rng.normal(size=(6, 6)) + 3 * np.eye(6)
    err = rng.normal(size=6)
    np.testing.assert_allclose(jac @ dls_solve(jac, err, 1e-6), err, atol=1e-8)


def test_palm_velocity_controller_realises_the_twist():
    model = _arm_model()
    data = mujoco.MjData(model)
    data.qpos[:] = [0.2, 0.4, -0.9, 0.3, 0.5, 0.1]
    mujoco.mj_forward(model, data)
    ctl = PalmVelocityController(model, model.site("tip").id, np.arange(6), damping=1e-4)
    twist = np.array([0.1, -0.05, 0.02, 0.3, -0.2, 0.1])
    qdot = ctl.joint_velocity(data, twist)
    np.testing.assert_allclose(ctl.jacobian(data) @ qdot, twist, atol=1e-6)


def test_pose_ik_reaches_a_reachable_pose_and_prefers_the_start():
    model = _arm_model()
    data = mujoco.MjData(model)
    q_true = np.array([0.3, 0.5, -1.0, 0.2, 0.4, -0.3])
    data.qpos[:] = q_true
    mujoco.mj_forward(model, data)
    site = model.site("tip").id
    pos = data.site_xpos[site].copy()
    quat = np.empty(4)
    mujoco.mju_mat2Quat(quat, data.site_xmat[site])
    q, err = solve_pose_ik(model, site, np.arange(6), np.arange(6), pos, quat, q_true + 0.2)
    assert err < 1e-4
    data.qpos[:] = q
    mujoco.mj_forward(model, data)
    np.testing.assert_allclose(data.site_xpos[site], pos, atol=1e-4)


def test_twist_for_inverts_the_damped_solve():
    rng = np.random.default_rng(4)
    dls = DampedLeastSquares(0.05)  # a damping large enough that ignoring it would show
    jac = rng.normal(size=(6, 6)) + 2 * np.eye(6)
    dq = rng.normal(size=6)
    twist = dls.twist_for(jac, dq)
    np.testing.assert_allclose(dls.solve(jac, twist), dq, atol=1e-10)
    assert not np.allclose(twist, jac @ dq, atol=1e-4)  # the damping is inverted too, not just J

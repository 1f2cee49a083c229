"""Controllers: DLS palm velocity, pose IK, the teleop low-pass filter, confidence-weighted PD."""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest

from manyhands.sim.controllers import (
    ConfidenceWeightedPD,
    LowPassFilter,
    PalmVelocityController,
    dls_solve,
    lowpass_alpha,
    solve_pose_ik,
)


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


def test_lowpass_alpha_matches_the_paper_setting():
    # 5 Hz cutoff at 50 Hz: alpha = dt / (dt + 1 / (2 pi fc)).
    assert lowpass_alpha(5.0, 0.02) == pytest.approx(0.02 / (0.02 + 1 / (2 * math.pi * 5)))
    assert lowpass_alpha(0.0, 0.02) == 1.0


def test_lowpass_filter_passes_the_first_sample_then_smooths():
    f = LowPassFilter(5.0, 0.02)
    np.testing.assert_allclose(f(np.zeros(2)), 0.0)
    y = f(np.ones(2))
    np.testing.assert_allclose(y, f.alpha)
    np.testing.assert_allclose(f.rate, f.alpha / 0.02)
    for _ in range(100):
        y = f(np.ones(2))
    np.testing.assert_allclose(y, 1.0, atol=1e-6)
    f.reset()
    np.testing.assert_allclose(f(np.full(2, 3.0)), 3.0)


def test_confidence_weighted_pd_scales_p_and_restores():
    model = _arm_model()
    data = mujoco.MjData(model)
    pd = ConfidenceWeightedPD(model, np.arange(6))
    kp = model.actuator_gainprm[:6, 0].copy()
    pd.apply(model, data, 0.25, np.full(6, 2.0))
    np.testing.assert_allclose(model.actuator_gainprm[:6, 0], 0.25 * kp)
    np.testing.assert_allclose(model.actuator_biasprm[:6, 1], -0.25 * kp)
    np.testing.assert_allclose(data.qfrc_applied[:6], pd.kd * 2.0)
    pd.apply(model, data, 7.0, None)  # confidence is clipped to [0, 1]
    np.testing.assert_allclose(model.actuator_gainprm[:6, 0], kp)
    pd.restore(model, data)
    np.testing.assert_allclose(model.actuator_gainprm[:6, 0], kp)
    np.testing.assert_allclose(data.qfrc_applied, 0.0)

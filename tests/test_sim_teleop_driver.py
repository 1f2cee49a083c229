"""TeleopDriver: filtered absolute targets, confidence-weighted PD that is undone after every step."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

import manyhands  # noqa: F401
from manyhands.errors import UserError
from manyhands.sim.tasks import FlipMugEnv, RelocateEnv
from manyhands.sim.teleop_driver import ConfidenceWeightedPD, TeleopDriver


@pytest.fixture(scope="module")
def relocate():
    return RelocateEnv("customized")


def _arm_model() -> mujoco.MjModel:
    """Two position-actuated hinges in a chain."""
    spec = mujoco.MjSpec()
    body = spec.worldbody
    for k in range(2):
        body = body.add_body(name=f"l{k}", pos=[0.1 * k, 0, 0])
        body.add_joint(name=f"j{k}", axis=[0, 1, 0], range=[-1.0, 1.0])
        body.add_geom(type=mujoco.mjtGeom.mjGEOM_CAPSULE, fromto=[0, 0, 0, 0.1, 0, 0], size=[0.02, 0, 0])
        spec.add_actuator(name=f"a{k}", target=f"j{k}", trntype=mujoco.mjtTrn.mjTRN_JOINT).set_to_position(kp=50.0, kv=2.0)
    return spec.compile()


def test_confidence_weighted_pd_scales_p_and_restores_exactly():
    model = _arm_model()
    data = mujoco.MjData(model)
    pd = ConfidenceWeightedPD(model, np.arange(2))
    kp, bias = model.actuator_gainprm[:2, 0].copy(), model.actuator_biasprm[:2, :3].copy()
    pd.apply(model, data, 0.25, np.full(2, 2.0))
    np.testing.assert_allclose(model.actuator_gainprm[:2, 0], 0.25 * kp)
    np.testing.assert_allclose(model.actuator_biasprm[:2, 1], -0.25 * kp)
    np.testing.assert_allclose(data.qfrc_applied[:2], 2.0 * 2.0)  # Kd dx/dt, Kd = kv
    with pytest.raises(RuntimeError):
        pd.apply(model, data, 1.0, None)  # a second apply would take the scaled gains for nominal
    pd.restore(model, data)
    np.testing.assert_array_equal(model.actuator_gainprm[:2, 0], kp)
    np.testing.assert_array_equal(model.actuator_biasprm[:2, :3], bias)
    np.testing.assert_array_equal(data.qfrc_applied, 0.0)
    pd.apply(model, data, 7.0, None)  # confidence is clipped to [0, 1]
    np.testing.assert_allclose(model.actuator_gainprm[:2, 0], kp)
    pd.restore(model, data)


def test_targets_are_reached_and_filtered(relocate):
    env = relocate
    m = env.model
    driver = TeleopDriver(env)
    driver.reset(seed=0)
    root_body = m.body(env.hand.root_body).id
    fingers = env.action_codec.finger_mid.copy()
    target_pose = np.r_[env.data.xpos[root_body] + [0.05, 0.02, -0.03], 1.0, 0.0, 0.0, 0.0]
    for _ in range(40):
        driver.step(target_pose, fingers, confidence=1.0)
    np.testing.assert_allclose(env.data.xpos[root_body], target_pose[:3], atol=0.005)
    q = env.data.qpos[[m.joint(n).qposadr[0] for n in env.hand.all_finger_joints]]
    np.testing.assert_allclose(q, fingers, atol=0.02)
    # The filter: one step from rest moves the commanded target only alpha of the way.
    driver.reset(seed=0)
    rest = env.data.ctrl[env.finger_actuator_ids].copy()
    x_act = m.actuator(env.hand.root_actuators[0]).id
    driver.step(np.zeros(6), rest, 1.0)
    driver.step(np.r_[0.1, 0, 0, 0, 0, 0], rest, 1.0)
    assert env.data.ctrl[x_act] == pytest.approx(0.1 * driver.root_filter.alpha)
    # A reset forgets the filter: the first target passes unfiltered.
    driver.reset(seed=0)
    driver.step(np.r_[0.1, 0, 0, 0, 0, 0], rest, 1.0)
    assert env.data.ctrl[x_act] == pytest.approx(0.1)


def test_gains_are_nominal_outside_every_step(relocate):
    env = relocate
    m = env.model
    driver = TeleopDriver(env)
    driver.reset(seed=0)
    ids = env.finger_actuator_ids
    kp, bias = m.actuator_gainprm[ids, 0].copy(), m.actuator_biasprm[ids, :3].copy()
    rest = env.data.ctrl[ids].copy()
    curl = env.action_codec.finger_high.copy()
    q_ids = [m.joint(n).qposadr[0] for n in env.hand.all_finger_joints]
    q0 = env.data.qpos[q_ids].copy()
    gap = {}
    for confidence in (0.0, 1.0):
        driver.reset(seed=0)
        for _ in range(10):  # a constant target: filtered at once, no feed-forward rate
            driver.step(np.zeros(6), curl, confidence)
            np.testing.assert_array_equal(m.actuator_gainprm[ids, 0], kp)
            np.testing.assert_array_equal(m.actuator_biasprm[ids, :3], bias)
            assert np.all(env.data.qfrc_applied == 0.0)
        gap[confidence] = np.abs(env.data.qpos[q_ids] - curl).mean() / np.abs(q0 - curl).mean()
    # Yet inside the steps confidence 0 took the P action away: only full confidence curls the fingers.
    assert gap[1.0] < 0.3 and gap[0.0] > 0.8
    with pytest.raises(UserError):
        driver.step(np.zeros(5), rest)
    with pytest.raises(UserError):
        driver.step(np.zeros(6), rest[:-1])


def test_restores_the_gains_a_reset_drew():
    env = RelocateEnv("customized", finger_kp_scale=(0.5, 1.5))
    driver = TeleopDriver(env)
    ids = env.finger_actuator_ids
    for seed in (0, 1):
        driver.reset(seed=seed)
        drawn = env.model.actuator_gainprm[ids, 0].copy()
        driver.step(np.zeros(6), env.data.ctrl[ids].copy(), 0.3)
        np.testing.assert_array_equal(env.model.actuator_gainprm[ids, 0], drawn)
    assert env.dynamics["finger_kp"] != 1.0


def test_filter_cutoff_comes_from_the_env_and_zero_turns_it_off():
    env = FlipMugEnv("customized", teleop_filter_hz=0.0)
    driver = TeleopDriver(env)
    assert driver.root_filter.alpha == 1.0
    driver.reset(seed=0)
    rest = env.data.ctrl[env.finger_actuator_ids].copy()
    driver.step(np.zeros(6), rest)
    driver.step(np.r_[0.05, 0, 0, 0, 0, 0], rest)
    assert env.data.ctrl[env.model.actuator(env.hand.root_actuators[0]).id] == pytest.approx(0.05, abs=1e-15)
    with pytest.raises(UserError, match="teleop_filter_hz"):
        FlipMugEnv("customized", teleop_filter_hz=-1.0)


def test_wrist_pose_with_rotation():
    env = FlipMugEnv("customized")
    driver = TeleopDriver(env)
    driver.reset(seed=0)
    root = env.model.body(env.hand.root_body).id
    quat = np.empty(4)
    mujoco.mju_axisAngle2Quat(quat, np.array([1.0, 0.3, 0.2]) / np.linalg.norm([1.0, 0.3, 0.2]), 0.6)
    pose = np.r_[env.data.xpos[root] + [0.0, 0.0, 0.05], quat]
    rest = env.data.ctrl[env.finger_actuator_ids].copy()
    for _ in range(60):
        driver.step(pose, rest, 1.0)
    assert abs(np.dot(env.data.xquat[root], quat)) > 0.999
    np.testing.assert_allclose(env.data.xpos[root], pose[:3], atol=0.005)

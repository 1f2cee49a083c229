"""Rotation slack: the flying root's Euler hinges as bounded, penalized variables of the one retargeting objective."""

from __future__ import annotations

import functools

import mujoco
import numpy as np
import pytest
from conftest import customized_source as _customized_source

from manyhands.geometry import mat_to_euler_xyz
from manyhands.retarget import HandKinematics, RetargetConfig, retarget_trajectory
from manyhands.retarget.clearance import ObjectTrack, ObstacleGeom
from manyhands.retarget.problem import KeypointProblem
from manyhands.retarget.trajectory import position_problem
from manyhands.robots.registry import build_hand

SPHERE = int(mujoco.mjtGeom.mjGEOM_SPHERE)
RADIUS = 0.015


@functools.cache
def _hand(name: str):
    return build_hand(name)


def _turn(axis: np.ndarray, angle: float) -> np.ndarray:
    """Rotation matrix of ``angle`` (rad) about the unit ``axis``."""
    out = np.empty(9)
    quat = np.empty(4)
    mujoco.mju_axisAngle2Quat(quat, np.asarray(axis, dtype=float), angle)
    mujoco.mju_quat2Mat(out, quat)
    return out.reshape(3, 3)


def _misreported_wrist(angle: float):
    """The customized source with its wrist orientation reported turned by ``angle`` (the fingers where they were)."""
    source = _customized_source()
    w_pos, w_rot = source.wrist()
    off = _turn(np.array([1.0, 2.0, -1.0]) / np.sqrt(6.0), angle)
    positions = {name: track for name, track in source.positions.items()}
    return positions, w_pos, np.einsum("tij,jk->tik", w_rot, off)


@pytest.mark.parametrize("name", ["svh", "allegro", "adroit"])
def test_compiled_tree_matches_mujoco_with_the_root_hinges(name: str) -> None:
    """The solver's kinematics turns the root about its hinges as MuJoCo does (keypoints and Jacobian)."""
    hand = _hand(name)
    kin = HandKinematics(hand, [k.site for k in hand.keypoints], root_slack=0.02, rotation_slack=0.4)
    assert kin.free_names[:6] == hand.root_joints and kin.n_root_slack == 6
    problem = KeypointProblem(kin, [0], [-1], [1.0], 0.0)
    x = kin.clip(kin.default_free() + np.random.default_rng(3).uniform(-0.4, 0.4, kin.n_free))
    pos, jac, _ = problem.tree.positions_and_jacobian(x)
    rot = problem.root_rot
    np.testing.assert_allclose(pos, (kin.positions(x) - problem.root_pos) @ rot, atol=1e-12)
    mj = kin.jacobian().reshape(-1, 3, kin.n_free)
    np.testing.assert_allclose(jac, np.einsum("ji,kjn->kin", rot, mj).reshape(jac.shape), atol=1e-12)


def test_rotation_slack_gradient_matches_finite_differences() -> None:
    """With the root turned, shifted and near an obstacle, the objective's gradient is its cost's derivative."""
    hand = _hand("svh")
    config = RetargetConfig(hand="svh", root_slack=0.04, root_slack_weight=0.3, root_rotation_slack=0.5,
                            root_rotation_slack_weight=0.05, clearance=0.02).resolve(hand)
    ball = ObstacleGeom(body=0, type=SPHERE, size=(RADIUS, 0.0, 0.0), pos=(0.0, 0.0, 0.0), quat=(1.0, 0.0, 0.0, 0.0))
    track = ObjectTrack(("ball",), (ball,), np.zeros((1, 1, 3)), np.eye(3)[None, None], np.full(1, 0.05))
    problem = position_problem(hand, config, track)
    kin = problem.kin
    turn = [kin.free_names.index(n) for n in kin.turn_names]
    x = kin.clip(kin.default_free() + 0.15 * (kin.upper - kin.default_free()).clip(max=1.0))
    x[turn] = [0.2, -0.3, 0.25]
    x_prev = x.copy()
    x_prev[turn] = [0.1, -0.2, 0.3]
    tip = kin.positions(x)[[s for s, _ in config.keypoints].index("ff_tip")].copy()
    kin.set_obstacle_poses(np.array([tip + [0.0, 0.0, -(RADIUS - 0.005)]]), np.eye(3)[None])
    kin.positions(x)
    assert len(kin.obstacle_gaps(0.02)[0]) > 0  # the clearance rows are there at x
    targets = problem.local_positions(x) + 0.01
    grad = problem.gradient(x, targets, x_prev, required=0.02)
    eps = 1e-6
    fd = np.array([
        (problem.cost(x + eps * e, targets, x_prev, required=0.02)
         - problem.cost(x - eps * e, targets, x_prev, required=0.02)) / (2 * eps)
        for e in np.eye(kin.n_free)
    ])
    np.testing.assert_allclose(grad, fd, rtol=1e-3, atol=2e-5)
    assert np.abs(grad[turn]).min() > 1e-3  # the turn's columns are in it, prior included
    flat = position_problem(hand, RetargetConfig(hand="svh", root_slack=0.04, root_rotation_slack=0.5,
                                                 root_rotation_slack_weight=0.0).resolve(hand))
    assert flat.prior[turn].max() == 0 and problem.prior[turn].tolist() == [0.05] * 3


def test_rotation_slack_turns_the_root_within_its_bound_and_the_root_joints_carry_it() -> None:
    """A wrist reported turned by 0.3 rad: the slack turns the root back (each Euler angle within the bound),
    the keypoint error falls, and the returned root joints place the keypoints where the solver had them."""
    positions, w_pos, w_rot = _misreported_wrist(0.3)
    hand = _hand("allegro")
    pinned = retarget_trajectory(positions, hand, RetargetConfig(hand="allegro"), wrist_pos=w_pos, wrist_rot=w_rot)
    bound = 0.12
    config = RetargetConfig(hand="allegro", root_rotation_slack=bound, root_rotation_slack_weight=1e-3)
    loose = retarget_trajectory(positions, hand, config, wrist_pos=w_pos, wrist_rot=w_rot)
    assert loose.joint_names == pinned.joint_names and "max_root_shift_mm" not in loose.info
    assert loose.keypoint_error.mean() < pinned.keypoint_error.mean() - 0.001  # by over 1 mm
    # The turn off the wrist: the pinned root's rotation to the loose one's, as the x-y-z hinges of the root.
    kin = HandKinematics(hand, (), include_root=True)
    body = kin.model.body(hand.root_body).id

    def root_rot(q: np.ndarray) -> np.ndarray:
        kin.positions(kin.free(q))
        return kin.data.xmat[body].reshape(3, 3).copy()

    turns = np.stack([root_rot(a).T @ root_rot(b) for a, b in zip(pinned.q, loose.q, strict=True)])
    euler = mat_to_euler_xyz(turns)
    assert np.abs(euler).max() <= bound + 1e-9
    assert np.abs(euler).max() > 0.9 * bound  # a 0.3 rad error needs all of it
    angle = np.degrees(np.arccos(np.clip((np.trace(turns, axis1=1, axis2=2) - 1) / 2, -1, 1)))
    assert loose.info["max_root_turn_deg"] == pytest.approx(angle.max(), abs=1e-6)
    # The world keypoint error (from the returned root and finger joints) is the solver's own.
    local = retarget_trajectory(positions, hand, config, wrist_pos=w_pos, wrist_rot=w_rot, include_root=False)
    np.testing.assert_allclose(loose.keypoint_error, local.keypoint_error, atol=1e-9)


def test_zero_rotation_slack_is_the_old_solution() -> None:
    """No rotation slack: the old problem exactly; a slack pinned at 1e-12 rad: the same solution."""
    positions, w_pos, w_rot = _misreported_wrist(0.2)
    hand = _hand("svh")
    base = {"hand": "svh", "root_slack": 0.04, "root_slack_weight": 0.3}
    old = retarget_trajectory(positions, hand, RetargetConfig(**base), wrist_pos=w_pos, wrist_rot=w_rot)
    zero = retarget_trajectory(positions, hand, RetargetConfig(**base, root_rotation_slack=0.0), wrist_pos=w_pos,
                               wrist_rot=w_rot)
    np.testing.assert_array_equal(zero.q, old.q)
    assert "max_root_turn_deg" not in zero.info
    pinned = retarget_trajectory(positions, hand, RetargetConfig(**base, root_rotation_slack=1e-12), wrist_pos=w_pos,
                                 wrist_rot=w_rot)
    assert pinned.info["max_root_turn_deg"] < 1e-9
    np.testing.assert_allclose(pinned.q, old.q, atol=1e-5)


def test_rotation_slack_is_validated() -> None:
    """Only a flying root turns, by less than a quarter turn per angle."""
    with pytest.raises(ValueError, match="flying root"):
        HandKinematics(_hand("xarm6_allegro"), (), rotation_slack=0.2)
    with pytest.raises(ValueError, match="below pi/2"):
        RetargetConfig(hand="svh", root_rotation_slack=1.6)
    with pytest.raises(ValueError, match="rotation_slack_weight"):
        RetargetConfig(hand="svh", root_rotation_slack_weight=-1.0)
    assert RetargetConfig(hand="svh", root_rotation_slack=0.3).root.rotation_slack == 0.3

"""The parametric hand: shape space, kinematics, joint limits, shape and pose fitting."""

from __future__ import annotations

import json

import numpy as np
import pytest

from manyhands.hand import (
    BONE_NAMES,
    FINGER_LANDMARKS,
    FINGERS,
    JOINT_NAMES,
    N_SHAPE,
    PASSIVE_DOF,
    PASSIVE_SIGMA,
    POSE_LOWER,
    POSE_UPPER,
    SHAPE_BASIS,
    TIP_LANDMARKS,
    HandShape,
    clip_pose,
    fit_pose,
    fit_shape,
    flat_pose,
    forward_kinematics,
    mirror_left,
    random_pose,
    random_pose_sequence,
    rest_skeleton,
    within_limits,
)


def _random_rotations(rng: np.random.Generator, n: int) -> np.ndarray:
    """Uniform random rotations (n, 3, 3) from unit quaternions."""
    q = rng.normal(size=(n, 4))
    w, x, y, z = (q / np.linalg.norm(q, axis=1, keepdims=True)).T
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        axis=-2,
    )


def _turning_wrist(n: int) -> tuple[np.ndarray, np.ndarray]:
    """A wrist drifting and turning smoothly about z then x: (n, 3), (n, 3, 3)."""
    t = np.linspace(0.0, 1.0, n)
    yaw, roll = 0.8 * np.sin(2 * np.pi * t), 0.6 * t
    rz = np.zeros((n, 3, 3))
    rz[:, 0, 0], rz[:, 0, 1], rz[:, 1, 0], rz[:, 1, 1], rz[:, 2, 2] = (
        np.cos(yaw), -np.sin(yaw), np.sin(yaw), np.cos(yaw), 1.0,
    )  # fmt: skip
    rx = np.zeros((n, 3, 3))
    rx[:, 0, 0], rx[:, 1, 1], rx[:, 1, 2], rx[:, 2, 1], rx[:, 2, 2] = (
        1.0, np.cos(roll), -np.sin(roll), np.sin(roll), np.cos(roll),
    )  # fmt: skip
    pos = np.stack([0.1 * np.sin(2 * np.pi * t), 0.05 * t, 0.4 + 0.0 * t], axis=1)
    return pos, rz @ rx


def _skeleton_error(a, b) -> float:
    """Largest difference of bone offsets and lengths between two skeletons, metres."""
    return float(
        max(
            np.abs(a.base_offsets - b.base_offsets).max(), np.abs(a.segment_lengths - b.segment_lengths).max()
        )
    )


def _reach(shape: HandShape) -> np.ndarray:
    """Wrist-to-fingertip distance of each finger at the flat pose, (5,)."""
    kp = forward_kinematics(shape.rest_skeleton(), flat_pose())
    return np.linalg.norm(kp[list(TIP_LANDMARKS)] - kp[0], axis=1)


# ----------------------------------------------------------------------------- shape


def test_mean_hand_is_182_mm_long():
    assert HandShape().rest_skeleton().hand_length == pytest.approx(0.182, abs=0.002)


def test_shape_basis_has_full_rank():
    # A null direction would make betas non-unique for one skeleton.
    singular = np.linalg.svd(SHAPE_BASIS, compute_uv=False)
    assert singular.min() > 1e-2 * singular.max()


@pytest.mark.parametrize("component", range(N_SHAPE))
@pytest.mark.parametrize("sd", [-3.0, 3.0])
def test_each_shape_component_at_3_sd_stays_plausible(component, sd):
    betas = np.zeros(N_SHAPE)
    betas[component] = sd
    shape = HandShape(betas)
    skeleton = shape.rest_skeleton()
    assert 0.140 < skeleton.hand_length < 0.240
    assert np.all(skeleton.segment_lengths > 0.008)
    reach = _reach(shape)
    fingers = reach[1:]  # index..little
    assert np.argmax(fingers) == FINGERS.index("middle") - 1
    assert np.argmin(fingers) == FINGERS.index("little") - 1
    # Knuckles stay in order across the palm (index most radial, little most ulnar).
    assert np.all(np.diff(skeleton.base_offsets[1:, 1]) < 0)


def test_shape_save_load_round_trip(tmp_path):
    shape = HandShape.random(7)
    path = tmp_path / "shape.json"
    shape.save(path)
    loaded = HandShape.load(path)
    np.testing.assert_allclose(loaded.betas, shape.betas)
    assert json.loads(path.read_text())["hand_length_m"] == pytest.approx(shape.rest_skeleton().hand_length)


@pytest.mark.parametrize(
    "content, message",
    [
        ("not json {", "not a JSON hand shape"),
        ('{"beta": [0]}', "needs a 'betas' list"),
        ('{"betas": [0, 1]}', "12 parameters"),
    ],
)
def test_shape_load_rejects_bad_files_clearly(tmp_path, content, message):
    path = tmp_path / "bad.json"
    path.write_text(content)
    with pytest.raises(ValueError, match=message):
        HandShape.load(path)


# ------------------------------------------------------------------------ kinematics


def test_forward_kinematics_keeps_batch_dimensions():
    skeleton = HandShape().rest_skeleton()
    assert forward_kinematics(skeleton, flat_pose()).shape == (21, 3)
    poses = random_pose(0, 6).reshape(2, 3, 15, 3)
    out = forward_kinematics(skeleton, poses, np.zeros((2, 3, 3)), np.broadcast_to(np.eye(3), (2, 3, 3, 3)))
    assert out.shape == (2, 3, 21, 3)
    np.testing.assert_allclose(out[1, 2], forward_kinematics(skeleton, poses[1, 2]))
    with pytest.raises(ValueError, match="15, 3"):
        forward_kinematics(skeleton, np.zeros((14, 3)))


def test_forward_kinematics_at_rest_is_the_rest_skeleton():
    skeleton = HandShape.random(3).rest_skeleton()
    kp = forward_kinematics(skeleton, flat_pose())
    np.testing.assert_allclose(kp[0], 0.0)
    for f, chain in enumerate(FINGER_LANDMARKS):
        np.testing.assert_allclose(kp[chain[0]], skeleton.base_offsets[f], atol=1e-12)
        bones = np.diff(kp[list(chain)], axis=0)
        np.testing.assert_allclose(np.linalg.norm(bones, axis=1), skeleton.segment_lengths[f], atol=1e-12)
        # A straight finger runs along its base frame's x axis.
        np.testing.assert_allclose(
            bones / skeleton.segment_lengths[f][:, None],
            np.tile(skeleton.base_rotations[f][:, 0], (3, 1)),
            atol=1e-12,
        )
    # Betas and a skeleton give the same hand.
    np.testing.assert_allclose(forward_kinematics(HandShape.random(3).betas, flat_pose()), kp)


# ---------------------------------------------------------------------------- limits


def test_joint_limits_are_anatomical():
    deg = np.degrees
    assert POSE_LOWER.shape == POSE_UPPER.shape == (15, 3)
    assert np.all(POSE_LOWER < 0.0) and np.all(POSE_UPPER > 0.0)
    for finger in ("index", "middle", "ring", "little"):
        mcp, pip, dip = (JOINT_NAMES.index(f"{finger}_{j}") for j in ("mcp", "pip", "dip"))
        assert deg(POSE_UPPER[mcp, 1]) == pytest.approx(90, abs=5) and -45 <= deg(POSE_LOWER[mcp, 1]) <= -20
        assert deg(POSE_UPPER[pip, 1]) == pytest.approx(110, abs=5) and deg(POSE_LOWER[pip, 1]) > -10
        assert deg(POSE_UPPER[dip, 1]) == pytest.approx(80, abs=5) and -20 <= deg(POSE_LOWER[dip, 1]) < 0
        assert 15 <= deg(POSE_UPPER[mcp, 0]) <= 35
        assert deg(POSE_UPPER[pip, 0]) <= 15 and deg(POSE_UPPER[dip, 0]) <= 15  # hinges
        assert np.all(deg(POSE_UPPER[[mcp, pip, dip], 2]) <= 20)  # twist is small
    cmc = JOINT_NAMES.index("thumb_cmc")
    assert POSE_UPPER[cmc, 0] >= 1.5  # opposition swings the thumb out of the palm
    assert POSE_UPPER[cmc, 2] - POSE_LOWER[cmc, 2] >= np.radians(45)  # and pronates it


def test_random_poses_stay_within_limits_and_scale_to_flat():
    poses = random_pose(1, 500)
    assert poses.shape == (500, 15, 3) and within_limits(poses).all()
    # They cover the ranges rather than hugging zero, and passive DoFs (twists,
    # hinge play) spread as PASSIVE_SIGMA says.
    assert np.all(poses.max(axis=0) > 0.7 * POSE_UPPER) and np.all(poses.min(axis=0) < 0.7 * POSE_LOWER)
    np.testing.assert_allclose(poses.std(axis=0)[PASSIVE_DOF], PASSIVE_SIGMA[PASSIVE_DOF], rtol=0.2)
    np.testing.assert_allclose(random_pose(1, 3, scale=0.0), 0.0)
    assert random_pose(2).shape == (15, 3)
    with pytest.raises(ValueError):
        random_pose(0, 2, scale=1.5)
    outside = np.full((15, 3), 5.0)
    np.testing.assert_allclose(clip_pose(outside), POSE_UPPER)
    assert not within_limits(outside)


def test_random_pose_sequence_is_smooth_and_within_limits():
    seq = random_pose_sequence(4, 300, n_keys=4)
    assert seq.shape == (300, 15, 3) and within_limits(seq).all()
    assert np.abs(np.diff(seq, axis=0)).max() < 0.05


# --------------------------------------------------------------------------- fitting


@pytest.fixture(scope="module")
def random_hands():
    """A random shape seen in 300 random poses under random wrist poses (noise-free)."""
    rng = np.random.default_rng(11)
    shape = HandShape.random(rng)
    pose = random_pose(rng, 300)
    wrist_rot = _random_rotations(rng, 300)
    wrist_pos = rng.normal(0.0, 0.3, (300, 3))
    keypoints = forward_kinematics(shape.rest_skeleton(), pose, wrist_pos, wrist_rot)
    return shape, pose, wrist_pos, wrist_rot, keypoints


def test_round_trip_noise_free_is_sub_millimetre(random_hands):
    shape, pose, wrist_pos, wrist_rot, keypoints = random_hands
    shape_fit = fit_shape(keypoints)
    assert shape_fit.frames_used == len(keypoints) and shape_fit.inliers.all()
    assert _skeleton_error(shape_fit.shape.rest_skeleton(), shape.rest_skeleton()) < 1e-4
    np.testing.assert_allclose(shape_fit.shape.betas, shape.betas, atol=0.1)
    assert shape_fit.bone_residuals.shape == (len(BONE_NAMES),) and shape_fit.max_bone_residual < 1e-4

    # Clean data: tell the fit its landmarks are good to a millimetre.
    fit = fit_pose(keypoints, shape_fit.shape, keypoint_sigma=0.001)
    assert fit.valid.all()
    error = np.linalg.norm(fit.keypoints - keypoints, axis=-1)
    assert error.max() < 0.001
    np.testing.assert_allclose(fit.residual_max, error.max(axis=1))
    # The reported keypoints are the forward kinematics of the reported pose.
    again = forward_kinematics(shape_fit.shape.rest_skeleton(), fit.pose, fit.wrist_pos, fit.wrist_rot)
    np.testing.assert_allclose(again, fit.keypoints, atol=1e-9)
    np.testing.assert_allclose(fit.wrist_pos, wrist_pos, atol=1e-4)
    np.testing.assert_allclose(fit.wrist_rot, wrist_rot, atol=1e-3)
    assert within_limits(fit.pose).all()
    # Flexion is what the landmarks pin down best: it comes back close to the truth.
    assert np.median(np.abs(fit.pose[..., 1] - pose[..., 1])) < 0.01


def test_default_priors_cost_little_on_clean_data(random_hands):
    shape, _, _, _, keypoints = random_hands
    fit = fit_pose(keypoints, shape)
    assert np.median(fit.residual_max) < 0.002 and fit.residual_max.max() < 0.005


def test_noisy_smooth_motion_is_tracked_without_flips():
    rng = np.random.default_rng(5)
    shape = HandShape.random(rng)
    n = 150
    pose = random_pose_sequence(rng, n, n_keys=3, scale=0.8)
    wrist_pos, wrist_rot = _turning_wrist(n)
    truth = forward_kinematics(shape.rest_skeleton(), pose, wrist_pos, wrist_rot)
    noisy = truth + rng.normal(0.0, 0.005, truth.shape)
    fitted_shape = fit_shape(noisy, noise_std=0.005).shape
    assert _skeleton_error(fitted_shape.rest_skeleton(), shape.rest_skeleton()) < 0.002

    # Frame by frame, independently: near the noise level. 5 mm of noise on a 20 mm
    # distal phalanx moves its angle by ~0.35 rad, so judge the long bones' flexion
    # and the finger twists, which a flip would send to the far side of their range.
    # (A nearly straight thumb's CMC twist is not determined by such landmarks
    # frame by frame; the motion prior below holds it.)
    cold = fit_pose(noisy, fitted_shape)
    assert np.linalg.norm(cold.keypoints - truth, axis=-1).mean() < 0.006
    error = np.abs(cold.pose - pose).reshape(n, 5, 3, 3)
    assert np.median(error) < 0.1
    assert np.percentile(error[:, :, 0, 1], 99) < 0.55  # MCP / CMC flexion
    assert error[:, 1:, :, 2].max() < 0.5  # finger twists
    # Streaming with a warm start and the motion prior: smooth as well.
    previous, poses, keypoints = None, [], []
    for frame in noisy:
        result = fit_pose(frame, fitted_shape, init=previous, init_sigma=0.1)
        previous = result.pose
        poses.append(result.pose)
        keypoints.append(result.keypoints)
    poses = np.array(poses)
    assert np.linalg.norm(np.array(keypoints) - truth, axis=-1).mean() < 0.006
    steps = np.abs(np.diff(poses, axis=0))
    assert steps.max() < 0.7 and np.percentile(steps, 99) < 0.3
    assert np.abs(poses[..., 2] - pose[..., 2]).max() < 0.55  # every twist, the thumb's too


def test_clean_motion_fits_smoothly_frame_by_frame():
    # Each frame starts afresh, yet a clean motion gives a motion: no hopping
    # between equally good solutions (e.g. the thumb's twist starts).
    rng = np.random.default_rng(8)
    shape = HandShape.random(rng)
    pose = random_pose_sequence(rng, 120, n_keys=3)
    wrist_pos, wrist_rot = _turning_wrist(120)
    keypoints = forward_kinematics(shape.rest_skeleton(), pose, wrist_pos, wrist_rot)
    fit = fit_pose(keypoints, shape, keypoint_sigma=0.001)
    assert fit.residual_max.max() < 0.001
    assert np.abs(np.diff(fit.pose, axis=0)).max() < 3 * np.abs(np.diff(pose, axis=0)).max()


def test_fit_shape_survives_outlier_frames():
    rng = np.random.default_rng(2)
    shape = HandShape.random(rng)
    n = 100
    keypoints = forward_kinematics(shape.rest_skeleton(), random_pose(rng, n, 0.6))
    keypoints += rng.normal(0.0, 0.002, keypoints.shape)
    bad = rng.choice(n, 20, replace=False)
    corrupted = keypoints.copy()
    corrupted[bad[:10]] *= 1.3  # a depth error scales the whole hand
    for i in bad[10:]:  # a few landmarks land on the wrong finger
        corrupted[i, rng.choice(21, 3, replace=False)] += rng.normal(0.0, 0.03, (3, 3))

    robust = fit_shape(corrupted, noise_std=0.002)
    naive = fit_shape(corrupted, noise_std=0.002, outlier_z=np.inf, huber_z=np.inf)
    truth = shape.rest_skeleton()
    assert _skeleton_error(robust.shape.rest_skeleton(), truth) < 0.0015
    assert _skeleton_error(naive.shape.rest_skeleton(), truth) > 0.002  # the test has teeth
    assert np.sum(~robust.inliers[bad]) >= 17 and robust.inliers[np.setdiff1d(np.arange(n), bad)].all()


def test_fit_shape_weights_select_frames():
    rng = np.random.default_rng(4)
    shape = HandShape.random(rng)
    keypoints = forward_kinematics(shape.rest_skeleton(), random_pose(rng, 40, 0.5))
    keypoints[:15] *= 1.2
    weights = np.r_[np.zeros(15), np.ones(25)]
    fit = fit_shape(keypoints, weights)
    assert _skeleton_error(fit.shape.rest_skeleton(), shape.rest_skeleton()) < 1e-4
    assert fit.frames_used == 25 and not fit.inliers[:15].any()
    with pytest.raises(ValueError, match="weights"):
        fit_shape(keypoints, np.ones(3))


def test_nan_frames_come_back_invalid_without_raising(random_hands):
    shape, _, _, _, keypoints = random_hands
    kp = keypoints[:6].copy()
    kp[1, 5] = np.nan
    kp[4] = np.nan
    fit = fit_pose(kp, shape)
    np.testing.assert_array_equal(fit.valid, [True, False, True, True, False, True])
    for field in (fit.pose, fit.wrist_pos, fit.wrist_rot, fit.keypoints, fit.residual_mean):
        assert np.isnan(field[[1, 4]]).all() and np.isfinite(field[[0, 2, 3, 5]]).all()
    # A NaN warm start falls back to the direct guess.
    init = np.where(np.arange(6)[:, None, None] == 0, np.nan, fit_pose(keypoints[:6], shape).pose)
    assert fit_pose(keypoints[:6], shape, init=init).valid.all()
    single = fit_pose(kp[4], shape)
    assert not single.valid and np.isnan(single.pose).all() and single.pose.shape == (15, 3)
    assert fit_pose(np.full((0, 21, 3), 1.0), shape).pose.shape == (0, 15, 3)
    # fit_shape ignores NaN frames, and says so when none is left.
    assert fit_shape(kp).frames_used == 4
    with pytest.raises(ValueError, match="finite"):
        fit_shape(np.full((3, 21, 3), np.nan))


def test_fit_respects_joint_limits():
    rng = np.random.default_rng(9)
    skeleton = HandShape().rest_skeleton()
    beyond = 1.6 * random_pose(rng, 100)  # well outside the limits
    fit = fit_pose(forward_kinematics(skeleton, beyond), skeleton)
    assert within_limits(fit.pose).all()
    assert fit.residual_max.max() > 0.005  # it could not follow, and says so


def test_single_frame_and_warm_start():
    rng = np.random.default_rng(12)
    skeleton = HandShape.random(rng).rest_skeleton()
    pose = random_pose(rng, scale=0.8)
    kp = forward_kinematics(skeleton, pose, np.array([0.1, 0.2, 0.3]), _random_rotations(rng, 1)[0])
    cold = fit_pose(kp, skeleton, keypoint_sigma=0.001)
    assert cold.pose.shape == (15, 3) and cold.wrist_rot.shape == (3, 3) and bool(cold.valid)
    warm = fit_pose(kp, skeleton, init=cold.pose, keypoint_sigma=0.001)
    assert warm.residual_max <= cold.residual_max + 1e-6 and warm.residual_max < 0.001
    # A warm start from far away is no worse than none.
    far = fit_pose(kp, skeleton, init=POSE_UPPER, keypoint_sigma=0.001)
    assert far.residual_max < 0.001
    with pytest.raises(ValueError, match="init"):
        fit_pose(kp, skeleton, init=np.zeros((2, 15, 3)))
    with pytest.raises(ValueError, match="keypoints"):
        fit_pose(np.zeros((20, 3)), skeleton)


def test_left_hand_fits_after_mirroring():
    rng = np.random.default_rng(13)
    skeleton = HandShape.random(rng).rest_skeleton()
    pose = random_pose(rng, 20, 0.7)
    right = forward_kinematics(skeleton, pose, rng.normal(0, 0.2, (20, 3)), _random_rotations(rng, 20))
    left = mirror_left(right)  # what a camera sees of the operator's left hand
    np.testing.assert_allclose(mirror_left(left), right)
    assert fit_pose(left, skeleton).residual_max.min() > 0.005  # a left hand is no right hand
    fit = fit_pose(mirror_left(left), skeleton, keypoint_sigma=0.001)
    assert fit.residual_max.max() < 0.001
    # The shape fit aligns palms with proper rotations, so it too needs the mirror.
    np.testing.assert_allclose(
        fit_shape(mirror_left(left)).shape.betas, fit_shape(right).shape.betas, atol=1e-6
    )


def test_shape_from_betas_and_skeleton_agree():
    betas = HandShape.random(14).betas
    skeleton = rest_skeleton(betas)
    kp = forward_kinematics(skeleton, random_pose(15, 5, 0.5))
    a = fit_pose(kp, betas)
    b = fit_pose(kp, skeleton)
    np.testing.assert_allclose(a.pose, b.pose)


# ---------------------------------------------------------------- the compiled chain solver


def _chain_inputs(rng: np.random.Generator, n: int):
    """Chains of the mean hand's five fingers, and in-limit angles (n, 5, 9) for them."""
    skeleton = rest_skeleton(np.zeros(N_SHAPE))
    lower, upper = POSE_LOWER.reshape(5, 9), POSE_UPPER.reshape(5, 9)
    # Writable C-ordered float64, as fit_pose passes them (one compiled signature).
    geometry = tuple(np.require(a, float, ("C", "W")) for a in (
        skeleton.base_offsets, skeleton.base_rotations, skeleton.segment_lengths, lower, upper))
    angles = lower + rng.uniform(0.1, 0.9, (n, 5, 9)) * (upper - lower)
    return skeleton, geometry, angles


def test_chain_landmarks_match_forward_kinematics():
    from manyhands.hand.chain_solver import chain_landmarks

    skeleton, (offsets, rotations, lengths, _, _), angles = _chain_inputs(np.random.default_rng(0), 4)
    positions = chain_landmarks(angles, offsets, rotations, lengths)
    keypoints = forward_kinematics(skeleton, angles.reshape(4, 15, 3))
    np.testing.assert_allclose(positions, keypoints[:, np.array(FINGER_LANDMARKS)], atol=1e-12)


def test_chain_jacobian_matches_finite_differences():
    from manyhands.hand.chain_solver import _chain_forward, _chain_jacobian

    _, (offsets, rotations, lengths, _, _), angles = _chain_inputs(np.random.default_rng(1), 1)

    def landmarks(x, finger):
        positions, frames = np.empty((4, 3)), np.empty((4, 3, 3))
        _chain_forward(x, offsets[finger], rotations[finger], lengths[finger], positions, frames)
        return positions, frames

    for finger in range(5):
        x = angles[0, finger]
        positions, frames = landmarks(x, finger)
        jac = np.empty((9, 9))
        _chain_jacobian(x, positions, frames, jac)
        numeric = np.empty((9, 9))
        for j in range(9):
            dx = np.zeros(9)
            dx[j] = 1e-6
            numeric[:, j] = (landmarks(x + dx, finger)[0][1:] - landmarks(x - dx, finger)[0][1:]).ravel() / 2e-6
        np.testing.assert_allclose(jac, numeric, atol=1e-8)


def test_chain_solver_recovers_reachable_targets_and_keeps_limits():
    from manyhands.hand.chain_solver import chain_landmarks, solve_chains

    rng = np.random.default_rng(2)
    _, (offsets, rotations, lengths, lower, upper), truth = _chain_inputs(rng, 6)
    targets = np.ascontiguousarray(chain_landmarks(truth, offsets, rotations, lengths)[:, :, 1:])
    start = np.clip(truth + rng.normal(0.0, 0.15, truth.shape), lower, upper)
    prior = np.full(truth.shape, 1e-12)
    x, positions, cost = solve_chains(start, targets, offsets, rotations, lengths, lower, upper, prior,
                                      np.zeros_like(truth), 50, 1e-6)
    assert np.abs(positions[:, :, 1:] - targets).max() < 1e-4  # metres
    assert cost.max() < 1e-8
    # Targets pulled far past the fingertips: every angle stays inside its box.
    far = targets * 3.0
    x, _, _ = solve_chains(start, far, offsets, rotations, lengths, lower, upper, prior, np.zeros_like(truth),
                           20, 1e-6)
    assert np.all(x >= lower - 1e-12) and np.all(x <= upper + 1e-12)
    assert np.any(np.isclose(x, lower) | np.isclose(x, upper))  # some limit is active

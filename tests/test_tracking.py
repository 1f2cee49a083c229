"""Perception after detection: confidence, wrist pose, calibration, tracker (the filters: test_filters.py)."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from manyhands.hand.kinematics import forward_kinematics
from manyhands.hand.limits import random_pose
from manyhands.hand.shape import HandShape
from manyhands.perception.calibration import Calibration, Calibrator, mean_bend
from manyhands.perception.confidence import ShapeConsistency, calibrate_sigma
from manyhands.perception.synthetic import DetectorNoise, VirtualCamera, synthesize_frame
from manyhands.perception.tracker import HandTracker
from manyhands.perception.types import LandmarkFrame
from manyhands.perception.wrist_pose import wrist_from_depth, wrist_from_pnp

SHAPE = HandShape.random(11)
SKELETON = SHAPE.rest_skeleton()
FLAT_WRIST = np.array([-0.08, 0.0, 0.0])


def _flat_frames(camera, rng, n, noise=None, start=0.0):
    keypoints = forward_kinematics(SKELETON, np.zeros((15, 3)), FLAT_WRIST)
    return [synthesize_frame(keypoints, camera, start + 0.04 * i, rng, noise, i) for i in range(n)]


@pytest.fixture(scope="module")
def calibration() -> Calibration:
    rng = np.random.default_rng(0)
    camera = VirtualCamera.looking_down_at(np.zeros(3))
    calibrator = Calibrator()
    for frame in _flat_frames(camera, rng, 80):
        if calibrator.update(frame):
            break
    assert calibrator.done
    return calibrator.result


def test_confidence_high_on_good_frames_low_on_bad():
    rng = np.random.default_rng(1)
    pose = random_pose(rng, 100, 0.8)
    kp = forward_kinematics(SKELETON, pose)
    flat = forward_kinematics(SKELETON, np.zeros((50, 15, 3))) + rng.normal(0, 0.004, (50, 21, 3))
    sigma = calibrate_sigma(ShapeConsistency(SHAPE.betas).frame_betas(flat), SHAPE.betas)
    score = ShapeConsistency(SHAPE.betas, sigma)
    good, _ = score(kp + rng.normal(0, 0.004, kp.shape))
    assert np.median(good) > 0.9
    broken = kp.copy()
    broken[:, 5:9] += 0.03  # the index finger detected 3 cm off
    bad, _ = score(broken)
    assert np.median(bad) < 0.2
    nan, _ = score(np.full((21, 3), np.nan))
    assert nan == 0.0


def test_wrist_from_depth_rejects_outliers():
    rng = np.random.default_rng(2)
    camera = VirtualCamera.looking_down_at(np.zeros(3))
    kp = forward_kinematics(SKELETON, random_pose(rng, None, 0.5), np.array([0.03, -0.02, 0.05]))
    frame = synthesize_frame(kp, camera, 0.0, rng, DetectorNoise.none())
    depth = frame.depth.copy()
    depth[:6] += rng.uniform(0.1, 0.3, 6)  # edge pixels read the table behind the hand
    cam = camera.to_camera(kp)
    pos = wrist_from_depth(frame.image[:, :2], depth, frame.intrinsics, cam - cam[0])
    assert np.linalg.norm(pos - cam[0]) < 0.003
    assert wrist_from_depth(frame.image[:, :2], np.zeros(21), frame.intrinsics, cam - cam[0]) is None


def test_pnp_recovers_wrist_without_depth():
    rng = np.random.default_rng(3)
    camera = VirtualCamera.looking_down_at(np.zeros(3), has_depth=False)
    pose = random_pose(rng, None, 0.5)
    kp = forward_kinematics(SKELETON, pose, np.array([0.02, 0.04, 0.1]))
    cam = camera.to_camera(kp)
    frame = synthesize_frame(kp, camera, 0.0, rng, DetectorNoise.none())
    wrist_frame = forward_kinematics(SKELETON, pose)
    rot_true = camera.rotation.T  # the wrist frame is the world's
    pos, _, rms = wrist_from_pnp(frame.image[:, :2], frame.intrinsics, wrist_frame, rot_true @ _tilt(0.2))
    assert np.linalg.norm(pos - cam[0]) < 0.005
    assert rms < 1.0
    # A guess that puts the hand behind the camera has no reprojection to refine: it comes back as given.
    behind = np.array([0.0, 0.0, -0.5])
    pos, rot, rms = wrist_from_pnp(frame.image[:, :2], frame.intrinsics, wrist_frame, rot_true, behind)
    np.testing.assert_array_equal(pos, behind)
    np.testing.assert_array_equal(rot, rot_true)
    assert rms == np.inf


def test_pnp_fits_noisy_pixels_as_well_as_opencv():
    import cv2

    from manyhands.perception.wrist_pose import project

    rng = np.random.default_rng(5)
    camera = VirtualCamera.looking_down_at(np.zeros(3), has_depth=False)
    for trial in range(5):
        pose = random_pose(rng, None, 0.5)
        kp = forward_kinematics(SKELETON, pose, rng.uniform(-0.05, 0.05, 3))
        frame = synthesize_frame(kp, camera, 0.0, rng, DetectorNoise.none())
        uv = frame.image[:, :2] + rng.normal(0.0, 2.0, (21, 2))  # pixels
        wrist_frame = forward_kinematics(SKELETON, pose)
        guess = camera.rotation.T @ _tilt(0.1)
        pos, rot, rms = wrist_from_pnp(uv, frame.intrinsics, wrist_frame, guess)
        np.testing.assert_allclose(rot @ rot.T, np.eye(3), atol=1e-9)
        rvec, _ = cv2.Rodrigues(guess)
        _, rvec, tvec = cv2.solvePnP(wrist_frame, uv, frame.intrinsics, None, rvec,
                                     np.asarray(pos, dtype=float).reshape(3, 1), useExtrinsicGuess=True)
        theirs = project(wrist_frame @ cv2.Rodrigues(rvec)[0].T + tvec.ravel(), frame.intrinsics)
        rms_cv = float(np.sqrt(np.mean(np.sum((theirs - uv) ** 2, axis=1))))
        assert 0.5 < rms <= rms_cv + 1e-6, trial


def _tilt(angle):
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def test_calibration_needs_flat_and_still(calibration):
    assert calibration.frames == 50
    assert np.linalg.norm(calibration.wrist_pos - np.array([-0.08, 0.0, 0.5])) < 0.01
    assert calibration.shape.rest_skeleton().hand_length == pytest.approx(SKELETON.hand_length, abs=0.006)
    rng = np.random.default_rng(4)
    camera = VirtualCamera.looking_down_at(np.zeros(3))
    calibrator = Calibrator()
    fist = forward_kinematics(SKELETON, np.tile([0.0, 1.2, 0.0], (15, 1)), FLAT_WRIST)
    assert mean_bend(camera.to_camera(fist)) > 0.5
    for i in range(60):
        calibrator.update(synthesize_frame(fist, camera, 0.04 * i, rng, DetectorNoise.none()))
    assert not calibrator.done and calibrator.progress == 0.0
    # A hand that drifts 2 mm a frame leaves the 5 cm window and restarts the count.
    for i in range(60):
        kp = forward_kinematics(SKELETON, np.zeros((15, 3)), FLAT_WRIST + [0.002 * i, 0, 0])
        calibrator.update(synthesize_frame(kp, camera, 0.04 * i, rng, DetectorNoise.none()))
    assert not calibrator.done and 0 < calibrator.progress < 1


def test_calibration_round_trips_json(tmp_path, calibration):
    calibration.save(tmp_path / "calibration.json")
    again = Calibration.load(tmp_path / "calibration.json")
    assert np.allclose(again.shape.betas, calibration.shape.betas)
    assert np.allclose(again.wrist_rot, calibration.wrist_rot)


def test_tracker_follows_the_hand_and_holds_on_bad_frames(calibration):
    rng = np.random.default_rng(5)
    camera = VirtualCamera.looking_down_at(np.zeros(3))
    tracker = HandTracker(calibration)
    errors = []
    pose = random_pose(rng, None, 0.5)
    for i in range(40):
        wrist = np.array([0.05 * np.sin(i / 10), 0.0, 0.1])
        kp = forward_kinematics(SKELETON, pose, wrist)
        state = tracker.update(synthesize_frame(kp, camera, 0.04 * i, rng, DetectorNoise(dropout=0, gross_error=0)))
        assert state.tracking
        errors.append(np.linalg.norm(state.wrist_pos - camera.to_camera(wrist)))
    assert np.median(errors) < 0.008
    assert state.confidence > 0.5
    last = state
    # A lost hand holds still; its confidence holds for a couple of frames, then falls to 0.
    confidences = []
    for k in range(8):
        lost = tracker.update(LandmarkFrame.missing(2.0 + 0.04 * k))
        assert not lost.tracking
        assert np.allclose(lost.pose, last.pose) and np.allclose(lost.wrist_pos, last.wrist_pos)
        confidences.append(lost.confidence)
    assert confidences[0] == pytest.approx(last.confidence)
    assert all(b <= a for a, b in itertools.pairwise(confidences)) and confidences[-1] < 0.05 * last.confidence
    nan = synthesize_frame(kp, camera, 2.4, rng, DetectorNoise.none())
    nan.world[3] = np.nan
    held = tracker.update(nan)
    assert not held.tracking and held.confidence < 0.05 * last.confidence
    jumped = forward_kinematics(SKELETON, pose, wrist + [0.3, 0, 0])
    assert not tracker.update(synthesize_frame(jumped, camera, 2.44, rng, DetectorNoise.none())).tracking


def test_tracker_mirrors_a_left_hand(calibration):
    rng = np.random.default_rng(6)
    camera = VirtualCamera.looking_down_at(np.zeros(3))
    kp = forward_kinematics(SKELETON, random_pose(rng, None, 0.4), np.array([0.0, 0.0, 0.1]))
    right = synthesize_frame(kp, camera, 0.0, rng, DetectorNoise.none())
    left = LandmarkFrame(0.0, right.world * [-1, 1, 1], right.image.copy(), True, "Left", 1.0, right.depth,
                         right.intrinsics, right.image_size)
    left.image[:, 0] = right.image_size[0] - left.image[:, 0]
    a = HandTracker(calibration).update(right)
    b = HandTracker(calibration).update(left)
    assert b.tracking and np.allclose(a.pose, b.pose, atol=1e-3)

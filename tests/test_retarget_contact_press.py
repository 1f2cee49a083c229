"""The contact term's goal: the touched point moved by the operator's press (finger PD targets past the touch)."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest
from conftest import customized_source as _customized_source

from manyhands.errors import UserError
from manyhands.retarget import HandKinematics, RetargetConfig, retarget_trajectory
from manyhands.retarget.clearance import ObjectTrack, ObstacleGeom
from manyhands.robots.registry import build_hand

BALL = ObstacleGeom(body=0, type=int(mujoco.mjtGeom.mjGEOM_SPHERE), size=(0.012, 0.0, 0.0), pos=(0.0, 0.0, 0.0),
                    quat=(1.0, 0.0, 0.0, 0.0))


def _track(n: int, points: np.ndarray, press: np.ndarray | None = None) -> ObjectTrack:
    """A ball at the origin for ``n`` frames, touched by the index tip at ``points`` (n, 3; NaN: no touch)."""
    both = np.full((n, 2, 3), np.nan)
    both[:, 1] = points
    pressed = None
    if press is not None:
        pressed = np.zeros((n, 2, 3))
        pressed[:, 1] = press
    return ObjectTrack(("ball",), (BALL,), np.zeros((n, 1, 3)), np.tile(np.eye(3), (n, 1, 1, 1)), np.full(n, -0.001),
                       ("thumb_tip", "index_tip"), both, None, pressed)


def test_contact_goals_add_the_press_and_turn_with_the_track() -> None:
    points = np.array([[0.01, 0.0, 0.0], [np.nan] * 3])
    plain = _track(2, points)
    assert np.array_equal(plain.contact_press, np.zeros((2, 2, 3)))  # not measured: no press
    track = _track(2, points, np.array([[0.0, 0.0, -0.004]] * 2))
    goals = track.contact_goals()
    np.testing.assert_allclose(goals[0, 1], [0.01, 0.0, -0.004])
    assert np.isnan(goals[1]).all() and np.isnan(goals[:, 0]).all()  # no touch, no goal
    turn = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    moved = track.moved(turn, np.array([1.0, 2.0, 3.0]))
    np.testing.assert_allclose(moved.contact_press[0, 1], [0.0, 0.0, -0.004])  # a vector: turned, not shifted
    np.testing.assert_allclose(moved.contact_goals()[0, 1], turn @ goals[0, 1] + [1.0, 2.0, 3.0])


def test_contact_press_must_be_finite_and_shaped_like_the_points() -> None:
    track = _track(2, np.zeros((2, 3)))
    args = (track.bodies, track.geoms, track.body_pos, track.body_rot, track.hand_distance, track.contact_landmarks,
            track.contact_points, None)
    with pytest.raises(UserError, match="contact_press"):
        ObjectTrack(*args, np.zeros((3, 2, 3)))
    with pytest.raises(UserError, match="contact_press"):
        ObjectTrack(*args, np.full((2, 2, 3), np.nan))


def test_contact_term_sends_the_fingertip_past_the_touch_by_the_press() -> None:
    source = _customized_source()
    hand = build_hand("allegro")
    kin = HandKinematics(hand, ("ff_tip",), include_root=True)
    free = retarget_trajectory(source, hand)
    tips = np.stack([kin.positions(kin.free(row))[0].copy() for row in free.q])
    n = source.n_frames
    on = np.arange(n) >= n // 2
    touched = np.where(on[:, None], tips + [0.0, 0.0, -0.01], np.nan)  # 1 cm below the keypoints' index tip
    press = np.where(on[:, None], [0.0, 0.0, -0.01], 0.0)  # and the operator's target 1 cm further down
    config = RetargetConfig(hand="allegro", clearance=0.0, contact_weight=20.0)
    reached = {}
    for label, track in (("touch", _track(n, touched)), ("press", _track(n, touched, press))):
        q = retarget_trajectory(source, hand, config, objects=track).q
        reached[label] = np.stack([kin.positions(kin.free(row))[0].copy() for row in q])[on]
    goal = touched[on] + press[on]
    # With the press the tip goes deeper, towards the pressed goal; without it, it stops at the touch.
    assert np.all(reached["press"][:, 2] < reached["touch"][:, 2] - 0.002)
    assert np.mean(np.linalg.norm(reached["press"] - goal, axis=1)) < np.mean(
        np.linalg.norm(reached["touch"] - goal, axis=1))

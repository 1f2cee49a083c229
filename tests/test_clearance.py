"""Retargeting beside an object: hand-object distances, the clearance term, root slack, per-operator scale."""

from __future__ import annotations

import functools

import mujoco
import numpy as np
import pytest
from conftest import customized_source as _customized_source

from manyhands.hand import HandShape
from manyhands.retarget import HandKinematics, RetargetConfig, retarget_trajectory
from manyhands.retarget.clearance import ObjectTrack, ObstacleGeom, hand_object_distance
from manyhands.robots.registry import build_hand

SPHERE = int(mujoco.mjtGeom.mjGEOM_SPHERE)
BALL_RADIUS = 0.012


def _ball_track(center: np.ndarray, n_frames: int, hand_distance: float) -> ObjectTrack:
    """A ball fixed at ``center`` (world) for ``n_frames``, the operator's hand ``hand_distance`` from it."""
    ball = ObstacleGeom(body=0, type=SPHERE, size=(BALL_RADIUS, 0.0, 0.0), pos=(0.0, 0.0, 0.0), quat=(1.0, 0.0, 0.0, 0.0))
    return ObjectTrack(
        ("ball",), (ball,), np.tile(center, (n_frames, 1, 1)), np.tile(np.eye(3), (n_frames, 1, 1, 1)),
        np.full(n_frames, hand_distance),
    )


@functools.cache
def _hand(name: str):
    return build_hand(name)


def _world_sites(name: str, q: np.ndarray, sites: tuple[str, ...]) -> np.ndarray:
    """Site positions (T, K, 3) of a root-included joint trajectory."""
    kin = HandKinematics(_hand(name), sites, include_root=True)
    return np.stack([kin.positions(kin.free(row)).copy() for row in q])


def test_hand_object_distance_of_two_balls() -> None:
    spec = mujoco.MjSpec()
    a = spec.worldbody.add_body(name="a")
    a.add_geom(type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[0.01, 0, 0])
    b = spec.worldbody.add_body(name="b")
    b.add_freejoint()  # MuJoCo never collides two bodies welded to the world
    b.add_geom(type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[0.01, 0, 0])
    model = spec.compile()
    data = mujoco.MjData(model)
    data.qpos[0] = 0.03
    mujoco.mj_kinematics(model, data)
    margins = model.geom_margin.copy()
    assert hand_object_distance(model, data, np.array([0]), np.array([1])) == pytest.approx(0.01, abs=1e-6)
    assert hand_object_distance(model, data, np.array([0]), np.array([1]), cap=0.005) == 0.005  # beyond the cap
    assert np.array_equal(model.geom_margin, margins)  # the margins are put back
    data.qpos[0] = 0.015
    mujoco.mj_kinematics(model, data)
    assert hand_object_distance(model, data, np.array([0]), np.array([1])) == pytest.approx(-0.005, abs=1e-6)


def test_object_track_required_clearance_and_validation() -> None:
    track = _ball_track(np.zeros(3), 4, 0.0)
    track.hand_distance[:] = [0.03, 0.004, 0.0, -0.002]
    required = track.required(0.01)
    assert required[:2].tolist() == [0.01, 0.004] and np.isnan(required[2:]).all()  # no term while touching
    with pytest.raises(ValueError, match="body poses"):
        ObjectTrack(track.bodies, track.geoms, track.body_pos[:2], track.body_rot, track.hand_distance)


def test_obstacle_distance_gradient_matches_finite_differences() -> None:
    hand = _hand("allegro")
    ball = ObstacleGeom(body=0, type=SPHERE, size=(BALL_RADIUS, 0.0, 0.0), pos=(0.0, 0.0, 0.0), quat=(1.0, 0.0, 0.0, 0.0))
    kin = HandKinematics(hand, ("ff_tip",), obstacles=(1, (ball,), 0.05))
    x = kin.default_free()
    tip = kin.positions(x)[0].copy()
    kin.set_obstacle_poses(np.array([tip + [0.0, 0.0, -0.03]]), np.eye(3)[None])  # below the fingertip pad
    kin.positions(x)
    dist, jac = kin.obstacle_distances(0.05, jacobian=True)
    assert len(dist) >= 1
    closest = int(np.argmin(dist))
    eps = 1e-6
    fd = []
    for e in np.eye(kin.n_free):
        kin.positions(x + eps * e)
        up = kin.obstacle_distances(0.05)[0].min()
        kin.positions(x - eps * e)
        down = kin.obstacle_distances(0.05)[0].min()
        fd.append((up - down) / (2 * eps))
    np.testing.assert_allclose(jac[closest], fd, atol=2e-3)
    assert np.abs(jac[closest]).max() > 0.01  # the index finger's joints do move the pad


@pytest.mark.parametrize("name", ["allegro", "svh"])
def test_clearance_keeps_the_robot_out_of_an_object_the_operator_passed_by(name: str) -> None:
    source = _customized_source()
    free = retarget_trajectory(source, _hand(name))
    tip_site = "ff_tip"
    tips = _world_sites(name, free.q, (tip_site,))[:, 0]
    t_mid = source.n_frames // 2
    center = tips[t_mid]  # a ball right where the free solution's index tip goes
    clearance = 0.01
    config = RetargetConfig(hand=name, clearance=clearance)
    kept = retarget_trajectory(source, _hand(name), config, objects=_ball_track(center, source.n_frames, 0.05))
    assert kept.info["clearance_frames"] == source.n_frames
    gap = np.linalg.norm(_world_sites(name, kept.q, (tip_site,))[:, 0] - center, axis=1) - BALL_RADIUS
    free_gap = np.linalg.norm(tips - center, axis=1) - BALL_RADIUS
    assert free_gap[t_mid] < 0  # without the term the fingertip goes into the ball...
    assert gap[t_mid] > 0.5 * clearance  # ... with it the fingertip pad stays (nearly) clear
    # Where the operator's hand touches the object there is no term: the free solution again.
    touching = retarget_trajectory(source, _hand(name), config, objects=_ball_track(center, source.n_frames, -0.001))
    assert touching.info["clearance_frames"] == 0
    np.testing.assert_allclose(touching.q, free.q, atol=1e-9)


def test_object_track_needs_the_wrist_and_matching_frames() -> None:
    source = _customized_source()
    with pytest.raises(ValueError, match="frames"):
        retarget_trajectory(source, _hand("allegro"), objects=_ball_track(np.zeros(3), 3, 0.05))
    landmarks = {name: track for name, track in source.positions.items()}  # the tracks without the wrist pose
    with pytest.raises(ValueError, match="wrist"):
        retarget_trajectory(landmarks, _hand("allegro"), objects=_ball_track(np.zeros(3), source.n_frames, 0.05))


def test_root_slack_shifts_the_palm_within_its_bound() -> None:
    source = _customized_source()
    # Scaled up, the source's fingertips lie beyond the SVH's reach: only the palm can close the gap.
    pinned = retarget_trajectory(source, _hand("svh"), RetargetConfig(hand="svh", scale=1.4))
    slack = 0.02
    loose = retarget_trajectory(source, _hand("svh"), RetargetConfig(hand="svh", scale=1.4, root_slack=slack))
    assert "max_root_shift_mm" not in pinned.info
    assert 1.0 < loose.info["max_root_shift_mm"] <= 1000 * slack + 1e-6
    assert loose.keypoint_error.mean() < pinned.keypoint_error.mean()
    assert loose.joint_names == pinned.joint_names
    # The root moved by at most the slack per root-frame axis (sqrt(3) x slack in all).
    shift = np.linalg.norm(loose.q[:, :3] - pinned.q[:, :3], axis=1)
    assert shift.max() <= np.sqrt(3) * slack + 1e-6 and shift.max() > 0.001
    with pytest.raises(ValueError, match="flying root"):
        retarget_trajectory(source, _hand("xarm6_allegro"), RetargetConfig(hand="xarm6_allegro", root_slack=slack))


def test_scale_follows_the_operator() -> None:
    shapes = [HandShape.random(seed) for seed in range(8)]
    scales = [RetargetConfig.for_hand(_hand("allegro"), shape).scale for shape in shapes]
    biggest = max(range(8), key=lambda k: np.linalg.norm(_middle_tip(shapes[k])))
    smallest = min(range(8), key=lambda k: np.linalg.norm(_middle_tip(shapes[k])))
    assert scales[biggest] < scales[smallest]  # a bigger operator is shrunk more onto the robot
    assert RetargetConfig.for_hand(_hand("allegro")).scale == RetargetConfig.for_hand(_hand("allegro"), HandShape()).scale


def _middle_tip(shape: HandShape) -> np.ndarray:
    from manyhands.retarget.defaults import human_flat_keypoints

    keypoints = human_flat_keypoints(shape)
    return keypoints["middle_tip"] - keypoints["palm"]


# ------------------------------------------------------------------ contact preservation


def test_fingertip_contacts_give_the_touched_surface_point() -> None:
    from manyhands.retarget.contacts import fingertip_contacts

    spec = mujoco.MjSpec()
    tip = spec.worldbody.add_body(name="tip")
    tip.add_geom(type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[0.01, 0, 0])
    obj = spec.worldbody.add_body(name="object")
    obj.add_freejoint()
    obj.add_geom(type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[0.02, 0, 0])
    model = spec.compile()
    data = mujoco.MjData(model)
    tips = {"index_tip": np.array([0]), "thumb_tip": np.array([], dtype=int)}
    for gap, touching in ((0.001, True), (0.01, False), (-0.003, True)):
        data.qpos[0] = 0.03 + gap  # the object's centre on x; its surface at 0.01 + gap from the tip's
        mujoco.mj_kinematics(model, data)
        model.geom_margin[1] = 0.05  # as hand_object_distance's pass leaves the contacts: pairs farther out too
        mujoco.mj_collision(model, data)
        points = fingertip_contacts(data, tips, np.array([1]))
        assert np.isnan(points[1]).all()  # a fingertip with no geoms never touches
        if touching:
            np.testing.assert_allclose(points[0], [0.01 + gap, 0.0, 0.0], atol=1e-6)  # on the object's surface
        else:
            assert np.isnan(points[0]).all()


def test_contact_term_pulls_the_fingertip_onto_the_touched_point() -> None:
    source = _customized_source()
    hand = _hand("allegro")
    free = retarget_trajectory(source, hand)
    tips = _world_sites("allegro", free.q, ("ff_tip",))[:, 0]
    n = source.n_frames
    touched = tips + np.array([0.0, 0.0, -0.02])  # 2 cm below where the keypoints put the index tip
    track = _ball_track(touched[n // 2], n, -0.001)
    points = np.full((n, 2, 3), np.nan)
    on = np.arange(n) >= n // 2  # the operator touched from mid-way on
    points[on, 1] = touched[on]
    track = ObjectTrack(track.bodies, track.geoms, track.body_pos, track.body_rot, track.hand_distance,
                        ("thumb_tip", "index_tip"), points)
    config = RetargetConfig(hand="allegro", clearance=0.0, contact_weight=20.0)
    kept = retarget_trajectory(source, hand, config, objects=track)
    assert kept.info["contact_frames"] == on.sum()
    after = np.linalg.norm(_world_sites("allegro", kept.q, ("ff_tip",))[:, 0] - touched, axis=1)
    before = np.linalg.norm(tips - touched, axis=1)
    assert np.all(after[on] < 0.5 * before[on])  # on contact frames the tip goes to the touched point
    np.testing.assert_allclose(kept.q[~on], free.q[~on], atol=1e-9)  # off contact: the keypoints alone
    off = retarget_trajectory(source, hand, RetargetConfig(hand="allegro", clearance=0.0), objects=track)
    assert "contact_frames" not in off.info  # weight 0 (the default): no term
    np.testing.assert_allclose(off.q, free.q, atol=1e-9)

"""The per-part object clearance: hand parts, their distances, the objective's rows and what they do."""

from __future__ import annotations

import functools

import mujoco
import numpy as np
import pytest
from conftest import customized_source as _customized_source

from manyhands.retarget import HandKinematics, RetargetConfig, retarget_trajectory
from manyhands.retarget.clearance import (
    HAND_PARTS,
    ObjectTrack,
    ObstacleGeom,
    geom_parts,
    hand_object_distance,
    part_distances,
)
from manyhands.retarget.trajectory import position_problem
from manyhands.robots.registry import build_hand

SPHERE = int(mujoco.mjtGeom.mjGEOM_SPHERE)
RADIUS = 0.015
BALL = ObstacleGeom(body=0, type=SPHERE, size=(RADIUS, 0.0, 0.0), pos=(0.0, 0.0, 0.0), quat=(1.0, 0.0, 0.0, 0.0))


@functools.cache
def _hand(name: str):
    return build_hand(name)


def _track(center: np.ndarray, n_frames: int, part_distance: np.ndarray | None) -> ObjectTrack:
    """A ball fixed at ``center``; the operator's hand touching it, its parts at ``part_distance`` (P,)."""
    parts = None if part_distance is None else np.tile(part_distance, (n_frames, 1))
    return ObjectTrack(("ball",), (BALL,), np.tile(center, (n_frames, 1, 1)), np.tile(np.eye(3), (n_frames, 1, 1, 1)),
                       np.full(n_frames, -0.001), part_distance=parts)


@pytest.mark.parametrize("name", ["svh", "allegro", "customized"])
def test_every_colliding_hand_geom_has_its_finger_or_the_palm(name: str) -> None:
    hand = _hand(name)
    model = hand.compile()
    part = geom_parts(model, hand)
    colliding = (model.geom_contype | model.geom_conaffinity) > 0
    assert (part[colliding] >= 0).all() and (part[~colliding] == -1).all()
    for finger, joints in zip(hand.fingers, hand.finger_joints):
        last = model.jnt_bodyid[model.joint(joints[-1]).id]  # the fingertip's body
        tip_geoms = np.flatnonzero(colliding & (model.geom_bodyid == last))
        assert len(tip_geoms) and (part[tip_geoms] == HAND_PARTS.index(finger)).all(), finger
    root_geoms = np.flatnonzero(colliding & (model.geom_bodyid == model.body(hand.root_body).id))
    assert (part[root_geoms] == 0).all()


def _kinematics_beside_index_tip(depth: float) -> tuple[HandKinematics, np.ndarray]:
    """Allegro kinematics at the rest pose with a ball under the index fingertip whose surface lies ``depth``
    beyond the tip site (so the pad goes at least that deep into it)."""
    kin = HandKinematics(_hand("allegro"), ("ff_tip",), obstacles=(1, (BALL,), 0.05))
    x = kin.default_free()
    tip = kin.positions(x)[0].copy()
    kin.set_obstacle_poses(np.array([tip + [0.0, 0.0, -(RADIUS - depth)]]), np.eye(3)[None])
    kin.positions(x)
    return kin, x


def test_part_distances_split_the_hand_object_distance() -> None:
    kin, _ = _kinematics_beside_index_tip(0.004)
    obstacle = np.flatnonzero(kin.model.geom_contype == 2)
    hand = np.flatnonzero(kin.geom_part >= 0)
    per_part = part_distances(kin.model, kin.data, kin.geom_part, obstacle)
    assert per_part.shape == (len(HAND_PARTS),)
    assert per_part.min() == pytest.approx(hand_object_distance(kin.model, kin.data, hand, obstacle), abs=1e-9)
    assert int(np.argmin(per_part)) == HAND_PARTS.index("index")  # the ball is under the index fingertip


def test_per_part_gaps_use_each_contacts_own_part() -> None:
    kin, _ = _kinematics_beside_index_tip(0.006)
    dist, _ = kin.obstacle_distances(0.05)
    index_depth = dist.min()
    assert index_depth < -0.002
    required = np.full(len(HAND_PARTS), 0.05)
    required[HAND_PARTS.index("index")] = index_depth - 0.001  # the index may go deeper than it is
    gap, _ = kin.obstacle_gaps(required)
    uniform, _ = kin.obstacle_gaps(0.05)
    assert len(gap) < len(uniform)  # its contacts drop out, the other parts' stay
    assert (gap > 0).all()


def test_per_part_clearance_gradient_matches_finite_differences() -> None:
    """The per-part rows are rows of the one objective: its gradient there is the cost's derivative."""
    hand = _hand("allegro")
    config = RetargetConfig(hand="allegro", clearance=0.02, clearance_weight=30.0).resolve(hand)
    track = _track(np.zeros(3), 1, np.zeros(len(HAND_PARTS)))
    problem = position_problem(hand, config, track)
    kin = problem.kin
    x = kin.default_free() + 0.1 * (kin.upper - kin.default_free()).clip(max=1.0)
    tip = kin.positions(x)[[s for s, _ in config.keypoints].index("ff_tip")].copy()
    kin.set_obstacle_poses(np.array([tip + [0.0, 0.0, -(RADIUS - 0.006)]]), np.eye(3)[None])
    required = np.full(len(HAND_PARTS), 0.02)
    required[HAND_PARTS.index("index")] = -0.002
    targets = problem.local_positions(x) + 0.01
    kin.positions(x)
    assert len(kin.obstacle_gaps(required)[0]) > 0  # the rows are there at x
    grad = problem.gradient(x, targets, required=required)
    eps = 1e-6
    fd = np.array([
        (problem.cost(x + eps * e, targets, required=required) - problem.cost(x - eps * e, targets, required=required))
        / (2 * eps)
        for e in np.eye(kin.n_free)
    ])
    np.testing.assert_allclose(grad, fd, rtol=1e-3, atol=2e-5)
    assert np.abs(grad - problem.gradient(x, targets)).max() > 1e-3  # and the clearance rows are in it


def test_a_finger_goes_no_deeper_than_the_operators_did() -> None:
    source = _customized_source()
    hand = _hand("allegro")
    free = retarget_trajectory(source, hand)
    kin = HandKinematics(hand, ("ff_tip",), include_root=True)
    tips = np.stack([kin.positions(kin.free(q)).copy() for q in free.q])[:, 0]
    n = source.n_frames
    center = tips[n // 2]  # a ball right where the free solution's index tip goes: 15 mm deep
    allowed = -0.004
    parts = np.full(len(HAND_PARTS), 0.05)
    parts[HAND_PARTS.index("index")] = allowed
    config = RetargetConfig(hand="allegro", clearance=0.01, clearance_per_part=True)
    kept = retarget_trajectory(source, hand, config, objects=_track(center, n, parts))
    assert kept.info["clearance_frames"] == n  # every frame, the operator touching or not
    off_centre = np.linalg.norm(np.stack([kin.positions(kin.free(q)).copy() for q in kept.q])[:, 0] - center, axis=1)
    # Without the term the index tip sits at the ball's centre; with it, its pad (the tip's geom) goes about
    # as deep as the operator's finger did, so the tip site stays well out of the centre.
    assert off_centre[n // 2] > 0.5 * RADIUS
    # The plain clearance leaves a touching frame alone: the free solution again.
    touching = retarget_trajectory(source, hand, RetargetConfig(hand="allegro", clearance=0.01),
                                   objects=_track(center, n, parts))
    np.testing.assert_allclose(touching.q, free.q, atol=1e-9)
    # Without per-part distances in the track, per_part is refused rather than ignored.
    with pytest.raises(ValueError, match="per-part"):
        retarget_trajectory(source, hand, config, objects=_track(center, n, None))


def test_object_track_part_distances_are_checked_and_carried() -> None:
    track = _track(np.zeros(3), 3, np.linspace(-0.01, 0.04, len(HAND_PARTS)))
    required = track.part_required(0.02)
    assert required.shape == (3, len(HAND_PARTS)) and required.max() == 0.02 and required.min() == -0.01
    moved = track.moved(np.eye(3), np.ones(3))
    np.testing.assert_array_equal(moved.part_distance, track.part_distance)
    with pytest.raises(ValueError, match="part_distance"):
        ObjectTrack(track.bodies, track.geoms, track.body_pos, track.body_rot, track.hand_distance,
                    part_distance=np.zeros((3, 2)))
    assert RetargetConfig.from_dict({"hand": "svh", "object_clearance": {"per_part": True}}).object_clearance.per_part
    with pytest.raises(ValueError, match="true or false"):
        RetargetConfig.from_dict({"hand": "svh", "object_clearance": {"per_part": 1}})

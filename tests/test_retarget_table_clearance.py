"""The table-clearance term: lowest points of hand geoms, its rows in the one objective, the track's table, config."""

from __future__ import annotations

import functools

import mujoco
import numpy as np
import pytest

from manyhands.retarget import RetargetConfig
from manyhands.retarget.clearance import ObjectTrack, ObstacleGeom, hand_geoms, lowest_points, table_gaps
from manyhands.retarget.trajectory import position_problem
from manyhands.robots.registry import build_hand

SPHERE = int(mujoco.mjtGeom.mjGEOM_SPHERE)
BALL = ObstacleGeom(body=0, type=SPHERE, size=(0.015, 0.0, 0.0), pos=(0.0, 0.0, 0.0), quat=(1.0, 0.0, 0.0, 0.0))


@functools.cache
def _hand(name: str):
    return build_hand(name)


def _track(n_frames: int, **table) -> ObjectTrack:
    """A ball far from the hand (its clearance never binds), the operator's hand clear of it."""
    far = np.array([1.0, 1.0, 1.0])
    return ObjectTrack(("ball",), (BALL,), np.tile(far, (n_frames, 1, 1)), np.tile(np.eye(3), (n_frames, 1, 1, 1)),
                       np.full(n_frames, 0.05), **table)


@pytest.mark.parametrize("name", ["svh", "allegro", "adroit"])
def test_lowest_points_are_the_lowest_of_each_geom(name: str) -> None:
    """Each geom's lowest point lies on it and no surface point MuJoCo finds against a plane lies lower."""
    hand = _hand(name)
    spec = hand.spec.copy()
    spec.worldbody.add_geom(name="probe_plane", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[2.0, 2.0, 0.1],
                            pos=[0.0, 0.0, -1.0], contype=1, conaffinity=1, margin=2.0)
    model = spec.compile()
    data = mujoco.MjData(model)
    rng = np.random.default_rng(0)
    data.qpos[:] = model.qpos0
    limited = model.jnt_limited.astype(bool)
    lo, hi = model.jnt_range[:, 0], model.jnt_range[:, 1]
    q = np.where(limited, lo + rng.uniform(0.2, 0.8, model.njnt) * (hi - lo), 0.0)
    data.qpos[model.jnt_qposadr] = q
    mujoco.mj_forward(model, data)
    geoms = hand_geoms(model, hand)
    up = np.array([0.0, 0.0, 1.0])
    low = lowest_points(model, data, geoms, up)
    plane = model.geom("probe_plane").id
    by_geom = {}
    for c in data.contact[: data.ncon]:
        if plane in (c.geom1, c.geom2):
            other = c.geom2 if c.geom1 == plane else c.geom1
            by_geom[other] = min(by_geom.get(other, np.inf), c.dist)
    checked = 0
    for row, g in enumerate(geoms):
        if g in by_geom:  # MuJoCo's distance to the plane z = -1 is the geom's lowest height above it
            assert low[row, 2] + 1.0 == pytest.approx(by_geom[g], abs=2e-4), model.geom(g).name
            checked += 1
    assert checked >= len(geoms) // 2


def test_table_rows_are_rows_of_the_one_objective() -> None:
    """Gradient of the cost with the table rows on matches finite differences; the rows change it."""
    hand = _hand("svh")
    config = RetargetConfig(hand="svh", root_slack=0.04, root_rotation_slack=0.35, table_margin=0.01,
                            table_weight=30.0).resolve(hand)
    problem = position_problem(hand, config, _track(1))
    assert problem.table_active
    kin = problem.kin
    x = kin.default_free() + 0.2 * (kin.upper - kin.default_free()).clip(max=1.0)
    x[: kin.n_root_slack] = [0.01, -0.01, 0.02, 0.1, -0.05, 0.08]
    kin.positions(x)
    low = lowest_points(kin.model, kin.data, hand_geoms(kin.model, hand), np.array([0.0, 0.0, 1.0]))
    # A tilted table whose plane cuts through the hand: some geoms below the margin, some above.
    normal = np.array([0.1, -0.05, 1.0]) / np.linalg.norm([0.1, -0.05, 1.0])
    table = (np.array([0.0, 0.0, float(np.median(low[:, 2]))]), normal)
    gap, _ = table_gaps(kin.model, kin.data, hand_geoms(kin.model, hand), *table, 0.01)
    assert 0 < len(gap) < len(low)
    targets = problem.local_positions(x) + 0.01
    grad = problem.gradient(x, targets, table=table)
    eps = 1e-6
    fd = np.array([
        (problem.cost(x + eps * e, targets, table=table) - problem.cost(x - eps * e, targets, table=table)) / (2 * eps)
        for e in np.eye(kin.n_free)
    ])
    np.testing.assert_allclose(grad, fd, rtol=1e-3, atol=2e-5)
    assert np.abs(grad - problem.gradient(x, targets)).max() > 1e-3  # the table rows are in it
    # The solver lifts the hand off that table.
    sol = problem.solve(x, targets, table=table)
    kin.positions(sol.x)
    after, _ = table_gaps(kin.model, kin.data, hand_geoms(kin.model, hand), *table, 0.01)
    assert after.sum() < 0.2 * gap.sum()


def test_the_term_is_off_without_a_margin_or_a_track() -> None:
    hand = _hand("svh")
    off = position_problem(hand, RetargetConfig(hand="svh").resolve(hand), _track(1))
    assert not off.table_active
    no_track = position_problem(hand, RetargetConfig(hand="svh", table_margin=0.01).resolve(hand), None)
    assert not no_track.table_active


def test_the_track_carries_the_table_and_moves_it() -> None:
    track = _track(2)
    np.testing.assert_array_equal(track.table_point, np.zeros((2, 3)))  # the task scenes' table top, z = 0
    np.testing.assert_array_equal(track.table_normal, np.tile([0.0, 0.0, 1.0], (2, 1)))
    turn = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    tilt = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
    moved = track.moved(np.stack([turn, tilt]), np.array([[0.0, 0.0, 0.5], [1.0, 0.0, 0.0]]))
    np.testing.assert_allclose(moved.table_point, [[0.0, 0.0, 0.5], [1.0, 0.0, 0.0]])
    np.testing.assert_allclose(moved.table_normal, [[0.0, 0.0, 1.0], [0.0, -1.0, 0.0]], atol=1e-12)
    with pytest.raises(ValueError, match="table_point"):
        _track(2, table_point=np.zeros((3, 3)))
    with pytest.raises(ValueError, match="unit"):
        _track(2, table_normal=np.tile([0.0, 0.0, 2.0], (2, 1)))


def test_table_clearance_config_is_validated_and_read_from_yaml(tmp_path) -> None:
    config = RetargetConfig.from_dict({"hand": "svh", "table_clearance": {"margin": 0.01, "weight": 10}})
    assert config.table_clearance.margin == 0.01 and config.table_clearance.weight == 10
    assert RetargetConfig(hand="svh", table_margin=0.02).table_clearance.margin == 0.02
    assert RetargetConfig(hand="svh").table_clearance.margin == 0.0  # off unless asked for
    path = tmp_path / "svh.yaml"
    path.write_text("hand: svh\ntable_clearance:\n  margin: 0.008\n")
    assert RetargetConfig.from_yaml(path).table_clearance.margin == 0.008
    assert RetargetConfig.from_dict(config.to_dict()) == config
    for bad, match in (({"margin": -0.01}, "must be >= 0"), ({"margin": 0.2}, "at most"),
                       ({"weight": "heavy"}, "finite number"), ({"depth": 1}, "unknown")):
        with pytest.raises(ValueError, match=match):
            RetargetConfig.from_dict({"hand": "svh", "table_clearance": bad})

"""Keypoint retargeting: kinematics, objective/gradient, couplings, bounds, warm start, smoothness, roots,
online modes and the CLI, over every registered hand but the customized one (the source)."""

from __future__ import annotations

import functools
import json

import mujoco
import numpy as np
import pytest

from manyhands.hand import HandShape, forward_kinematics, random_pose_sequence
from manyhands.hand.skeleton import LANDMARK_NAMES
from manyhands.retarget import (
    HandKinematics,
    OnlineRetargeter,
    RetargetConfig,
    SourceKeypoints,
    position_problem,
    retarget_trajectory,
    source_from_customized,
)
from manyhands.retarget.optimizer import euler_xyz, palm_anchored_targets, wrist_frame, wrist_frame_one
from manyhands.robots.customized import pose_to_qpos
from manyhands.robots.registry import build_hand, list_hands

TARGETS = [h for h in list_hands() if h != "customized"]
COUPLED = [h for h in TARGETS if build_hand(h).couplings]
# Mean / max keypoint error bounds (m) for retargeting the customized hand's own
# keypoints at random poses (measured: see the report in the docstring of
# test_self_retargeting_error_bounds; the bounds leave ~30 % headroom).
TIP_MEAN_BOUND = {"allegro": 0.010, "xarm6_allegro": 0.010, "svh": 0.030, "adroit": 0.012, "shadow": 0.013}
ALL_MEAN_BOUND = 0.030
MAX_BOUND = 0.13


@functools.cache
def _hand(name: str):
    return build_hand(name)


@functools.cache
def _customized_source(n_frames: int = 60, seed: int = 0, frames_per_key: int = 6) -> SourceKeypoints:
    """The customized hand's keypoints along a random motion (root moving and turning too)."""
    rng = np.random.default_rng(seed)
    pose = random_pose_sequence(rng, n_frames, n_keys=max(2, n_frames // frames_per_key), scale=1.0)
    qpos = np.zeros((n_frames, 51))
    qpos[:, 6:] = pose_to_qpos(pose)
    qpos[:, :3] = np.linspace([0.0, 0.0, 0.2], [0.05, -0.05, 0.25], n_frames)
    qpos[:, 3:6] = np.linspace([0.2, -0.3, 0.5], [-0.3, 0.4, -0.8], n_frames)
    return source_from_customized(_hand("customized"), qpos)


@functools.cache
def _result(name: str):
    return retarget_trajectory(_customized_source(), _hand(name))


def _landmarks(n_frames: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    pose = random_pose_sequence(rng, n_frames, n_keys=max(2, n_frames // 10), scale=0.9)
    t = np.linspace(0, 1, n_frames)[:, None]
    rot = np.stack([np.eye(3)] * n_frames)
    angle = 0.8 * t[:, 0]
    rot[:, 0, 0], rot[:, 0, 1], rot[:, 1, 0], rot[:, 1, 1] = (
        np.cos(angle),
        -np.sin(angle),
        np.sin(angle),
        np.cos(angle),
    )
    return forward_kinematics(
        HandShape().rest_skeleton(), pose, np.hstack([0.1 * t, 0 * t, 0.4 + 0 * t]), rot
    )


# ------------------------------------------------------------------ kinematics


@pytest.mark.parametrize("name", TARGETS)
def test_keypoint_jacobian_matches_finite_differences(name: str) -> None:
    hand = _hand(name)
    kin = HandKinematics(hand, [k.site for k in hand.keypoints], include_root=True)
    rng = np.random.default_rng(1)
    lo = np.where(np.isfinite(kin.lower), kin.lower, -1.0)
    hi = np.where(np.isfinite(kin.upper), kin.upper, 1.0)
    x = rng.uniform(lo, hi)
    kin.positions(x)
    jac = kin.jacobian()
    eps = 1e-6
    fd = np.empty_like(jac)
    for i in range(kin.n_free):
        dx = np.zeros(kin.n_free)
        dx[i] = eps
        fd[:, i] = (kin.positions(x + dx) - kin.positions(x - dx)).ravel() / (2 * eps)
    np.testing.assert_allclose(jac, fd, atol=1e-6)


@pytest.mark.parametrize("name", COUPLED)
def test_couplings_leave_only_master_dofs(name: str) -> None:
    hand = _hand(name)
    kin = HandKinematics(hand, ["palm"])
    coupled = {c.joint for c in hand.couplings}
    assert set(kin.free_names) == set(hand.all_finger_joints) - coupled
    if name == "svh":
        assert kin.n_free == 9  # the SVH's nine actuated DoF


# --------------------------------------------------------------- objective


def test_gradient_matches_finite_differences_of_the_objective() -> None:
    """The smoothness term is in the objective and the gradient alike (not the gradient only)."""
    hand = _hand("svh")
    config = RetargetConfig.for_hand(hand, alpha=0.05)  # large, so the term is visible in the check
    problem = position_problem(hand, config)
    rng = np.random.default_rng(3)
    kin = problem.kin
    x = kin.clip(rng.uniform(kin.lower, kin.upper))
    x_prev = kin.clip(x + rng.normal(0, 0.2, kin.n_free))
    targets = problem.local_positions(kin.clip(rng.uniform(kin.lower, kin.upper)))
    for prev in (None, x_prev):
        grad = problem.gradient(x, targets, prev)
        eps = 1e-6
        fd = np.array(
            [
                (problem.cost(x + eps * e, targets, prev) - problem.cost(x - eps * e, targets, prev))
                / (2 * eps)
                for e in np.eye(kin.n_free)
            ]
        )
        np.testing.assert_allclose(grad, fd, rtol=1e-5, atol=1e-9)
    # The objective's value really contains alpha ||q - q_prev||^2 (coupled joints included).
    dq = kin.full(x) - kin.full(x_prev)
    assert problem.cost(x, targets, x_prev) - problem.cost(x, targets) == pytest.approx(0.05 * dq @ dq)


# -------------------------------------------------------- offline retargeting


@pytest.mark.parametrize("name", TARGETS)
def test_self_retargeting_error_bounds(name: str) -> None:
    """Retarget the customized hand's own keypoints at random poses; errors stay within per-hand bounds.

    Measured on this 60-frame motion (mm, mean / max over frames): see the report printed by
    ``pytest -s``. The palm row's error is |palm_offset| by construction.
    """
    res = _result(name)
    err = res.keypoint_error
    tips = [k for k, lm in enumerate(res.keypoint_names) if lm.endswith("_tip")]
    print(
        f"\n{name}: all mean {1e3 * err.mean():.1f} max {1e3 * err.max():.1f} mm; "
        f"tips mean {1e3 * err[:, tips].mean():.1f} max {1e3 * err[:, tips].max():.1f} mm"
    )
    assert np.all(np.isfinite(res.q))
    assert err[:, tips].mean() < TIP_MEAN_BOUND[name]
    assert err.mean() < ALL_MEAN_BOUND
    assert err.max() < MAX_BOUND


@pytest.mark.parametrize("name", TARGETS)
def test_result_layout_and_joint_bounds(name: str) -> None:
    hand = _hand(name)
    res = _result(name)
    assert res.includes_root
    assert res.joint_names == tuple(hand.root_joints) + tuple(hand.all_finger_joints)
    assert res.q.shape == (60, len(res.joint_names))
    assert res.keypoint_error.shape == (60, len(res.keypoint_names))
    model = hand.compile()
    for i, joint in enumerate(res.joint_names):
        jid = model.joint(joint).id
        if model.jnt_limited[jid]:
            lo, hi = model.jnt_range[jid]
            assert np.all(res.q[:, i] >= lo - 1e-9) and np.all(res.q[:, i] <= hi + 1e-9), joint


@pytest.mark.parametrize("name", COUPLED)
def test_result_respects_couplings(name: str) -> None:
    hand = _hand(name)
    res = _result(name)
    index = {n: i for i, n in enumerate(res.joint_names)}
    for c in hand.couplings:
        np.testing.assert_allclose(
            res.q[:, index[c.joint]], c.multiplier * res.q[:, index[c.master]] + c.offset, atol=1e-12
        )


@pytest.mark.parametrize("name", ["allegro", "svh", "adroit"])
def test_flying_root_places_the_palm_on_the_source_palm(name: str) -> None:
    """Root joints (slides + x-y-z hinges) reproduce the wrist rotation and put palm site + offset on the source palm."""
    hand, res, src = _hand(name), _result(name), _customized_source()
    model = hand.compile()
    data = mujoco.MjData(model)
    root = model.body(hand.root_body).id
    offset = np.asarray(res.config.palm_offset)
    for t in (0, 30, 59):
        for i, joint in enumerate(res.joint_names):
            data.qpos[model.joint(joint).qposadr[0]] = res.q[t, i]
        mujoco.mj_kinematics(model, data)
        rot = data.xmat[root].reshape(3, 3)
        np.testing.assert_allclose(rot, src.wrist_rot[t], atol=1e-9)
        palm = data.site("palm").xpos + rot @ offset
        np.testing.assert_allclose(palm, src.positions["palm"][t], atol=1e-9)


def test_arm_hand_root_by_ik() -> None:
    res = _result("xarm6_allegro")
    assert res.joint_names[:6] == tuple(_hand("xarm6_allegro").root_joints)
    assert res.info["max_ik_error"] < 2e-3  # 6D pose error (m, 0.1 m per rad)
    # The arm-mounted Allegro matches the flying Allegro's fingers.
    flying = _result("allegro")
    np.testing.assert_allclose(res.keypoint_error.mean(), flying.keypoint_error.mean(), atol=1e-3)


def test_euler_xyz_round_trip() -> None:
    rng = np.random.default_rng(0)
    angles = rng.uniform(-1.4, 1.4, (20, 3))
    c, s = np.cos(angles), np.sin(angles)
    one, zero = np.ones(20), np.zeros(20)
    rx = np.stack([one, zero, zero, zero, c[:, 0], -s[:, 0], zero, s[:, 0], c[:, 0]], 1).reshape(20, 3, 3)
    ry = np.stack([c[:, 1], zero, s[:, 1], zero, one, zero, -s[:, 1], zero, c[:, 1]], 1).reshape(20, 3, 3)
    rz = np.stack([c[:, 2], -s[:, 2], zero, s[:, 2], c[:, 2], zero, zero, zero, one], 1).reshape(20, 3, 3)
    np.testing.assert_allclose(euler_xyz(rx @ ry @ rz), angles, atol=1e-12)


def test_warm_start_reduces_iterations() -> None:
    hand = _hand("allegro")
    config = RetargetConfig.for_hand(hand)
    problem = position_problem(hand, config)
    # A hand motion at a camera's pace: a new pose every second (30 frames).
    src = _customized_source(90, 1, 30)
    landmarks = tuple(lm for _, lm in config.keypoints)
    anchor = problem.local_positions(problem.kin.default_free())[0] + np.asarray(config.palm_offset)
    targets = palm_anchored_targets(src.local(), landmarks, anchor, config.scale)
    res = retarget_trajectory(src, hand, config)
    x_all = problem.kin.free(res.q[:, 6:])
    warm, cold = [], []
    for t in range(1, 90, 4):
        warm.append(problem.solve(x_all[t - 1], targets[t], x_all[t - 1], tol=config.tol).iterations)
        cold.append(
            problem.solve(problem.kin.default_free(), targets[t], x_all[t - 1], tol=config.tol).iterations
        )
    assert np.mean(warm) < 0.6 * np.mean(cold)
    assert np.mean(warm) <= 8


def test_smoothness_term_lowers_frame_to_frame_jumps() -> None:
    src = _customized_source()
    rng = np.random.default_rng(7)
    noisy = {k: v + rng.normal(0.0, 0.004, v.shape) for k, v in src.positions.items()}
    noisy_src = SourceKeypoints(noisy, src.wrist_pos, src.wrist_rot)
    hand = _hand("allegro")
    rough = retarget_trajectory(
        noisy_src, hand, RetargetConfig(hand="allegro", alpha=0.0), include_root=False
    )
    smooth = retarget_trajectory(
        noisy_src, hand, RetargetConfig(hand="allegro", alpha=2e-3), include_root=False
    )

    def jump(q: np.ndarray) -> float:
        return float(np.mean(np.abs(np.diff(q, axis=0))))

    assert jump(smooth.q) < 0.8 * jump(rough.q)


def test_four_finger_hand_ignores_the_little_finger() -> None:
    hand = _hand("allegro")
    config = RetargetConfig.for_hand(hand)
    assert not any(lm.startswith("little") for _, lm in config.keypoints)
    src = _customized_source()
    moved = {k: (v + 0.05 if k.startswith("little") else v) for k, v in src.positions.items()}
    a = retarget_trajectory(src, hand)
    b = retarget_trajectory(SourceKeypoints(moved, src.wrist_pos, src.wrist_rot), hand)
    np.testing.assert_array_equal(a.q, b.q)


def test_landmark_source_without_wrist_gives_finger_joints_only() -> None:
    landmarks = _landmarks(30)
    res = retarget_trajectory(landmarks, "allegro")
    assert not res.includes_root
    assert res.joint_names == tuple(_hand("allegro").all_finger_joints)
    assert res.q.shape == (30, 16)
    # The Kabsch wrist frame of exact landmarks is the wrist pose they were made with.
    pos, rot = wrist_frame(landmarks)
    np.testing.assert_allclose(pos, landmarks[:, 0], atol=1e-9)
    _, r1 = wrist_frame_one(landmarks[5])
    np.testing.assert_allclose(r1, rot[5], atol=1e-12)


# ------------------------------------------------------------------- config


def test_config_validation_and_loading(tmp_path) -> None:
    with pytest.raises(ValueError, match="alpha"):
        RetargetConfig(hand="allegro", alpha=-1.0)
    with pytest.raises(ValueError, match="scale"):
        RetargetConfig(hand="allegro", scale=0.0)
    with pytest.raises(ValueError, match="unknown landmark"):
        RetargetConfig(hand="allegro", weights={"pinky": 1.0})
    with pytest.raises(ValueError, match="unknown fields"):
        RetargetConfig.from_dict({"hand": "allegro", "alhpa": 1.0})
    with pytest.raises(ValueError, match="no site"):
        RetargetConfig(hand="allegro", keypoints=(("palm", "palm"), ("nope", "index_tip"))).resolve(
            _hand("allegro")
        )
    path = tmp_path / "allegro.yaml"
    path.write_text("hand: allegro\nscale: 1.3\nalpha: 0.001\nweights: {thumb_tip: 2.0}\n", encoding="utf-8")
    config = RetargetConfig.from_yaml(path)
    assert (
        config.scale == 1.3 and config.weight_of("thumb_tip") == 2.0 and config.weight_of("index_tip") == 1.0
    )
    resolved = config.resolve(_hand("allegro"))
    assert RetargetConfig.from_dict(resolved.to_dict()) == resolved


def test_default_scales_follow_hand_size() -> None:
    scales = {name: RetargetConfig.for_hand(_hand(name)).scale for name in ("allegro", "svh", "adroit")}
    assert 1.3 < scales["allegro"] < 1.45  # ~253 mm vs ~182 mm long
    assert 0.95 < scales["svh"] < 1.1 and 1.0 < scales["adroit"] < 1.2


# ------------------------------------------------------------------- online


@pytest.mark.parametrize("mode", ["position", "vector", "dexpilot"])
@pytest.mark.parametrize("name", ["allegro", "svh", "adroit"])
def test_online_retargeting_from_landmarks(name: str, mode: str) -> None:
    hand = _hand(name)
    # No time budget here: with one, results depend on the machine's load.
    retargeter = OnlineRetargeter(
        hand, mode=mode, config=RetargetConfig(hand=name, online_time_budget_ms=None)
    )
    kin = retargeter.problem.kin
    landmarks = _landmarks(40)
    q_first = retargeter.retarget(landmarks[0])
    assert q_first.shape == (len(hand.all_finger_joints),)
    res = retargeter.retarget_sequence(landmarks)
    np.testing.assert_allclose(res.q[0], q_first)  # retarget_sequence resets: the same cold first frame
    x = kin.free(res.q)
    assert np.all(x >= kin.lower - 1e-9) and np.all(x <= kin.upper + 1e-9)
    np.testing.assert_allclose(res.q, kin.full(x), atol=1e-12)  # couplings applied
    assert res.iterations[1:].max() <= retargeter.config.online_max_iters
    tips = [k for k, lm in enumerate(res.keypoint_names) if lm.endswith("_tip")]
    assert res.keypoint_error[:, tips].mean() < 0.05


def test_dexpilot_pinch_closes_the_robot_pinch() -> None:
    """A human pinch (thumb tip 1 cm from the index tip) brings the robot's tips closer under dexpilot than vector."""
    skeleton = HandShape().rest_skeleton()
    pose = np.zeros((15, 3))
    pose[0] = [0.9, 0.6, 0.4]  # thumb opposed
    pose[1, 1], pose[2, 1] = 0.4, 0.4
    pose[3, 1], pose[4, 1], pose[5, 1] = 0.6, 0.8, 0.5  # index curled
    lm = forward_kinematics(skeleton, pose[None])[0]
    thumb, index = LANDMARK_NAMES.index("thumb_tip"), LANDMARK_NAMES.index("index_tip")
    lm[thumb] = lm[index] + np.array([0.0, 0.0, -0.01])  # the thumb pad under the index tip
    gaps = {}
    for mode in ("vector", "dexpilot"):
        r = OnlineRetargeter(_hand("allegro"), mode=mode)
        for _ in range(6):  # settle (warm start and smoothness)
            q = r.retarget(lm)
        k = {name: i for i, name in enumerate(r.landmarks)}
        p = r.problem.local_positions(r.problem.kin.free(q))
        gaps[mode] = float(np.linalg.norm(p[k["thumb_tip"]] - p[k["index_tip"]]))
    assert gaps["dexpilot"] < 0.7 * gaps["vector"]
    assert gaps["dexpilot"] < 0.03


def test_online_reset_and_bad_input() -> None:
    r = OnlineRetargeter("svh", mode="vector", config=RetargetConfig(hand="svh", online_time_budget_ms=None))
    landmarks = _landmarks(5)
    a = r.retarget(landmarks[3])
    r.retarget(landmarks[4])
    r.reset()
    np.testing.assert_allclose(r.retarget(landmarks[3]), a)
    with pytest.raises(ValueError):
        r.retarget(np.zeros((20, 3)))
    with pytest.raises(ValueError, match="mode"):
        OnlineRetargeter("svh", mode="fancy")


def test_online_time_budget_stops_iterating() -> None:
    """A frame starts no new iteration past its budget: a tiny budget leaves one iteration a frame."""
    config = RetargetConfig(hand="allegro", online_time_budget_ms=1e-6, online_tol=1e-12, online_rtol=1e-15)
    r = OnlineRetargeter("allegro", mode="position", config=config)
    res = r.retarget_sequence(_landmarks(10))
    assert np.all(res.iterations[1:] == 1)


# ---------------------------------------------------------------------- CLI


@pytest.mark.parametrize("mode", ["offline", "online"])
def test_cli_writes_q_and_json(tmp_path, capsys, mode: str) -> None:
    from manyhands.cli.main import main

    landmarks = _landmarks(12)
    path = tmp_path / "landmarks.npy"
    np.save(path, landmarks)
    out = tmp_path / "q.npy"
    assert main(["retarget", str(path), "--hand", "adroit", "--mode", mode, "--out", str(out), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    q = np.load(out)
    assert q.shape == (12, len(_hand("adroit").all_finger_joints))
    assert summary["frames"] == 12
    assert summary["joint_names"] == list(_hand("adroit").all_finger_joints)
    for key in ("median_ms", "p99_ms", "mean_keypoint_error_mm"):
        assert np.isfinite(summary[key])

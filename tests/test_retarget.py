"""Keypoint retargeting: kinematics, objective/gradient, couplings, bounds, warm start, smoothness, roots,
online modes and the CLI, over every registered hand but the customized one (the source)."""

from __future__ import annotations

import functools
import json

import mujoco
import numpy as np
import pytest
from conftest import customized_source as _customized_source

from manyhands.hand import HandShape, forward_kinematics, random_pose_sequence
from manyhands.hand.palm import wrist_frame, wrist_frame_one
from manyhands.hand.skeleton import LANDMARK_NAMES
from manyhands.retarget import (
    HandKinematics,
    OnlineRetargeter,
    RetargetConfig,
    SourceKeypoints,
    position_problem,
    retarget_trajectory,
)
from manyhands.retarget.config import (
    ClearanceConfig,
    ContactConfig,
    KeypointWeights,
    OnlineConfig,
    PinchConfig,
    RootConfig,
    SolverConfig,
)
from manyhands.retarget.keypoints import palm_anchored_targets
from manyhands.retarget.problem import DAMPING_START, KeypointProblem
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
    config = RetargetConfig.for_hand(hand, solver=SolverConfig(alpha=0.05))  # large, so the term is visible in the check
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


def test_gradient_with_the_contact_term_matches_finite_differences() -> None:
    """The contact rows are rows of the one objective: with them weighted, gradient = finite differences."""
    from manyhands.retarget.clearance import ObjectTrack

    hand = _hand("allegro")
    config = RetargetConfig.for_hand(hand, contact=ContactConfig(weight=3.0))
    track = ObjectTrack((), (), np.zeros((1, 0, 3)), np.zeros((1, 0, 3, 3)), np.zeros(1),
                        ("thumb_tip", "index_tip", "little_tip"), np.zeros((1, 3, 3)))
    problem = position_problem(hand, config, track)
    landmarks = [lm for _, lm in config.keypoints]
    k = len(landmarks)
    # One row per fingertip the hand has (the Allegro has no little finger), on that tip's keypoint.
    assert list(problem.task[k:]) == [landmarks.index("thumb_tip"), landmarks.index("index_tip")]
    rng = np.random.default_rng(7)
    kin = problem.kin
    x = kin.clip(rng.uniform(kin.lower, kin.upper))
    targets = problem.local_positions(kin.clip(rng.uniform(kin.lower, kin.upper)))
    contact = targets[problem.task[k:]] + rng.normal(0, 0.02, (2, 3))  # touched points off the keypoint targets
    rows = np.concatenate([targets, contact])
    weights = np.r_[problem.weights[:k], 3.0, 0.0]  # the thumb touching, the index not
    grad = problem.gradient(x, rows, x, weights)
    eps = 1e-6
    fd = np.array([(problem.cost(x + eps * e, rows, x, weights) - problem.cost(x - eps * e, rows, x, weights))
                   / (2 * eps) for e in np.eye(kin.n_free)])
    np.testing.assert_allclose(grad, fd, rtol=1e-5, atol=1e-9)
    thumb = problem.local_positions(x)[landmarks.index("thumb_tip")]
    assert problem.cost(x, rows, None, weights) - problem.cost(x, rows, None, problem.weights) == (
        pytest.approx(3.0 * np.sum((thumb - contact[0]) ** 2)))  # the default weights: contact rows at 0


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
    """The arm is solved with the fingers as one chain: the wrist follows the operator's closely and the
    fingers match at least as well as the flying Allegro's (the arm may move the palm a little for them)."""
    res = _result("xarm6_allegro")
    assert res.joint_names[:6] == tuple(_hand("xarm6_allegro").root_joints)
    # Measured 2.4 mm and 2.8 degrees at most (6D error 5.5 mm as ArmIK counted it, 0.1 m per rad).
    assert res.info["max_wrist_error_mm"] < 5.0 and res.info["max_wrist_error_deg"] < 5.0
    assert res.info["max_ik_error"] < 0.01
    flying = _result("allegro")
    assert res.keypoint_error.mean() < flying.keypoint_error.mean() + 1e-3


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
        warm.append(problem.solve(x_all[t - 1], targets[t], x_all[t - 1], tol=config.solver.tol).iterations)
        cold.append(
            problem.solve(problem.kin.default_free(), targets[t], x_all[t - 1], tol=config.solver.tol).iterations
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
        noisy_src, hand, RetargetConfig(hand="allegro", solver=SolverConfig(alpha=0.0)), include_root=False
    )
    smooth = retarget_trajectory(
        noisy_src, hand, RetargetConfig(hand="allegro", solver=SolverConfig(alpha=2e-3)), include_root=False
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
        SolverConfig(alpha=-1.0)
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
        hand, mode=mode, config=RetargetConfig(hand=name, online=OnlineConfig(time_budget_ms=None))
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
    assert res.iterations[1:].max() <= retargeter.config.online.max_iters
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
    r = OnlineRetargeter("svh", mode="vector", config=RetargetConfig(hand="svh", online=OnlineConfig(time_budget_ms=None)))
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
    config = RetargetConfig(hand="allegro", online=OnlineConfig(time_budget_ms=1e-6, tol=1e-12, rtol=1e-15))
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


# ------------------------------------------------------- redesign (issue #14)


@pytest.mark.parametrize("name", TARGETS)
def test_compiled_tree_matches_mujoco(name: str) -> None:
    """The solver's compiled kinematics gives MuJoCo's keypoints and Jacobian (root frame), root slack included."""
    hand = _hand(name)
    slack = 0.02 if hand.mounting == "flying" else 0.0
    kin = HandKinematics(hand, [k.site for k in hand.keypoints], root_slack=slack)
    problem = KeypointProblem(kin, [0], [-1], [1.0], 0.0)
    rng = np.random.default_rng(2)
    x = rng.uniform(np.maximum(kin.lower, -1.0), np.minimum(kin.upper, 1.0))
    pos, jac, root = problem.tree.positions_and_jacobian(x)
    rot = problem.root_rot
    np.testing.assert_allclose(pos, (kin.positions(x) - problem.root_pos) @ rot, atol=1e-12)
    mj = kin.jacobian().reshape(-1, 3, kin.n_free)
    np.testing.assert_allclose(jac, np.einsum("ji,kjn->kin", rot, mj).reshape(jac.shape), atol=1e-12)
    body = kin.model.body(hand.root_body).id
    np.testing.assert_allclose(root, (kin.data.xpos[body] - problem.root_pos) @ rot, atol=1e-12)


@pytest.mark.parametrize("name", TARGETS)
def test_reachable_poses_retarget_to_near_zero_error(name: str) -> None:
    """A robot's own forward-kinematics keypoints, as targets, are matched to near zero error by the solver."""
    hand = _hand(name)
    problem = position_problem(hand, RetargetConfig.for_hand(hand))
    kin = problem.kin
    rng = np.random.default_rng(4)
    x_true = kin.clip(rng.uniform(kin.lower, kin.upper, (20, kin.n_free)) * 0.7 + 0.3 * kin.default_free())
    sol, damping = None, DAMPING_START
    errors = []
    for x in x_true:  # a sequence of poses, each warm-started from the last solution
        start = problem.cold_starts() if sol is None else [sol.x]
        sol = problem.solve_multistart(start, problem.local_positions(x), damping=damping, max_iters=200,
                                       tol=1e-10, rtol=1e-14)
        damping = sol.damping
        errors.append(np.abs(sol.positions - problem.local_positions(x)).max())
    assert max(errors) < 1e-4, max(errors)  # 0.1 mm: the exact pose (or one with its keypoints) is found


def test_objective_derivatives_are_what_solve_uses() -> None:
    """evaluate() is the one objective: cost() and gradient() read it, and solve's result has its cost."""
    hand = _hand("allegro")
    problem = position_problem(hand, RetargetConfig.for_hand(hand, solver=SolverConfig(alpha=0.01)))
    kin = problem.kin
    rng = np.random.default_rng(5)
    x_prev = kin.clip(kin.default_free() + rng.normal(0, 0.2, kin.n_free))
    targets = problem.local_positions(kin.clip(x_prev + rng.normal(0, 0.3, kin.n_free)))
    ev = problem.evaluate(x_prev, targets, x_prev, derivatives=True)
    assert ev.cost == problem.cost(x_prev, targets, x_prev)
    np.testing.assert_array_equal(2.0 * ev.half_gradient, problem.gradient(x_prev, targets, x_prev))
    sol = problem.solve(x_prev, targets, x_prev)
    assert sol.cost == pytest.approx(problem.cost(sol.x, targets, x_prev), rel=1e-12)
    np.testing.assert_allclose(sol.positions, problem.local_positions(sol.x), atol=1e-15)
    assert sol.cost < ev.cost


def test_damping_is_passed_not_kept() -> None:
    """solve() keeps no state between frames: the same call gives the same result; the damping goes in and out."""
    hand = _hand("svh")
    problem = position_problem(hand, RetargetConfig.for_hand(hand))
    x0 = problem.kin.default_free()
    targets = problem.local_positions(problem.kin.clip(x0 + 0.4))
    a = problem.solve(x0, targets, x0, damping=1e-3, max_iters=3)
    problem.solve(x0, targets * 1.1, x0, damping=1e-7, max_iters=10)  # another frame in between
    b = problem.solve(x0, targets, x0, damping=1e-3, max_iters=3)
    np.testing.assert_array_equal(a.x, b.x)
    c = problem.solve(x0, targets, x0, damping=1.0, max_iters=3)  # heavier damping: shorter steps
    assert c.cost > a.cost and 1e-7 <= a.damping <= 1e-3


def test_nested_and_flat_config_forms_agree(tmp_path) -> None:
    """YAML and keywords in the earlier flat form map onto the groups; the nested form round-trips."""
    nested = RetargetConfig(
        hand="svh", root=RootConfig(slack=0.04, slack_weight=0.3), object_clearance=ClearanceConfig(margin=0.02),
        online=OnlineConfig(max_iters=5), keypoint_weights=KeypointWeights(overrides={"thumb_tip": 2.0}),
    )
    flat = RetargetConfig(hand="svh", root_slack=0.04, root_slack_weight=0.3, clearance=0.02, online_max_iters=5,
                          weights={"thumb_tip": 2.0})
    assert flat == nested
    path = tmp_path / "svh.yaml"
    path.write_text("hand: svh\nroot_slack: 0.04\nroot_slack_weight: 0.3\nclearance: 0.02\nonline_max_iters: 5\n"
                    "weights: {thumb_tip: 2.0}\n", encoding="utf-8")
    assert RetargetConfig.from_yaml(path) == nested
    assert RetargetConfig.from_dict(nested.to_dict()) == nested
    assert nested.to_dict()["root"] == {"slack": 0.04, "slack_weight": 0.3, "rotation_slack": 0.0,
                                        "rotation_slack_weight": 0.01, "arm_origin": None, "arm_pose_weight": 10.0}
    with pytest.raises(ValueError, match=r"unknown fields \['tool'\] in 'solver'"):
        RetargetConfig.from_dict({"hand": "svh", "solver": {"tool": 1}})
    with pytest.raises(ValueError, match="twice"):
        RetargetConfig.from_dict({"hand": "svh", "tol": 1e-5, "solver": {"tol": 1e-6}})
    with pytest.raises(ValueError, match="online.max_iters' must be a whole number"):
        RetargetConfig.from_dict({"hand": "svh", "online": {"max_iters": 2.5}})
    with pytest.raises(ValueError, match="release"):
        PinchConfig(threshold=0.03, release=0.02)


def test_dexpilot_pinch_switch_has_hysteresis() -> None:
    """A pair that started pinching stays pinched until it parts beyond the release distance, then lets go."""
    config = RetargetConfig(hand="allegro", pinch=PinchConfig(threshold=0.03, release=0.045))
    r = OnlineRetargeter("allegro", mode="dexpilot", config=config)
    base = _landmarks(1)[0]
    thumb, index = LANDMARK_NAMES.index("thumb_tip"), LANDMARK_NAMES.index("index_tip")
    rows = r._pinch_rows
    index_row = next(i for i, row in enumerate(rows) if r.landmarks[r._task[row]] == "index_tip")

    def at(gap: float) -> bool:
        lm = base.copy()
        direction = (lm[thumb] - lm[index]) / np.linalg.norm(lm[thumb] - lm[index])
        lm[thumb] = lm[index] + gap * direction
        r.targets(lm)
        return bool(r._pinching[index_row])

    assert [at(g) for g in (0.05, 0.04, 0.02, 0.04, 0.044, 0.05, 0.04)] == [
        False, False, True, True, True, False, False,
    ]
    r.reset()
    assert not r._pinching.any()

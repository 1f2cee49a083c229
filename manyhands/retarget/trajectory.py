"""Offline retargeting of a whole trajectory (the paper's translation step): frame by frame, warm-started.

The root: a flying hand's root follows the source wrist frame (every hand's root
body frame *is* the human wrist frame) shifted so that the robot's palm centre
plus ``config.palm_offset`` lands on the source palm centre; an arm-mounted hand
gets that root pose through arm IK (:mod:`manyhands.retarget.roots`). The fingers
are solved in the root frame (:class:`~manyhands.retarget.problem.KeypointProblem`),
each frame warm-started from the previous one, with the previous frame's damping.

Two optional terms: root slack (``config.root.slack``) adds the flying root's
three translations to x, within a box about the wrist-anchored position and with
a quadratic cost, for hands whose fingers cannot curl as far as a person's;
object clearance (``config.clearance`` with an :class:`ObjectTrack`) penalizes
robot-object distances below what the operator's hand kept
(:mod:`manyhands.retarget.clearance`); and where the track carries the operator's
fingertip contacts, the contact term pulls each robot fingertip onto the point the
operator's touched (:mod:`manyhands.retarget.contacts`), as extra keypoint rows
with per-frame weights in the same objective.
"""

from __future__ import annotations

import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from manyhands.errors import UserError
from manyhands.retarget.clearance import ObjectTrack
from manyhands.retarget.config import RetargetConfig
from manyhands.retarget.contacts import contact_targets
from manyhands.retarget.keypoints import SourceKeypoints, as_source, palm_anchored_targets
from manyhands.retarget.kinematics import HandKinematics
from manyhands.retarget.problem import DAMPING_START, KeypointProblem
from manyhands.retarget.roots import ArmIK, flying_root_qpos
from manyhands.robots.base import RobotHand


@dataclass
class RetargetResult:
    """A retargeted trajectory in the hand's joint order (root joints, when solved, then finger joints)."""

    q: np.ndarray  # (T, n_joints), couplings applied
    joint_names: tuple[str, ...]
    keypoint_error: np.ndarray  # (T, K) metres, robot keypoint to scaled source keypoint
    keypoint_names: tuple[str, ...]  # the K landmarks (robot sites in ``sites``)
    sites: tuple[str, ...]
    iterations: np.ndarray  # (T,) solver iterations per frame
    frame_ms: np.ndarray  # (T,) finger-solve time per frame, milliseconds
    config: RetargetConfig
    includes_root: bool = False
    info: dict = field(default_factory=dict)

    @property
    def mean_keypoint_error(self) -> float:
        """Mean keypoint error over frames and keypoints, metres."""
        return float(np.mean(self.keypoint_error))


def contact_rows(config: RetargetConfig, objects: ObjectTrack | None) -> list[tuple[int, int]]:
    """The contact term's rows: (keypoint index, index into ``objects.contact_landmarks``) per fingertip both have."""
    if objects is None or config.contact.weight <= 0:
        return []
    landmarks = [lm for _, lm in config.keypoints]
    return [(landmarks.index(lm), f) for f, lm in enumerate(objects.contact_landmarks) if lm in landmarks]


def position_problem(hand: RobotHand, config: RetargetConfig, objects: ObjectTrack | None = None) -> KeypointProblem:
    """The offline problem: every config keypoint matched in position (root frame), the object kept clear of,
    and -- when the track has the operator's fingertip contacts -- one more row per fingertip for the
    contact term (weight 0 until a frame's contact sets it, see :mod:`manyhands.retarget.contacts`)."""
    sites = tuple(s for s, _ in config.keypoints)
    obstacles = None
    clearance = config.object_clearance
    if objects is not None and clearance.margin > 0:
        obstacles = (len(objects.bodies), objects.geoms, clearance.margin)
    kin = HandKinematics(hand, sites, root_slack=config.root.slack, obstacles=obstacles)
    k = len(sites)
    rows = contact_rows(config, objects)
    weights = [config.weight_of(lm) for _, lm in config.keypoints] + [0.0] * len(rows)
    task = list(range(k)) + [kp for kp, _ in rows]
    return KeypointProblem(
        kin, task, [-1] * len(task), weights, config.solver.alpha, config.root.slack_weight, clearance.weight
    )


def _objects_in_rest_frame(
    objects: ObjectTrack, src: SourceKeypoints, palm_shift: np.ndarray, problem: KeypointProblem
) -> ObjectTrack:
    """The object track moved from the source world into the hand model's, frame by frame, as the
    retargeting sees it: relative to the wrist-anchored root, placed at the model's rest root."""
    w_pos, w_rot = src.wrist()
    anchored = w_pos + np.einsum("tij,tj->ti", w_rot, palm_shift)
    rot = np.einsum("ij,tkj->tik", problem.root_rot, w_rot)  # root_rot @ w_rot[t].T
    return objects.moved(rot, problem.root_pos - np.einsum("tij,tj->ti", rot, anchored))


def retarget_trajectory(
    source: SourceKeypoints | Mapping[str, np.ndarray] | np.ndarray,
    hand: RobotHand | str,
    config: RetargetConfig | None = None,
    *,
    names: Sequence[str] | None = None,
    wrist_pos: np.ndarray | None = None,
    wrist_rot: np.ndarray | None = None,
    include_root: bool | None = None,
    objects: ObjectTrack | None = None,
) -> RetargetResult:
    """Retarget source keypoint tracks to a hand, frame by frame, warm-started and smoothed.

    ``source``: a :class:`SourceKeypoints`, a dict landmark -> (T, 3), or an array
    (T, K, 3) with ``names`` (21 MediaPipe landmarks need none). ``wrist_pos``
    (T, 3) / ``wrist_rot`` (T, 3, 3) give the wrist pose; without it the wrist
    frame is fitted to the palm landmarks. ``include_root`` (default: whether a
    wrist pose was given) also solves the root joints (flying: from the wrist
    pose; arm: by IK), which then lead ``q``. ``objects`` (same frames and world as
    the source, which then needs its wrist pose) adds the object-clearance term of
    :mod:`manyhands.retarget.clearance`.
    """
    from manyhands.robots.registry import build_hand

    hand = build_hand(hand) if isinstance(hand, str) else hand
    config = (config or RetargetConfig(hand=hand.name)).resolve(hand)
    src = as_source(source, names, wrist_pos, wrist_rot)
    if include_root is None:
        include_root = src.has_wrist
    landmarks = tuple(lm for _, lm in config.keypoints)
    sites = tuple(s for s, _ in config.keypoints)
    if objects is not None and not src.has_wrist:
        raise UserError("object clearance needs the wrist pose (the object is placed relative to it)")
    if objects is not None and objects.n_frames != src.n_frames:
        raise UserError(f"the object track has {objects.n_frames} frames, the source {src.n_frames}")
    problem = position_problem(hand, config, objects)
    kin = problem.kin

    x_default = kin.default_free()
    # The source palm centre maps to the robot palm site plus the per-hand offset.
    anchor = problem.local_positions(x_default)[landmarks.index("palm")] + np.asarray(config.palm_offset)
    local = src.local()
    targets = palm_anchored_targets(local, landmarks, anchor, config.scale)
    n_frames = src.n_frames
    # Per frame: the keypoint rows, then the contact rows (the touched point where a fingertip touched).
    rows = contact_rows(config, objects)
    row_targets, row_weights = targets, np.tile(problem.weights, (n_frames, 1))
    n_contact_frames = 0
    if rows:
        w_pos, w_rot = src.wrist()
        anchored = w_pos + np.einsum("tij,tj->ti", w_rot, local["palm"] - anchor)
        touched = contact_targets(objects.contact_points[:, [f for _, f in rows]], anchored, w_rot)
        on = np.isfinite(touched).all(axis=2)  # (T, C)
        row_targets = np.concatenate([targets, np.where(on[..., None], touched, targets[:, [k for k, _ in rows]])],
                                     axis=1)
        row_weights[:, len(landmarks):] = np.where(on, config.contact.weight, 0.0)
        n_contact_frames = int(on.any(axis=1).sum())
    xs = np.empty((n_frames, kin.n_free))
    iterations = np.empty(n_frames, dtype=int)
    frame_ms = np.empty(n_frames)
    local_err = np.empty((n_frames, len(sites)))
    shift = np.zeros((n_frames, 3))  # root slack: the palm's shift off the wrist anchor, root frame
    required = np.full(n_frames, np.nan)
    if len(kin.obstacle_mocap):
        objects = _objects_in_rest_frame(objects, src, local["palm"] - anchor, problem)
        required = objects.required(config.object_clearance.margin)
    solver = config.solver
    limits = {"tol": solver.tol, "rtol": solver.rtol}
    damping = DAMPING_START  # carried from frame to frame (see KeypointProblem.solve)
    x_prev: np.ndarray | None = None
    rms_prev = np.inf
    for t in range(n_frames):
        start = time.perf_counter()
        frame_required = None
        if len(kin.obstacle_mocap):
            kin.set_obstacle_poses(objects.body_pos[t], objects.body_rot[t])
            frame_required = None if np.isnan(required[t]) else float(required[t])
        frame_targets, frame_weights = row_targets[t], row_weights[t]
        weight_sum = float(frame_weights.sum())
        if x_prev is None:
            sol = problem.solve_multistart(
                problem.cold_starts(), frame_targets, None, frame_weights, required=frame_required,
                damping=damping, max_iters=solver.cold_iters, **limits,
            )
        else:
            sol = problem.solve(
                x_prev, frame_targets, x_prev, frame_weights, required=frame_required, damping=damping,
                max_iters=solver.max_iters, **limits,
            )
            rms = np.sqrt(sol.cost / weight_sum)
            if rms > solver.rescue_error and rms > 1.5 * rms_prev:
                # The error jumped: the source did, and the warm start may sit in a poor basin
                # (see KeypointProblem.cold_starts); try the cold starts too, keep the best.
                rescue = problem.solve_multistart(
                    problem.cold_starts(), frame_targets, x_prev, frame_weights, required=frame_required,
                    damping=sol.damping, max_iters=solver.cold_iters, **limits,
                )
                if rescue.cost < sol.cost:
                    rescue.iterations += sol.iterations
                    sol = rescue
                else:
                    sol.damping = rescue.damping  # the damping carries on from the last solve, as it always has
        damping = sol.damping
        frame_ms[t] = 1e3 * (time.perf_counter() - start)
        xs[t], iterations[t] = sol.x, sol.iterations
        rms_prev = np.sqrt(sol.cost / weight_sum)
        local_err[t] = np.linalg.norm(sol.positions - targets[t], axis=1)
        shift[t] = sol.root
        x_prev = sol.x
    n_slide = len(kin.slide_names)
    q_fingers = kin.full(xs)[:, n_slide:]
    finger_names = kin.joint_names[n_slide:]

    info: dict = {"scale": config.scale}
    if n_slide:
        info["max_root_shift_mm"] = float(1e3 * np.abs(shift).max())
    if len(kin.obstacle_mocap):
        info["clearance_frames"] = int(np.isfinite(required).sum())
    if rows:
        info["contact_frames"] = n_contact_frames
    if not include_root:
        return RetargetResult(
            q_fingers, finger_names, local_err, landmarks, sites, iterations, frame_ms, config, False, info
        )

    w_pos, w_rot = src.wrist()
    palm_shift = local["palm"] - anchor
    anchored = w_pos + np.einsum("tij,tj->ti", w_rot, palm_shift)  # the root as the wrist puts it
    world_targets = anchored[:, None, :] + np.einsum("tij,tkj->tki", w_rot, targets)
    root_pos = anchored + np.einsum("tij,tj->ti", w_rot, shift)
    full = HandKinematics(hand, sites, include_root=True)
    n_root = len(hand.root_joints)
    if hand.mounting == "arm":
        ik = ArmIK(hand)
        home_pos, _ = ik.home_root_pose()
        arm_origin = config.root.arm_origin
        origin = home_pos - root_pos[0] if arm_origin is None else np.asarray(arm_origin)
        root_pos = root_pos + origin
        world_targets = world_targets + origin
        q_root = np.empty((n_frames, n_root))
        pose_err = np.empty(n_frames)
        x_full = ik.home.copy()
        for t in range(n_frames):
            x_full[n_root:] = xs[t]
            x_full, pose_err[t] = ik.track(x_full, root_pos[t], w_rot[t], max_iters=100 if t == 0 else 30)
            q_root[t] = x_full[:n_root]
        info.update(arm_origin=origin.tolist(), max_ik_error=float(pose_err.max()))
    else:
        q_root = flying_root_qpos(full, root_pos, w_rot)
    q = np.concatenate([q_root, q_fingers], axis=1)
    world_err = np.empty_like(local_err)
    for t in range(n_frames):
        world_err[t] = np.linalg.norm(full.positions(full.free(q[t])) - world_targets[t], axis=1)
    return RetargetResult(
        q, full.joint_names, world_err, landmarks, sites, iterations, frame_ms, config, True, info
    )

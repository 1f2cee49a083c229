"""Offline retargeting of a whole trajectory (the paper's translation step): frame by frame, warm-started.

The root: a flying hand's root follows the source wrist frame (every hand's root
body frame *is* the human wrist frame) shifted so that the robot's palm centre
plus ``config.palm_offset`` lands on the source palm centre, and the fingers are
solved in the root frame (:class:`~manyhands.retarget.problem.KeypointProblem`),
each frame warm-started from the previous one, with the previous frame's damping.

An arm-mounted hand whose root is solved (``include_root``) is one chain: its arm
joints are more joints of the same objective, in the arm base frame. The rows are
the keypoints (the same palm-anchored targets, placed at that root pose) and the
root pose itself, as four points of the root body (its origin and
:data:`WRIST_FRAME_LENGTH` along each axis, weighted ``config.root.arm_pose_weight``
each), the bounds are every joint's range, the smoothness term covers the arm
too. The first frame starts from ``root_start`` (the task's start pose; default
the arm's home key), so the whole trajectory stays on that arm configuration's
branch: a separate IK per frame could swap elbow or wrist branches, which joint
space interpolation (the action filter) turns into a swing of the whole arm.

Two optional terms: root slack (``config.root.slack``) adds the flying root's
three translations to x, within a box about the wrist-anchored position and with
a quadratic cost, for hands whose fingers cannot curl as far as a person's
(``config.root.rotation_slack`` adds its three Euler hinges, a bounded turn about
the wrist, for hands whose thumb sits differently from a person's);
object clearance (``config.clearance`` with an :class:`ObjectTrack`) penalizes
robot-object distances below what the operator's hand kept
(:mod:`manyhands.retarget.clearance`; with ``per_part``, each hand part keeps its operator
part's distance on every frame); and where the track carries the operator's
fingertip contacts, the contact term pulls each robot fingertip onto the point the
operator's touched (:mod:`manyhands.retarget.contacts`), as extra keypoint rows
with per-frame weights in the same objective. Table clearance
(``config.table_clearance``, with an :class:`ObjectTrack`, which carries the
table top) keeps every hand geom a margin above the table on every frame.
"""

from __future__ import annotations

import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from manyhands.errors import UserError
from manyhands.retarget.clearance import ObjectTrack, hand_geoms, lowest_points
from manyhands.retarget.config import RetargetConfig
from manyhands.retarget.contacts import contact_targets
from manyhands.retarget.keypoints import SourceKeypoints, as_source, palm_anchored_targets
from manyhands.retarget.kinematics import WRIST_FRAME_SITES, HandKinematics, wrist_frame_offsets
from manyhands.retarget.problem import DAMPING_START, KeypointProblem
from manyhands.retarget.roots import flying_root_qpos
from manyhands.robots.base import RobotHand

# An arm-mounted hand's root pose rows: its four frame points lie this far apart (m), so a
# rotation of 1 rad moves the axis points by about 0.1 m (ArmIK's 0.1 m per rad, as before).
WRIST_FRAME_LENGTH = 0.1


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


def position_problem(
    hand: RobotHand, config: RetargetConfig, objects: ObjectTrack | None = None, chain: bool = False
) -> KeypointProblem:
    """The offline problem: every config keypoint matched in position (root frame), the object kept clear of,
    and -- when the track has the operator's fingertip contacts -- one more row per fingertip for the
    contact term (weight 0 until a frame's contact sets it, see :mod:`manyhands.retarget.contacts`).

    ``chain`` (arm-mounted hands): the arm joints join x and the frame is the arm base's; four rows
    after the keypoints match the root pose (:data:`~manyhands.retarget.kinematics.WRIST_FRAME_SITES`)."""
    if chain and hand.mounting != "arm":
        raise UserError(f"hand {hand.name!r}: only an arm-mounted hand is retargeted as one chain")
    sites = tuple(s for s, _ in config.keypoints) + (WRIST_FRAME_SITES if chain else ())
    obstacles = None
    clearance = config.object_clearance
    if objects is not None and clearance.margin > 0:
        obstacles = (len(objects.bodies), objects.geoms, clearance.margin)
    # Root slack is refused for an arm (HandKinematics says so): its wrist pose weight gives the palm the room.
    kin = HandKinematics(hand, sites, include_root=chain, root_slack=config.root.slack, obstacles=obstacles,
                         frame_length=WRIST_FRAME_LENGTH if chain else 0.0,
                         rotation_slack=config.root.rotation_slack)
    k = len(config.keypoints)
    rows = contact_rows(config, objects)
    frame = [config.root.arm_pose_weight] * len(WRIST_FRAME_SITES) if chain else []
    weights = [config.weight_of(lm) for _, lm in config.keypoints] + frame + [0.0] * len(rows)
    task = list(range(k + len(frame))) + [kp for kp, _ in rows]
    table = config.table_clearance if objects is not None else None  # the track carries the table top
    return KeypointProblem(
        kin, task, [-1] * len(task), weights, config.solver.alpha, config.root.slack_weight, clearance.weight,
        rotation_slack_weight=config.root.rotation_slack_weight,
        table_weight=table.weight if table else 0.0, table_margin=table.margin if table else 0.0,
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
    root_start: np.ndarray | None = None,
) -> RetargetResult:
    """Retarget source keypoint tracks to a hand, frame by frame, warm-started and smoothed.

    ``source``: a :class:`SourceKeypoints`, a dict landmark -> (T, 3), or an array
    (T, K, 3) with ``names`` (21 MediaPipe landmarks need none). ``wrist_pos``
    (T, 3) / ``wrist_rot`` (T, 3, 3) give the wrist pose; without it the wrist
    frame is fitted to the palm landmarks. ``include_root`` (default: whether a
    wrist pose was given) also solves the root joints (flying: from the wrist
    pose; arm: as one chain with the fingers), which then lead ``q``. ``objects`` (same frames and world as
    the source, which then needs its wrist pose) adds the object-clearance term of
    :mod:`manyhands.retarget.clearance`. ``root_start``: an arm-mounted hand's arm
    joints the first frame starts from (default: the hand's home key).
    """
    from manyhands.robots.registry import build_hand

    hand = build_hand(hand) if isinstance(hand, str) else hand
    config = (config or RetargetConfig(hand=hand.name)).resolve(hand)
    src = as_source(source, names, wrist_pos, wrist_rot)
    if include_root is None:
        include_root = src.has_wrist
    chain = bool(include_root) and hand.mounting == "arm"
    landmarks = tuple(lm for _, lm in config.keypoints)
    sites = tuple(s for s, _ in config.keypoints)
    if objects is not None and not src.has_wrist:
        raise UserError("object clearance needs the wrist pose (the object is placed relative to it)")
    if objects is not None and objects.n_frames != src.n_frames:
        raise UserError(f"the object track has {objects.n_frames} frames, the source {src.n_frames}")
    problem = position_problem(hand, config, objects, chain=chain)
    kin = problem.kin
    k = len(sites)

    x_start = kin.default_free()
    if chain:
        x_start = _arm_start(kin, root_start)
        # The palm anchor in the root body's frame, with the fingers at rest.
        rest = np.where(kin.finger_mask, kin.default_free(), x_start)
        root_pos0, root_rot0 = _root_pose(kin, rest)
        palm_local = (kin.positions(rest)[landmarks.index("palm")] - root_pos0) @ root_rot0
    else:
        palm_local = problem.local_positions(x_start)[landmarks.index("palm")]
    # The source palm centre maps to the robot palm site plus the per-hand offset.
    anchor = palm_local + np.asarray(config.palm_offset)
    local = src.local()
    targets = palm_anchored_targets(local, landmarks, anchor, config.scale)
    n_frames = src.n_frames
    info: dict = {"scale": config.scale}
    rows = contact_rows(config, objects)
    if chain:
        w_pos, w_rot = src.wrist()
        root_pos = w_pos + np.einsum("tij,tj->ti", w_rot, local["palm"] - anchor)  # the root as the wrist puts it
        arm_origin = config.root.arm_origin
        origin = root_pos0 - root_pos[0] if arm_origin is None else np.asarray(arm_origin, dtype=float)
        root_pos = root_pos + origin
        info["arm_origin"] = origin.tolist()
        targets = root_pos[:, None, :] + np.einsum("tij,tkj->tki", w_rot, targets)  # arm base frame from here on
        frame_targets = root_pos[:, None, :] + np.einsum("tij,kj->tki", w_rot, wrist_frame_offsets(WRIST_FRAME_LENGTH))
        row_targets = np.concatenate([targets, frame_targets], axis=1)
        if objects is not None:
            objects = objects.moved(np.eye(3), origin)
    else:
        row_targets = targets
    # Per frame: the keypoint rows (and the root pose rows of a chain), then the contact rows (the touched
    # point, moved by the operator's press, where a fingertip touched).
    row_weights = np.tile(problem.weights, (n_frames, 1))
    n_contact_frames = 0
    if rows:
        picked = objects.contact_goals()[:, [f for _, f in rows]]
        if chain:
            touched = picked
        else:
            w_pos, w_rot = src.wrist()
            anchored = w_pos + np.einsum("tij,tj->ti", w_rot, local["palm"] - anchor)
            touched = contact_targets(picked, anchored, w_rot)
        on = np.isfinite(touched).all(axis=2)  # (T, C)
        row_targets = np.concatenate(
            [row_targets, np.where(on[..., None], touched, targets[:, [kp for kp, _ in rows]])], axis=1
        )
        row_weights[:, len(problem.weights) - len(rows):] = np.where(on, config.contact.weight, 0.0)
        n_contact_frames = int(on.any(axis=1).sum())
    xs = np.empty((n_frames, kin.n_free))
    iterations = np.empty(n_frames, dtype=int)
    frame_ms = np.empty(n_frames)
    site_err = np.empty((n_frames, len(kin.site_names)))
    shift = np.zeros((n_frames, 3))  # root slack: the palm's shift off the wrist anchor, root frame
    required = np.full(n_frames, np.nan)
    part_required = None  # (T, P): the per-part clearance, on every frame
    if (len(kin.obstacle_mocap) or problem.table_active) and not chain:
        objects = _objects_in_rest_frame(objects, src, local["palm"] - anchor, problem)
    if len(kin.obstacle_mocap):
        required = objects.required(config.object_clearance.margin)
        if config.object_clearance.per_part:
            part_required = objects.part_required(config.object_clearance.margin)
    sol, rms_prev = None, np.inf
    for t in range(n_frames):
        start = time.perf_counter()
        frame_required = None
        if len(kin.obstacle_mocap):
            kin.set_obstacle_poses(objects.body_pos[t], objects.body_rot[t])
            frame_required = None if np.isnan(required[t]) else float(required[t])
            if part_required is not None:
                frame_required = part_required[t]
        table = (objects.table_point[t], objects.table_normal[t]) if problem.table_active else None
        sol = _solve_frame(problem, config, row_targets[t], row_weights[t], sol, rms_prev, frame_required,
                           x_start if chain else None, table)
        rms_prev = np.sqrt(sol.cost / float(row_weights[t].sum()))
        frame_ms[t] = 1e3 * (time.perf_counter() - start)
        xs[t], iterations[t] = sol.x, sol.iterations
        site_err[t] = np.linalg.norm(sol.positions - row_targets[t, :len(kin.site_names)], axis=1)
        shift[t] = sol.root
    if kin.slide_names:
        info["max_root_shift_mm"] = float(1e3 * np.abs(shift).max())
    turn = np.broadcast_to(np.eye(3), (n_frames, 3, 3))  # rotation slack: the root's turn off the wrist, rest frame
    if kin.turn_names:
        turn = _root_turns(problem, xs)
        angle = np.arccos(np.clip((np.trace(turn, axis1=1, axis2=2) - 1.0) / 2.0, -1.0, 1.0))
        info["max_root_turn_deg"] = float(np.degrees(angle.max()))
    if problem.table_active:
        info["min_table_height_mm"] = _lowest_height(problem, xs, objects)
    if len(kin.obstacle_mocap):
        info["clearance_frames"] = n_frames if part_required is not None else int(np.isfinite(required).sum())
    if rows:
        info["contact_frames"] = n_contact_frames
    if chain:
        pos_err, rot_err = _root_pose_errors(kin, xs, root_pos, w_rot)
        info.update(max_wrist_error_mm=float(1e3 * pos_err.max(initial=0.0)),
                    max_wrist_error_deg=float(np.degrees(rot_err.max(initial=0.0))),
                    # 6D pose error as ArmIK measured it (m, 0.1 m per rad).
                    max_ik_error=float(np.sqrt(pos_err**2 + (WRIST_FRAME_LENGTH * rot_err) ** 2).max(initial=0.0)))
        return RetargetResult(
            kin.full(xs), kin.joint_names, site_err[:, :k], landmarks, sites, iterations, frame_ms, config, True,
            info,
        )
    local_err = site_err[:, :k]
    n_slack = kin.n_root_slack
    q_fingers = kin.full(xs)[:, n_slack:]
    finger_names = kin.joint_names[n_slack:]
    if not include_root:
        return RetargetResult(
            q_fingers, finger_names, local_err, landmarks, sites, iterations, frame_ms, config, False, info
        )

    w_pos, w_rot = src.wrist()
    palm_shift = local["palm"] - anchor
    anchored = w_pos + np.einsum("tij,tj->ti", w_rot, palm_shift)  # the root as the wrist puts it
    world_targets = anchored[:, None, :] + np.einsum("tij,tkj->tki", w_rot, targets)
    # The solved root pose in the rest frame (shift, turn), placed on the wrist's: what the root joints,
    # and so the actions and the replay, follow.
    root_pos = anchored + np.einsum("tij,tj->ti", w_rot, shift)
    full = HandKinematics(hand, sites, include_root=True)
    q_root = flying_root_qpos(full, root_pos, np.einsum("tij,tjk->tik", w_rot, turn))
    q = np.concatenate([q_root, q_fingers], axis=1)
    world_err = np.empty_like(local_err)
    for t in range(n_frames):
        world_err[t] = np.linalg.norm(full.positions(full.free(q[t])) - world_targets[t], axis=1)
    return RetargetResult(
        q, full.joint_names, world_err, landmarks, sites, iterations, frame_ms, config, True, info
    )


def _solve_frame(problem: KeypointProblem, config: RetargetConfig, targets: np.ndarray, weights: np.ndarray,
                 previous, rms_prev: float, required: float | np.ndarray | None, base: np.ndarray | None,
                 table: tuple[np.ndarray, np.ndarray] | None = None):
    """One frame: cold starts for the first, else warm-started from the previous frame's solution (cold
    starts too when the weighted RMS error jumped past ``rms_prev``, the previous frame's); ``base``: the
    non-finger joints the first frame's cold starts keep (an arm's); ``table``: the frame's table top."""
    solver = config.solver
    limits = {"tol": solver.tol, "rtol": solver.rtol, "table": table}
    weight_sum = float(weights.sum())
    if previous is None:
        return problem.solve_multistart(
            problem.cold_starts(base), targets, None, weights, required=required,
            damping=DAMPING_START, max_iters=solver.cold_iters, **limits,
        )
    x_prev = previous.x
    sol = problem.solve(
        x_prev, targets, x_prev, weights, required=required, damping=previous.damping,
        max_iters=solver.max_iters, **limits,
    )
    rms = np.sqrt(sol.cost / weight_sum)
    if rms > solver.rescue_error and rms > 1.5 * rms_prev:
        # The error jumped: the source did, and the warm start may sit in a poor basin
        # (see KeypointProblem.cold_starts); try the cold starts too (an arm's joints kept), keep the best.
        rescue = problem.solve_multistart(
            problem.cold_starts(x_prev if base is not None else None), targets, x_prev, weights,
            required=required, damping=sol.damping, max_iters=solver.cold_iters, **limits,
        )
        if rescue.cost < sol.cost:
            rescue.iterations += sol.iterations
            sol = rescue
        else:
            sol.damping = rescue.damping  # the damping carries on from the last solve, as it always has
    return sol


def _lowest_height(problem: KeypointProblem, xs: np.ndarray, objects: ObjectTrack) -> float:
    """The lowest any hand geom comes above the table top over the solved frames (mm; negative: into it)."""
    kin = problem.kin
    geoms = hand_geoms(kin.model, kin.hand)
    lowest = np.inf
    for t, x in enumerate(xs):
        kin.positions(x)
        low = lowest_points(kin.model, kin.data, geoms, objects.table_normal[t])
        lowest = min(lowest, float(((low - objects.table_point[t]) @ objects.table_normal[t]).min()))
    return 1e3 * lowest


def _root_turns(problem: KeypointProblem, xs: np.ndarray) -> np.ndarray:
    """Per frame, the root body's rotation (T, 3, 3) in its rest frame at the solved x (MuJoCo's kinematics)."""
    kin = problem.kin
    turns = np.empty((len(xs), 3, 3))
    for t, x in enumerate(xs):
        kin.positions(x)
        turns[t] = problem.root_rot.T @ kin.body_pose(kin.hand.root_body)[1]
    return turns


def _arm_start(kin: HandKinematics, root_start: np.ndarray | None) -> np.ndarray:
    """The free vector an arm-mounted chain starts from: ``root_start`` (or the home key) for the arm."""
    import mujoco

    m = kin.model
    key = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_KEY, "home")
    qpos = m.key_qpos[key] if key >= 0 else m.qpos0
    x = kin.clip(kin.free(qpos[kin.qpos_adr]))
    if root_start is not None:
        arm = np.asarray(root_start, dtype=float).reshape(-1)
        n_root = len(kin.hand.root_joints)
        if arm.shape != (n_root,) or not np.all(np.isfinite(arm)):
            raise UserError(f"root_start: expected {n_root} finite arm joint values, got {arm.tolist()}")
        x[:n_root] = kin.clip(np.r_[arm, x[n_root:]])[:n_root]
    return x


def _root_pose(kin: HandKinematics, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The root body's pose at free vector x (world of the hand model = the arm base frame)."""
    kin.positions(x)
    return kin.body_pose(kin.hand.root_body)


def _root_pose_errors(kin: HandKinematics, xs: np.ndarray, root_pos: np.ndarray, root_rot: np.ndarray):
    """Per frame, the root body's position error (m) and rotation error (rad) against the target poses."""
    pos_err, rot_err = np.empty(len(xs)), np.empty(len(xs))
    for t, x in enumerate(xs):
        pos, rot = _root_pose(kin, x)
        pos_err[t] = np.linalg.norm(pos - root_pos[t])
        rot_err[t] = np.arccos(np.clip((np.trace(root_rot[t].T @ rot) - 1.0) / 2.0, -1.0, 1.0))
    return pos_err, rot_err

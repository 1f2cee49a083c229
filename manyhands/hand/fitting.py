"""Fit the parametric hand to 3D landmarks: the operator's shape, then every frame's pose.

Landmarks are MediaPipe's 21 points in metres (world landmarks or depth-lifted
image landmarks) of a right hand; mirror a left hand with :func:`mirror_left`.

* :func:`fit_shape` uses only what does not depend on the pose: phalanx lengths
  and the rigid palm (wrist, thumb CMC and the four MCPs). The palm enters as
  point positions after rigid alignment rather than as distances: the knuckles
  are nearly coplanar, so their distances hardly change when one drops palmar,
  while their aligned positions change one for one.
* :func:`fit_pose` places the wrist by Kabsch alignment of the palm points, guesses
  every finger's angles from its bone directions, then runs a few damped
  Gauss-Newton steps over all fingers of all frames (compiled,
  :mod:`manyhands.hand.chain_solver`). Given the wrist the
  five fingers are independent, so each step solves (frames x 5) 9x9 systems
  with analytic Jacobians; joint limits are box constraints (active set plus
  projection). Twist and the sideways play of the hinge joints are barely
  observable from three points a finger, so a prior holds them near zero
  (``limits.PASSIVE_SIGMA``); a warm start and an optional motion prior carry a
  stream from frame to frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from manyhands.errors import UserError
from manyhands.hand.chain_solver import chain_landmarks, solve_chains
from manyhands.hand.limits import PASSIVE_SIGMA, POSE_LOWER, POSE_UPPER
from manyhands.hand.palm import PALM_LANDMARKS, kabsch, model_palm
from manyhands.hand.shape import N_SHAPE, SHAPE_BASIS, SHAPE_MEAN, HandShape, RestSkeleton, rest_skeleton
from manyhands.hand.skeleton import (
    BASE_LANDMARKS,
    FINGER_LANDMARKS,
    LANDMARK_NAMES,
    N_JOINTS,
    N_LANDMARKS,
    WRIST,
)

_FINGER_IDX = np.array(FINGER_LANDMARKS)  # (5, 4) landmark indices, base to tip

# Pose-invariant distances reported per bone: 15 phalanges, wrist to each base
# joint, and the 10 base-to-base pairs of the palm.
_PHALANGES = tuple((int(c[k]), int(c[k + 1])) for c in FINGER_LANDMARKS for k in range(3))
_PALM_PAIRS = tuple((WRIST, b) for b in BASE_LANDMARKS) + tuple(
    (BASE_LANDMARKS[i], BASE_LANDMARKS[j]) for i in range(5) for j in range(i + 1, 5)
)
BONES: tuple[tuple[int, int], ...] = _PHALANGES + _PALM_PAIRS
BONE_NAMES: tuple[str, ...] = tuple(f"{LANDMARK_NAMES[a]}-{LANDMARK_NAMES[b]}" for a, b in BONES)


def mirror_left(keypoints: np.ndarray) -> np.ndarray:
    """Mirror landmarks (..., 21, 3) in y, so a left hand fits the right-hand model (self-inverse)."""
    out = np.array(keypoints, dtype=float, copy=True)
    out[..., 1] *= -1.0
    return out


def _as_skeleton(shape: HandShape | RestSkeleton | np.ndarray) -> RestSkeleton:
    if isinstance(shape, RestSkeleton):
        return shape
    if isinstance(shape, HandShape):
        return shape.rest_skeleton()
    return rest_skeleton(np.asarray(shape, dtype=float))


def _bone_lengths(keypoints: np.ndarray, bones: tuple[tuple[int, int], ...]) -> np.ndarray:
    a, b = np.array(bones).T
    return np.linalg.norm(keypoints[..., b, :] - keypoints[..., a, :], axis=-1)


def _weighted_median(values: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """Per-column weighted median of values (T, F) with weights (T,)."""
    order = np.argsort(values, axis=0)
    cum = np.cumsum(weights[order], axis=0)
    idx = np.argmax(cum >= 0.5 * cum[-1], axis=0)
    cols = np.arange(values.shape[1])
    return values[order[idx, cols], cols]


# ---------------------------------------------------------------------------- shape


@dataclass(frozen=True)
class ShapeFit:
    """Result of :func:`fit_shape`."""

    shape: HandShape
    bone_residuals: np.ndarray  # (len(BONES),) fitted minus measured distance, metres
    frames_used: int  # finite, positively weighted inlier frames
    inliers: np.ndarray  # (T,) bool: frames that entered the estimate

    @property
    def max_bone_residual(self) -> float:
        """Largest absolute per-bone residual, metres."""
        return float(np.max(np.abs(self.bone_residuals)))


# Linear map betas -> observed features: 15 phalanx lengths, then the 18 palm
# coordinates (wrist at the origin, then the five base offsets).
_FEATURE_MEAN = np.concatenate([SHAPE_MEAN[15:], np.zeros(3), SHAPE_MEAN[:15]])
_FEATURE_BASIS = np.vstack([SHAPE_BASIS[15:], np.zeros((3, N_SHAPE)), SHAPE_BASIS[:15]])


def fit_shape(
    keypoints: np.ndarray,
    weights: np.ndarray | None = None,
    *,
    noise_std: float = 0.0,
    prior_weight: float = 1.0,
    outlier_z: float = 6.0,
    huber_z: float = 3.0,
    min_sigma: float = 5e-5,
    iterations: int = 30,
) -> ShapeFit:
    """Estimate the operator's shape from landmark frames (T, 21, 3) of any poses.

    Returns a :class:`ShapeFit`: the shape, per-bone residuals (``BONE_NAMES``
    order) and which frames were used. Frames with NaN or zero weight are ignored. A frame is an outlier when any
    feature (phalanx length, aligned palm coordinate) lies more than ``outlier_z``
    robust standard deviations from the per-feature weighted median; the rest are
    averaged with ``weights``. The betas then minimise a Huber loss (threshold
    ``huber_z`` standard errors) on the features plus ``prior_weight * |betas|^2``,
    the N(0, I) population prior. ``noise_std`` (per coordinate, metres) removes the
    upward bias that landmark noise gives mean lengths.
    """
    kp = np.asarray(keypoints, dtype=float)
    if kp.ndim == 2:
        kp = kp[None]
    if kp.ndim != 3 or kp.shape[1:] != (N_LANDMARKS, 3):
        raise UserError(f"keypoints must be (T, 21, 3), got {np.shape(keypoints)}")
    n_frames = kp.shape[0]
    w = np.ones(n_frames) if weights is None else np.asarray(weights, dtype=float).reshape(-1)
    if w.shape != (n_frames,):
        raise UserError(f"weights must be ({n_frames},), got {np.shape(weights)}")
    usable = np.all(np.isfinite(kp), axis=(1, 2)) & np.isfinite(w) & (w > 0)
    if not np.any(usable):
        raise UserError("fit_shape needs at least one finite, positively weighted frame")
    idx = np.flatnonzero(usable)
    kp_u, w_u = kp[idx], w[idx]

    # Per-frame features; palms brought into the mean model's wrist frame.
    ref_palm = model_palm(rest_skeleton(np.zeros(N_SHAPE)))
    rot, trans = kabsch(ref_palm, kp_u[:, PALM_LANDMARKS])
    palm = np.einsum("nki,nij->nkj", kp_u[:, PALM_LANDMARKS] - trans[:, None, :], rot)
    lengths = _bone_lengths(kp_u, _PHALANGES)
    features = np.concatenate([lengths, palm.reshape(len(idx), -1)], axis=1)

    # Robust frame rejection: median and MAD per feature, with a 1 mm floor so that
    # clean synthetic data (MAD 0) does not reject every frame that is not the median.
    med = _weighted_median(features, w_u)
    mad = _weighted_median(np.abs(features - med), w_u)
    scale = np.maximum(1.4826 * mad, 1e-3)
    inlier_u = np.max(np.abs(features - med) / scale, axis=1) <= outlier_z
    if not np.any(inlier_u):  # everything disagrees: keep the most central frame
        inlier_u[np.argmin(np.max(np.abs(features - med) / scale, axis=1))] = True
    fi, wi = features[inlier_u], w_u[inlier_u] / w_u[inlier_u].sum()
    mean = wi @ fi
    # Noise inflates lengths: E|d + n|^2 = |d|^2 + 6 noise^2 for two noisy end points.
    sq = wi @ fi[:, :15] ** 2 - 6.0 * noise_std**2
    mean[:15] = np.sqrt(np.maximum(sq, (0.5 * mean[:15]) ** 2))
    n_eff = 1.0 / np.sum(wi**2)
    std = np.sqrt(np.maximum(wi @ (fi - mean) ** 2, 0.0))
    sigma = np.maximum(std / np.sqrt(n_eff), min_sigma)

    betas = _solve_betas(mean, sigma, prior_weight, huber_z, iterations)
    shape = HandShape(betas)
    fitted = _features_of(shape.rest_skeleton())
    residuals = np.concatenate(
        [fitted[:15] - mean[:15], _palm_distances(fitted[15:]) - _palm_distances(mean[15:])]
    )

    inliers = np.zeros(n_frames, dtype=bool)
    inliers[idx[inlier_u]] = True
    return ShapeFit(shape=shape, bone_residuals=residuals, frames_used=int(inliers.sum()), inliers=inliers)


def _features_of(skeleton: RestSkeleton) -> np.ndarray:
    return np.concatenate([skeleton.segment_lengths.ravel(), model_palm(skeleton).ravel()])


def _align_palm_features(observed: np.ndarray, model: np.ndarray) -> np.ndarray:
    """Observed features with their palm rigidly moved onto the model's palm."""
    obs_palm, ref_palm = observed[15:].reshape(6, 3), model[15:].reshape(6, 3)
    rot, trans = kabsch(obs_palm, ref_palm[None])
    out = observed.copy()
    out[15:] = (obs_palm @ rot[0].T + trans[0]).ravel()
    return out


# Palm pairs of BONES as rows of the (6, 3) palm points.
_PALM_PAIR_ROWS = np.array([[PALM_LANDMARKS.index(a), PALM_LANDMARKS.index(b)] for a, b in _PALM_PAIRS])


def _palm_distances(palm: np.ndarray) -> np.ndarray:
    """Distances of the palm pairs of BONES from flat palm coordinates (18,)."""
    points = palm.reshape(6, 3)
    return np.linalg.norm(points[_PALM_PAIR_ROWS[:, 1]] - points[_PALM_PAIR_ROWS[:, 0]], axis=1)


def _solve_betas(
    target: np.ndarray, sigma: np.ndarray, prior_weight: float, huber_z: float, iterations: int
) -> np.ndarray:
    """IRLS for the betas: linear in the features, re-aligning the observed palm each pass."""
    betas = np.zeros(N_SHAPE)
    a = _FEATURE_BASIS / sigma[:, None]
    prior = prior_weight * np.eye(N_SHAPE)
    for _ in range(iterations):
        model = _FEATURE_MEAN + _FEATURE_BASIS @ betas
        y = (_align_palm_features(target, model) - _FEATURE_MEAN) / sigma
        z = np.abs(a @ betas - y)
        robust = np.minimum(1.0, huber_z / np.maximum(z, 1e-12))
        aw = a * robust[:, None]
        new = np.linalg.solve(aw.T @ a + prior, aw.T @ y)
        if np.max(np.abs(new - betas)) < 1e-9:
            betas = new
            break
        betas = new
    return betas


# ----------------------------------------------------------------------------- pose


@dataclass(frozen=True)
class PoseFit:
    """Result of :func:`fit_pose`; leading dimension T (absent for a single frame)."""

    pose: np.ndarray  # (T, 15, 3) joint angles, radians, within the limits
    wrist_pos: np.ndarray  # (T, 3) wrist landmark / wrist frame origin, metres
    wrist_rot: np.ndarray  # (T, 3, 3) wrist frame in the landmarks' frame
    keypoints: np.ndarray  # (T, 21, 3) landmarks of the fitted hand
    residual_mean: np.ndarray  # (T,) mean landmark distance fitted-observed, metres
    residual_max: np.ndarray  # (T,) largest landmark distance, metres
    valid: np.ndarray  # (T,) False where the input frame had NaN landmarks


# Per-finger bounds (5, 9) in (joint, dof) order.
_LOWER = POSE_LOWER.reshape(5, 9)
_UPPER = POSE_UPPER.reshape(5, 9)
# The thumb's CMC twist (its pronation in opposition) spans 70 degrees and a
# nearly straight thumb leaves it ambiguous: besides the twist-free guess the
# thumb also starts from these twists and keeps the best local optimum.
_THUMB_TWIST_STARTS = (-0.4, 0.4)


def _rotation_table() -> np.ndarray:
    """(27, 9) map from products u_abd[p] u_flex[q] u_twist[r], u = (1, cos, sin), to Rz Ry Rx."""
    table = np.zeros((3, 3, 3, 3, 3))
    # Each elementary rotation as coefficients of (1, cos, sin) per entry.
    rz, ry, rx = np.zeros((3, 3, 3)), np.zeros((3, 3, 3)), np.zeros((3, 3, 3))
    rz[0, 2, 2] = rz[1, 0, 0] = rz[1, 1, 1] = 1.0
    rz[2, 1, 0], rz[2, 0, 1] = 1.0, -1.0
    ry[0, 1, 1] = ry[1, 0, 0] = ry[1, 2, 2] = 1.0
    ry[2, 0, 2], ry[2, 2, 0] = 1.0, -1.0
    rx[0, 0, 0] = rx[1, 1, 1] = rx[1, 2, 2] = 1.0
    rx[2, 2, 1], rx[2, 1, 2] = 1.0, -1.0
    for p in range(3):
        for q in range(3):
            for r in range(3):
                table[p, q, r] = rz[p] @ ry[q] @ rx[r]
    return table.reshape(27, 9)


_ROTATION_TABLE = _rotation_table()
_UNIT_SCALE = np.array([0.0, 1.0, 1.0])
_UNIT_PHASE = np.array([0.0, 0.0, 0.5 * np.pi])


def _local_rotations(x: np.ndarray) -> np.ndarray:
    """Rz(abd) Ry(flex) Rx(twist) for angles (..., 3): (..., 3, 3).

    Every entry is a sum of products of (1, cos, sin) of the three angles, so one
    small matrix product does it: few numpy calls for a single frame, BLAS for many.
    """
    u = np.cos(x[..., None] * _UNIT_SCALE - _UNIT_PHASE)  # (..., 3 angles, (1, cos, sin))
    products = u[..., 0, :, None, None] * u[..., 1, None, :, None] * u[..., 2, None, None, :]
    return (products.reshape(x.shape[:-1] + (27,)) @ _ROTATION_TABLE).reshape(x.shape + (3,))


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Cross product over the last axis (np.cross costs more on small arrays)."""
    out = np.empty(np.broadcast_shapes(a.shape, b.shape))
    out[..., 0] = a[..., 1] * b[..., 2] - a[..., 2] * b[..., 1]
    out[..., 1] = a[..., 2] * b[..., 0] - a[..., 0] * b[..., 2]
    out[..., 2] = a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]
    return out


def _dense(a, shape: tuple[int, ...] | None = None) -> np.ndarray:
    """``a`` (broadcast to ``shape``) as writable C-ordered float64: the compiled kernels then see one signature."""
    return np.require(a if shape is None else np.broadcast_to(a, shape), dtype=float, requirements=("C", "W"))


class _Chains:
    """Finger chains of one skeleton, evaluated in the wrist frame.

    A chain is one finger with one starting guess; ``fingers`` maps chains to
    fingers, so several starts of a finger are fitted side by side.
    """

    def __init__(self, skeleton: RestSkeleton, fingers: np.ndarray, prior: np.ndarray) -> None:
        self.fingers = np.asarray(fingers)
        self.base_offsets = _dense(skeleton.base_offsets[self.fingers])  # (C, 3)
        self.base_rotations = _dense(skeleton.base_rotations[self.fingers])  # (C, 3, 3)
        self.lengths = _dense(skeleton.segment_lengths[self.fingers])  # (C, 3)
        self.lower = _dense(_LOWER[self.fingers])  # (C, 9)
        self.upper = _dense(_UPPER[self.fingers])
        self.prior = prior[self.fingers]  # (C, 9), or (N, C, 9) per frame: quadratic weights
        self.center: np.ndarray | float = 0.0  # where the prior pulls, (N, C, 9) or 0

    def evaluate(self, x: np.ndarray) -> np.ndarray:
        """Angles (N, C, 9) -> landmarks (N, C, 4, 3), the base joint's first."""
        return chain_landmarks(_dense(x), self.base_offsets, self.base_rotations, self.lengths)

    def cost(self, x: np.ndarray, positions: np.ndarray, targets: np.ndarray) -> np.ndarray:
        """Squared landmark error plus the prior, (N, C), in metres squared."""
        r = (positions[:, :, 1:] - targets).reshape(x.shape)
        dx = x - self.center
        return np.einsum("ncr,ncr->nc", r, r) + np.sum(self.prior * dx * dx, axis=-1)


def _initial_guess(local: np.ndarray, chains: _Chains, base_twist: np.ndarray) -> np.ndarray:
    """Angles (N, C, 9) from the observed bone directions in the wrist frame.

    Each joint's abduction comes from its bone's direction, except where the
    finger bends at the next joint: there the bend plane fixes the flexion axis,
    which stays well defined when the bone itself points along the gimbal axis.
    Twists are zero but at the base joints, which get ``base_twist`` (C,) (and
    then take their abduction from the bone direction alone).
    """
    n, c = local.shape[0], chains.fingers.size
    pts = local[:, _FINGER_IDX[chains.fingers]]  # (N, C, 4, 3)
    pts[:, :, 0] = chains.base_offsets  # the chain starts at the model's base joint
    bones = pts[:, :, 1:] - pts[:, :, :3]
    bones /= np.maximum(np.sqrt(np.einsum("...i,...i->...", bones, bones)), 1e-12)[..., None]
    normals = _cross(bones[:, :, :2], bones[:, :, 1:])  # bend at joints 1, 2
    bends = np.sqrt(np.einsum("...i,...i->...", normals, normals))  # (N, C, 2)
    # bone k and, for k < 2, the bend normal at joint k + 1, read in joint k's parent frame
    vectors = np.concatenate([bones, normals], axis=2)[:, :, [0, 3, 1, 4, 2]]
    x = np.zeros((n, c, 3, 3))
    x[:, :, 0, 2] = base_twist
    lower, upper = chains.lower.reshape(c, 3, 3), chains.upper.reshape(c, 3, 3)
    mid_abd = 0.5 * (lower[..., 0] + upper[..., 0])  # (C, 3)
    # A joint that flexes to a right angle and beyond (finger MCP, PIP) whose bone
    # points backwards and palmar has cos(flex) < 0 in Rz(abd) Ry(flex) e_x = d:
    # its abduction reads reversed. (The thumb CMC's abduction passes 90 degrees.)
    reaches_back = upper[..., 1] >= 0.5 * np.pi - 1e-6
    frame = np.broadcast_to(chains.base_rotations, (n, c, 3, 3))
    for k in range(3):
        seen = np.einsum("ncji,ncvj->ncvi", frame, vectors[:, :, 2 * k : 2 * k + 2])
        d = seen[:, :, 0]
        sign = np.where((d[..., 0] < 0) & (d[..., 2] < 0) & reaches_back[:, k], -1.0, 1.0)
        forward = np.hypot(d[..., 0], d[..., 1])
        abd = np.arctan2(sign * d[..., 1], sign * d[..., 0])
        flex = np.arctan2(-d[..., 2], sign * forward)
        if k < 2:
            # Untwisted, the next joint's flexion axis (-sin abd, cos abd, 0) is
            # the bend normal; a hyperextended next joint flips the normal, so
            # keep the half turn nearer the middle of the abduction range.
            normal = seen[:, :, 1]
            plane_abd = np.arctan2(-normal[..., 0], normal[..., 1])
            off = (plane_abd - mid_abd[:, k] + np.pi) % (2.0 * np.pi) - np.pi
            plane_abd -= np.where(np.abs(off) > 0.5 * np.pi, np.pi * np.sign(off), 0.0)
            plane_flex = np.arctan2(-d[..., 2], d[..., 0] * np.cos(plane_abd) + d[..., 1] * np.sin(plane_abd))
            use_plane = (bends[:, :, k] > 0.3) & (forward < bends[:, :, k])
            if k == 0:
                use_plane &= base_twist == 0.0
            abd = np.where(use_plane, plane_abd, abd)
            flex = np.where(use_plane, plane_flex, flex)
        x[:, :, k, 0] = np.minimum(np.maximum(abd, lower[:, k, 0]), upper[:, k, 0])
        x[:, :, k, 1] = np.minimum(np.maximum(flex, lower[:, k, 1]), upper[:, k, 1])
        frame = frame @ _local_rotations(x[:, :, k])
    return x.reshape(n, c, 9)


def _prior_weights(keypoint_sigma: float, prior_scale: float) -> np.ndarray:
    """Quadratic prior weights (5, 9), metres squared per radian squared.

    Passive DoFs are N(0, (prior_scale PASSIVE_SIGMA)^2) against ``keypoint_sigma``
    of landmark noise; the others get a vanishing weight that only keeps every
    normal matrix positive definite.
    """
    if prior_scale <= 0:
        raise UserError(f"prior_scale must be positive, got {prior_scale}")
    w = 1.0 / (prior_scale * PASSIVE_SIGMA) ** 2 + 1e-6  # inf sigma: active DoF, weight ~0
    return (w * keypoint_sigma**2).reshape(5, 9)


def _lm(
    x: np.ndarray, targets: np.ndarray, chains: _Chains, iterations: int, rtol: float = 1e-2
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Damped Gauss-Newton with box limits on every chain of every frame (:mod:`.chain_solver`).

    ``x`` (N, C, 9) start, ``targets`` (N, C, 3, 3) landmarks after each base joint.
    Returns the angles, their landmarks (N, C, 4, 3) and costs (N, C).
    """
    n, c = x.shape[:2]
    return solve_chains(
        _dense(x), _dense(targets), chains.base_offsets, chains.base_rotations, chains.lengths, chains.lower,
        chains.upper, _dense(chains.prior, (n, c, 9)), _dense(chains.center, (n, c, 9)), int(iterations),
        float(rtol),
    )


def fit_pose(
    keypoints: np.ndarray,
    shape: HandShape | RestSkeleton | np.ndarray,
    *,
    init: np.ndarray | None = None,
    iterations: int = 8,
    keypoint_sigma: float = 0.005,
    prior_scale: float = 2.0,
    init_sigma: float | None = None,
) -> PoseFit:
    """Per-frame wrist pose and joint angles of landmarks (T, 21, 3) (or one frame (21, 3)).

    ``shape`` is a :class:`HandShape`, a :class:`RestSkeleton` or betas.
    ``keypoint_sigma`` (metres) is the landmark noise the fit assumes; the prior
    weighs against it: passive DoFs (twists, hinge joints' sideways play) are
    N(0, (``prior_scale`` PASSIVE_SIGMA)^2), so they move only where the landmarks
    demand it and stay put where the landmarks cannot tell. Tell the fit about
    clean data (a small ``keypoint_sigma``) and it reproduces twisted poses too.

    ``init`` (15, 3) or (T, 15, 3), e.g. the previous frame's pose, is a warm
    start: a finger keeps it where it fits (within 3 ``keypoint_sigma`` RMS),
    else starts from the better of it and the direct guess. With ``init_sigma``
    (radians) the pose is also pulled towards ``init``, a random-walk motion
    prior that steadies a noisy stream. Without ``init`` every frame starts from
    the direct guess (and the thumb from two more twists) independently.

    Frames with NaN landmarks come back NaN with ``valid`` False.
    """
    kp = np.asarray(keypoints, dtype=float)
    single = kp.ndim == 2
    if single:
        kp = kp[None]
    if kp.ndim != 3 or kp.shape[1:] != (N_LANDMARKS, 3):
        raise UserError(f"keypoints must be (T, 21, 3) or (21, 3), got {np.shape(keypoints)}")
    if keypoint_sigma <= 0 or (init_sigma is not None and init_sigma <= 0):
        raise UserError("keypoint_sigma and init_sigma must be positive")
    skeleton = _as_skeleton(shape)
    n_frames = kp.shape[0]
    warm = None if init is None else _warm_start(init, n_frames)
    valid = np.all(np.isfinite(kp), axis=(1, 2))
    pose = np.full((n_frames, N_JOINTS, 3), np.nan)
    wrist_pos = np.full((n_frames, 3), np.nan)
    wrist_rot = np.full((n_frames, 3, 3), np.nan)
    fitted = np.full((n_frames, N_LANDMARKS, 3), np.nan)
    res_mean = np.full(n_frames, np.nan)
    res_max = np.full(n_frames, np.nan)

    idx = np.flatnonzero(valid)
    if idx.size:
        obs = kp[idx]
        n = idx.size
        rot, trans = kabsch(model_palm(skeleton), obs[:, PALM_LANDMARKS])
        local = np.einsum("nki,nij->nkj", obs - trans[:, None, :], rot)  # wrist frame
        prior = _prior_weights(keypoint_sigma, prior_scale)

        # Starts. Cold: the direct guess for every finger plus the thumb's extra
        # twists, all fitted side by side. Warm: per finger the warm start or the
        # direct guess, whichever fits better as it stands; the warm start carries
        # the previous frame's branch, so the fit does not hop between optima.
        if warm is None:
            fingers = np.array([0, 1, 2, 3, 4] + [0] * len(_THUMB_TWIST_STARTS))
            chains = _Chains(skeleton, fingers, prior)
            x0 = _initial_guess(local, chains, np.array([0.0] * 5 + list(_THUMB_TWIST_STARTS)))
        else:
            chains = _Chains(skeleton, np.arange(5), prior)
            w0 = warm[idx].reshape(n, 5, 9)
            usable = np.all(np.isfinite(w0), axis=-1)
            w0 = np.minimum(np.maximum(np.where(usable[..., None], w0, 0.0), chains.lower), chains.upper)
            if init_sigma is not None:
                # A random-walk motion prior: N(init, init_sigma^2) beside N(0, prior).
                motion = np.where(usable[..., None], (keypoint_sigma / init_sigma) ** 2, 0.0)
                chains.prior = prior + motion
                chains.center = motion * w0 / chains.prior
            x0 = _warm_or_guess(w0, usable, local, chains, 3.0 * keypoint_sigma)
        x0 = np.clip(x0, chains.lower, chains.upper)
        targets = local[:, _FINGER_IDX[chains.fingers, 1:]]  # (N, C, 3, 3)
        x, positions, cost = _lm(x0, targets, chains, iterations)
        best = _best_chains(chains.fingers, cost)  # (N, 5) chain of each finger
        rows = np.arange(n)[:, None]
        x, positions = x[rows, best], positions[rows, best]

        local_fit = np.empty((n, N_LANDMARKS, 3))
        local_fit[:, WRIST] = 0.0
        local_fit[:, _FINGER_IDX] = positions
        world = np.einsum("nij,nkj->nki", rot, local_fit) + trans[:, None, :]
        err = np.linalg.norm(world - obs, axis=-1)
        pose[idx] = x.reshape(n, N_JOINTS, 3)
        wrist_pos[idx] = trans
        wrist_rot[idx] = rot
        fitted[idx] = world
        res_mean[idx] = err.mean(axis=1)
        res_max[idx] = err.max(axis=1)

    out = PoseFit(pose, wrist_pos, wrist_rot, fitted, res_mean, res_max, valid)
    if single:
        out = PoseFit(*(getattr(out, f)[0] for f in out.__dataclass_fields__))
    return out


def _warm_start(init: np.ndarray, n_frames: int) -> np.ndarray:
    """The ``init`` argument as (T, 15, 3)."""
    init = np.asarray(init, dtype=float)
    if init.shape == (N_JOINTS, 3):
        return np.broadcast_to(init, (n_frames, N_JOINTS, 3))
    if init.shape != (n_frames, N_JOINTS, 3):
        raise UserError(f"init must be (15, 3) or ({n_frames}, 15, 3), got {init.shape}")
    return init


def _best_chains(fingers: np.ndarray, cost: np.ndarray) -> np.ndarray:
    """Per frame and finger, the index of its cheapest chain: (N, 5)."""
    # Later chains win only when strictly cheaper, so ties keep the direct guess
    # order; a large value masks chains of other fingers.
    masked = np.where(fingers[None, None, :] == np.arange(5)[None, :, None], cost[:, None, :], np.inf)
    return np.argmin(masked, axis=-1)


def _warm_or_guess(
    warm: np.ndarray, usable: np.ndarray, local: np.ndarray, chains: _Chains, good_rms: float
) -> np.ndarray:
    """Per frame and finger, the warm start where it fits, else the better of it and the guess.

    A usable warm start whose landmarks lie within ``good_rms`` (metres, RMS) of the
    observation is kept without computing the direct guess (the common case in a
    live stream, and the costlier half of a cold start).
    """
    targets = local[:, _FINGER_IDX[chains.fingers, 1:]]
    positions = chains.evaluate(warm)
    r = positions[:, :, 1:] - targets
    if np.all(usable & (np.einsum("ncmi,ncmi->nc", r, r) <= 3.0 * good_rms**2)):
        return warm
    guess = _initial_guess(local, chains, np.zeros(chains.fingers.size))
    cost_guess = chains.cost(guess, chains.evaluate(guess), targets)
    keep = usable & (chains.cost(warm, positions, targets) <= cost_guess)
    return np.where(keep[..., None], warm, guess)


__all__ = [
    "BONES",
    "BONE_NAMES",
    "PALM_LANDMARKS",
    "PoseFit",
    "ShapeFit",
    "fit_pose",
    "fit_shape",
    "mirror_left",
]

"""Keypoint retargeting (the paper's Sec. "Hand Pose Retargeting"): one bounded least-squares problem a frame.

Per frame t the robot's free finger joints x (coupled joints follow, q = E x + c) solve

    min_x  sum_i w_i || A_i f^R(q) - t_i ||^2  +  alpha || q_t - q_{t-1} ||^2,   lower <= x <= upper,

where ``A_i f^R`` is a robot keypoint (or a difference of two, for vector costs)
and ``t_i`` the matching scaled source keypoint; in the paper's offline setting
``t_i = palm^R + s (f_i^C - palm^C)``, the customized hand's keypoints about its
palm, scaled by the per-hand ``s``. The smoothness term is in the objective *and*
its gradient (the paper's public code had it in the gradient only, so its line
search judged steps on a different function than it descended); with E it reads
``alpha (x - x_prev)^T E^T E (x - x_prev)``, i.e. it penalizes every joint,
coupled ones included, as the paper's ``q^R`` does.

Solver: projected Levenberg-Marquardt (bounded Gauss-Newton). The cost is a sum
of squares of smooth residuals with an exact (MuJoCo) Jacobian, so Gauss-Newton
converges in a few steps where the residual is small -- and a warm start from the
previous frame makes it small: 2-6 iterations a frame, each one forward
kinematics plus one Jacobian, a few tens of microseconds for a 16-DoF hand.
Bounds are handled the way they bind in practice (a finger flat at its stop, a
fist at the other): joints at a bound whose gradient pushes outward are frozen
(active set), the step is solved over the rest, and the result is projected onto
the box; a trial that does not lower the cost is rejected and the damping raised.
A quasi-Newton method (SLSQP / L-BFGS-B, as the paper's code via NLopt) needs tens
of cost evaluations a frame for the same accuracy, and finite differences are
never used.

The root: a flying hand's root follows the source wrist frame (every hand's root
body frame *is* the human wrist frame) shifted so the robot's palm centre lands
plus ``config.palm_offset`` lands on the source palm centre; an arm-mounted hand gets
that root pose through damped least-squares IK of its 6 arm joints, warm-started
frame to frame. The fingers are then solved in the root frame.

Two optional terms (offline): root slack (``config.root_slack``) adds the flying
root's three translations to x, within a box about the wrist-anchored position and
with a quadratic cost, for hands whose fingers cannot curl as far as a person's;
object clearance (``config.clearance`` with an :class:`ObjectTrack`) penalizes
robot-object distances below what the operator's hand kept
(:mod:`manyhands.retarget.clearance`).
"""

from __future__ import annotations

import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import mujoco
import numpy as np
from scipy.linalg.lapack import dposv

from manyhands.errors import UserError
from manyhands.hand.fitting import PALM_LANDMARKS, _kabsch, _model_palm
from manyhands.hand.shape import HandShape
from manyhands.hand.skeleton import BASE_LANDMARKS, LANDMARK_NAMES, N_LANDMARKS
from manyhands.retarget.clearance import ObjectTrack
from manyhands.retarget.config import RetargetConfig
from manyhands.retarget.kinematics import HandKinematics
from manyhands.robots.base import RobotHand
from manyhands.robots.customized import PALM_HALF_THICKNESS

_LAMBDA0 = 1e-3  # largest starting Levenberg damping (m^2/rad^2; Hessian diagonals are ~1e-3-1e-1)
_LAMBDA_MIN = 1e-7
_LAMBDA_START = 1e-4
_MAX_TRIALS = 8  # damping raises (x10 each) before a frame gives up improving
_BOUND_EPS = 1e-10


def _spd_solve(matrix: np.ndarray, rhs: np.ndarray) -> np.ndarray:
    """Solve a symmetric positive definite system by Cholesky (LAPACK dposv: 4x less overhead than np.linalg)."""
    _, solution, info = dposv(matrix, rhs)
    if info != 0:  # not positive definite after all (should not happen for lam > 0): fall back
        return np.linalg.lstsq(matrix, rhs, rcond=None)[0]
    return solution


def _bounded_step(
    system: np.ndarray, grad: np.ndarray, x: np.ndarray, lo: np.ndarray, hi: np.ndarray, blocked: np.ndarray
) -> np.ndarray:
    """Newton step of ``system step = -grad`` with blocked joints held and the bounds respected.

    Joints the free step would carry past a bound are pinned at that bound and the
    rest re-solved with the pinned moves accounted for (a few rounds at most), so
    the step stays a descent step of the quadratic model instead of being clipped
    after the fact -- clipping a Gauss-Newton step can raise the cost and forces
    the damping up, costing rejected trials.
    """
    if not blocked.any():
        step = _spd_solve(system, -grad)
        if np.all(x + step <= hi) and np.all(x + step >= lo):
            return step
    step = np.zeros_like(x)
    fixed = blocked.copy()
    for _ in range(4):
        free = ~fixed
        if not free.any():
            break
        idx = np.flatnonzero(free)
        pinned = np.flatnonzero(fixed)
        rhs = -grad[idx] - system[idx[:, None], pinned] @ step[pinned]
        step[idx] = _spd_solve(system[idx[:, None], idx], rhs)
        new = x[idx] + step[idx]
        over, under = new > hi[idx], new < lo[idx]
        if not (over.any() or under.any()):
            break
        step[idx[over]] = hi[idx[over]] - x[idx[over]]
        step[idx[under]] = lo[idx[under]] - x[idx[under]]
        fixed[idx[over | under]] = True
    return step


@dataclass
class FrameSolution:
    """One frame's solution."""

    x: np.ndarray  # free joints at the optimum
    cost: float  # objective value there
    iterations: int  # Gauss-Newton iterations taken
    positions: np.ndarray  # (K, 3) robot keypoints in the root frame at x


class KeypointProblem:
    """The per-frame objective over a hand's free finger joints: residual rows plus the smoothness term.

    Each residual row i is ``f[task_i] - f[origin_i] - target_i`` (origin -1: no
    origin, the row matches a position), with the robot keypoints ``f`` in the
    root frame. Weights may change per frame (a pinch term does).
    """

    def __init__(
        self,
        kin: HandKinematics,
        task: Sequence[int],
        origin: Sequence[int],
        weights: Sequence[float],
        alpha: float,
        slack_weight: float = 1.0,
        clearance_weight: float = 0.0,
    ) -> None:
        if kin.include_root:
            raise UserError(
                "KeypointProblem works over finger joints; build the kinematics without the root"
            )
        self.kin = kin
        self.alpha = float(alpha)
        self.weights = np.asarray(weights, dtype=float)
        n_rows, n_sites = len(task), len(kin.site_ids)
        if not (len(origin) == n_rows == len(self.weights)):
            raise UserError("task, origin and weights must have one entry per residual row")
        # The root stays at qpos0, so the world -> root-frame map is fixed: fold it
        # into the row-selection matrix once instead of transforming every frame.
        kin.reset()
        root = kin.model.body(kin.hand.root_body).id
        self.root_pos = kin.data.xpos[root].copy()
        self.root_rot = kin.data.xmat[root].reshape(3, 3).copy()
        select = np.zeros((3 * n_rows, 3 * n_sites))
        for r, (a, b) in enumerate(zip(task, origin)):
            select[3 * r : 3 * r + 3, 3 * a : 3 * a + 3] = self.root_rot.T
            if b >= 0:
                select[3 * r : 3 * r + 3, 3 * b : 3 * b + 3] = -self.root_rot.T
        self.select = select
        self._shift = np.tile(self.root_pos, n_sites)
        self.smooth = kin.expand.T @ kin.expand  # ||q - q'||^2 = (x - x')^T E^T E (x - x')
        self._sqrt_w = np.repeat(np.sqrt(self.weights), 3)
        # Root slack (root translations among the free joints, see HandKinematics): each
        # metre of shift off the wrist anchor costs slack_weight per m^2, like keypoint error.
        self.x_rest = kin.default_free()
        self.prior = np.zeros(kin.n_free)
        self.prior[[kin.free_names.index(n) for n in kin.slide_names]] = float(slack_weight)
        self._prior_hess = np.diag(self.prior) if self.prior.any() else None  # None: no slack, nothing to add
        # Object clearance (kinematics built with obstacles): the clearance the current
        # frame asks for (m; None: no term), set by the caller with the obstacle poses.
        self.clearance_weight = float(clearance_weight)
        self.required: float | None = None
        self.reset()

    def reset(self) -> None:
        """Forget the damping carried from frame to frame (a new sequence starts afresh)."""
        self._lam = _LAMBDA_START

    # ---------------------------------------------------------------- pieces

    def local_positions(self, x: np.ndarray) -> np.ndarray:
        """Robot keypoints (K, 3) in the root frame at free joints x."""
        return (self.kin.positions(x) - self.root_pos) @ self.root_rot

    def _sqrt_weights(self, weights: np.ndarray | None) -> np.ndarray:
        return self._sqrt_w if weights is None else np.repeat(np.sqrt(np.asarray(weights, dtype=float)), 3)

    def _prior_cost(self, x: np.ndarray) -> float:
        if self._prior_hess is None:
            return 0.0
        e = x - self.x_rest
        return float(self.prior @ (e * e))

    def _clearance_active(self) -> bool:
        return self.required is not None and self.clearance_weight > 0 and len(self.kin.obstacle_mocap) > 0

    def _clearance_cost(self) -> float:
        """w_c sum max(0, required - d)^2 at the kinematics' current state (0 without a clearance term)."""
        if not self._clearance_active():
            return 0.0
        dist, _ = self.kin.obstacle_distances(self.required)
        gap = self.required - dist
        return self.clearance_weight * float(gap @ gap)

    def _clearance_terms(self) -> tuple[np.ndarray, np.ndarray] | None:
        """Half gradient (n_free,) and Gauss-Newton matrix of the clearance cost at the current state."""
        if not self._clearance_active():
            return None
        dist, jac = self.kin.obstacle_distances(self.required, jacobian=True)
        gap = self.required - dist
        return -self.clearance_weight * (jac.T @ gap), self.clearance_weight * (jac.T @ jac)

    def _residual(self, x: np.ndarray, target: np.ndarray, sw: np.ndarray) -> np.ndarray:
        return sw * (self.select @ (self.kin.positions(x).ravel() - self._shift) - target)

    def cost(
        self,
        x: np.ndarray,
        targets: np.ndarray,
        x_prev: np.ndarray | None = None,
        weights: np.ndarray | None = None,
    ) -> float:
        """Objective value: weighted squared residuals plus alpha ||q - q_prev||^2 (when x_prev is given)."""
        r = self._residual(np.asarray(x, dtype=float), np.ravel(targets), self._sqrt_weights(weights))
        value = float(r @ r) + self._prior_cost(x) + self._clearance_cost()
        if x_prev is not None:
            d = x - x_prev
            value += self.alpha * float(d @ self.smooth @ d)
        return value

    def gradient(
        self,
        x: np.ndarray,
        targets: np.ndarray,
        x_prev: np.ndarray | None = None,
        weights: np.ndarray | None = None,
    ) -> np.ndarray:
        """Analytic gradient of :meth:`cost` (smoothness term included)."""
        sw = self._sqrt_weights(weights)
        r = self._residual(np.asarray(x, dtype=float), np.ravel(targets), sw)
        jac = sw[:, None] * (self.select @ self.kin.jacobian())
        g = 2.0 * (jac.T @ r + self.prior * (x - self.x_rest))
        terms = self._clearance_terms()
        if terms is not None:
            g += 2.0 * terms[0]
        if x_prev is not None:
            g += 2.0 * self.alpha * (self.smooth @ (x - x_prev))
        return g

    # ----------------------------------------------------------------- solve

    def solve(
        self,
        x0: np.ndarray,
        targets: np.ndarray,
        x_prev: np.ndarray | None = None,
        weights: np.ndarray | None = None,
        max_iters: int = 30,
        tol: float = 1e-5,
        rtol: float = 1e-6,
        deadline: float | None = None,
    ) -> FrameSolution:
        """Projected Levenberg-Marquardt from x0; stops on a step below ``tol`` (rad), a relative cost
        decrease below ``rtol``, ``max_iters`` or the deadline.

        ``deadline`` is a ``time.perf_counter()`` value: no new iteration starts after it.
        """
        kin = self.kin
        lo, hi = kin.lower, kin.upper
        sw = self._sqrt_weights(weights)
        target = np.ravel(targets)
        alpha = self.alpha if x_prev is not None else 0.0
        xp = x0 if x_prev is None else x_prev
        smooth = self.smooth
        eye = np.eye(kin.n_free)

        x = kin.clip(np.asarray(x0, dtype=float))
        r = self._residual(x, target, sw)
        d = x - xp
        prior, x_rest, prior_hess = self.prior, self.x_rest, self._prior_hess
        cost = float(r @ r) + alpha * float(d @ smooth @ d) + self._prior_cost(x) + self._clearance_cost()
        # The damping carries over from the last frame: successive frames are alike,
        # and a nearly flat direction (a finger whose keypoints barely move with one
        # joint) keeps needing the damping it needed before, rather than being
        # rediscovered by rejected trials every frame.
        lam = self._lam
        iterations = 0
        while iterations < max_iters:
            if deadline is not None and iterations > 0 and time.perf_counter() > deadline:
                break
            iterations += 1
            jac = sw[:, None] * (self.select @ kin.jacobian())  # state is at x
            grad = jac.T @ r + alpha * (smooth @ d)  # half the gradient, as GN's normal equations use
            hess = jac.T @ jac + alpha * smooth
            if prior_hess is not None:
                grad, hess = grad + prior * (x - x_rest), hess + prior_hess
            terms = self._clearance_terms()  # the state is still at x
            if terms is not None:
                grad, hess = grad + terms[0], hess + terms[1]
            # Active set: a joint on a bound that the gradient pushes further out stays put.
            blocked = ((x <= lo + _BOUND_EPS) & (grad > 0)) | ((x >= hi - _BOUND_EPS) & (grad < 0))
            accepted = False
            for _ in range(_MAX_TRIALS):
                step = _bounded_step(hess + lam * eye, grad, x, lo, hi, blocked)
                # Converged when the quadratic model promises (next to) nothing: stop
                # before a trial that round-off alone would reject, again and again.
                predicted = -(2.0 * float(grad @ step) + float(step @ hess @ step))
                if predicted <= rtol * cost or float(np.max(np.abs(step))) < tol:
                    break
                x_new = kin.clip(x + step)
                r_new = self._residual(x_new, target, sw)
                d_new = x_new - xp
                cost_new = (float(r_new @ r_new) + alpha * float(d_new @ smooth @ d_new) + self._prior_cost(x_new)
                            + self._clearance_cost())
                if cost_new < cost:
                    accepted = True
                    break
                lam *= 10.0
            if not accepted:
                kin.positions(x)  # the last rejected trial moved the state: put it back
                break
            moved = float(np.max(np.abs(x_new - x)))
            gain = cost - cost_new
            x, r, d, cost = x_new, r_new, d_new, cost_new
            lam = max(lam * 0.3, _LAMBDA_MIN)
            if moved < tol or gain <= rtol * cost_new:
                break
        self._lam = min(max(lam, _LAMBDA_MIN), _LAMBDA0)
        positions = (kin.data.site_xpos[kin.site_ids] - self.root_pos) @ self.root_rot
        return FrameSolution(x=x, cost=cost, iterations=iterations, positions=positions)

    def cold_starts(self) -> list[np.ndarray]:
        """Starting points for a frame with no usable warm start: the rest pose, half and fully curled.

        Position costs have local minima across the bounds: from a flat hand, a fist's
        fingertips lie behind the fingers, where flexing first moves the tips away, and
        the solver stalls with the distal joints hyperextended. Starting also from
        curled poses (a fraction of the way from the rest pose to the upper bounds)
        reaches the fist's basin.
        """
        x0 = self.kin.default_free()
        # Curl the fingers only: root slack starts at no shift.
        hi = np.where(np.isfinite(self.kin.upper) & (self.prior == 0), self.kin.upper, x0)
        return [x0] + [self.kin.clip(x0 + f * (hi - x0)) for f in (0.4, 0.8)]

    def solve_multistart(
        self,
        starts: Sequence[np.ndarray],
        targets: np.ndarray,
        x_prev: np.ndarray | None = None,
        weights: np.ndarray | None = None,
        **kwargs: Any,
    ) -> FrameSolution:
        """Best of :meth:`solve` from each start (iterations summed over the starts)."""
        best: FrameSolution | None = None
        total = 0
        for x0 in starts:
            sol = self.solve(x0, targets, x_prev, weights, **kwargs)
            total += sol.iterations
            if best is None or sol.cost < best.cost:
                best = sol
        assert best is not None
        if best.x is not sol.x:
            self.kin.positions(best.x)  # leave the state at the returned solution
        best.iterations = total
        return best


# ------------------------------------------------------------------- sources
# A source is a set of named 3D tracks -- MediaPipe landmark names, plus "palm"
# for the palm centre -- in a world frame, with the wrist pose (the customized
# hand's root body, or a perception estimate) when known. Raw MediaPipe world
# landmarks carry no wrist pose: the wrist frame then comes from a Kabsch fit of
# the rigid palm points to the average hand's palm, as fit_pose does.

# The customized hand's palm site in the wrist frame: 55 % of the way to the
# finger knuckles' mean, centred on them sideways, on the palmar surface.
_PALM_X_FRACTION = 0.55
_KNUCKLES = np.array(BASE_LANDMARKS[1:])  # index..little MCP
_MODEL_PALM = _model_palm(HandShape().rest_skeleton())  # (6, 3) average palm, wrist frame


def palm_point(local_landmarks: np.ndarray) -> np.ndarray:
    """Palm centre (..., 3) of landmarks (..., 21, 3) in the wrist frame, where the customized hand has its palm site."""
    knuckles = np.asarray(local_landmarks)[..., _KNUCKLES, :].mean(axis=-2)
    out = np.empty(knuckles.shape)
    out[..., 0] = _PALM_X_FRACTION * knuckles[..., 0]
    out[..., 1] = knuckles[..., 1]
    out[..., 2] = -PALM_HALF_THICKNESS
    return out


def wrist_frame(landmarks: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Wrist position (T, 3) and rotation (T, 3, 3) of landmarks (T, 21, 3) by a Kabsch fit of the palm."""
    landmarks = np.asarray(landmarks, dtype=float)
    rot, pos = _kabsch(_MODEL_PALM, landmarks[:, PALM_LANDMARKS])
    return pos, rot


_MODEL_PALM_CENTRED = _MODEL_PALM - _MODEL_PALM.mean(axis=0)
_PALM_INDEX = np.array(PALM_LANDMARKS)


def wrist_frame_one(landmarks: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:func:`wrist_frame` of one frame (21, 3) -> (3,), (3, 3); the online path's unbatched fast version."""
    palm = landmarks[_PALM_INDEX]
    centre = palm.mean(axis=0)
    u, _, vt = np.linalg.svd(_MODEL_PALM_CENTRED.T @ (palm - centre))
    rot = vt.T @ u.T
    if np.linalg.det(rot) < 0:  # a reflection would fit a mirrored hand: take the proper rotation
        vt[2] *= -1.0
        rot = vt.T @ u.T
    return centre - rot @ _MODEL_PALM.mean(axis=0), rot


@dataclass
class SourceKeypoints:
    """Named keypoint tracks (T, 3) in a world frame, with the wrist pose when it is known."""

    positions: dict[str, np.ndarray]  # landmark name (or "palm") -> (T, 3), metres
    wrist_pos: np.ndarray | None = None  # (T, 3) wrist frame origin
    wrist_rot: np.ndarray | None = None  # (T, 3, 3) wrist frame axes (x distal, y thumb, z dorsal)

    def __post_init__(self) -> None:
        if not self.positions:
            raise UserError("a source needs at least one keypoint track")
        self.positions = {k: np.asarray(v, dtype=float) for k, v in self.positions.items()}
        lengths = {v.shape[0] for v in self.positions.values()}
        if len(lengths) != 1 or any(v.ndim != 2 or v.shape[1] != 3 for v in self.positions.values()):
            raise UserError("every source track must be (T, 3) with the same T")
        unknown = [k for k in self.positions if k not in LANDMARK_NAMES and k != "palm"]
        if unknown:
            raise UserError(f"unknown source keypoint names {unknown}")
        if (self.wrist_pos is None) != (self.wrist_rot is None):
            raise UserError("give both wrist_pos and wrist_rot, or neither")
        if self.wrist_pos is not None:
            self.wrist_pos = np.asarray(self.wrist_pos, dtype=float)
            self.wrist_rot = np.asarray(self.wrist_rot, dtype=float)
            t = self.n_frames
            if self.wrist_pos.shape != (t, 3) or self.wrist_rot.shape != (t, 3, 3):
                raise UserError(f"wrist_pos must be ({t}, 3) and wrist_rot ({t}, 3, 3)")

    @property
    def n_frames(self) -> int:
        """Number of frames T."""
        return next(iter(self.positions.values())).shape[0]

    @property
    def has_wrist(self) -> bool:
        """Whether the wrist pose was given (rather than to be fitted)."""
        return self.wrist_pos is not None

    @classmethod
    def from_array(
        cls,
        keypoints: np.ndarray,
        names: Sequence[str],
        wrist_pos: np.ndarray | None = None,
        wrist_rot: np.ndarray | None = None,
    ) -> SourceKeypoints:
        """Tracks from an array (T, K, 3) and its K names."""
        keypoints = np.asarray(keypoints, dtype=float)
        if keypoints.ndim != 3 or keypoints.shape[1:] != (len(names), 3):
            raise UserError(f"keypoints must be (T, {len(names)}, 3), got {keypoints.shape}")
        return cls({n: keypoints[:, i] for i, n in enumerate(names)}, wrist_pos, wrist_rot)

    @classmethod
    def from_landmarks(cls, landmarks: np.ndarray) -> SourceKeypoints:
        """Tracks from MediaPipe landmarks (T, 21, 3); no wrist pose (it is fitted)."""
        landmarks = np.asarray(landmarks, dtype=float)
        if landmarks.ndim != 3 or landmarks.shape[1:] != (N_LANDMARKS, 3):
            raise UserError(f"landmarks must be (T, 21, 3), got {landmarks.shape}")
        return cls.from_array(landmarks, LANDMARK_NAMES)

    def wrist(self) -> tuple[np.ndarray, np.ndarray]:
        """The wrist pose (T, 3), (T, 3, 3): the given one, or a Kabsch fit of the palm landmarks."""
        if self.wrist_pos is not None:
            return self.wrist_pos, self.wrist_rot
        missing = [LANDMARK_NAMES[i] for i in PALM_LANDMARKS if LANDMARK_NAMES[i] not in self.positions]
        if missing:
            raise UserError(f"no wrist pose given and the palm landmarks {missing} are missing to fit one")
        # wrist_frame reads the palm landmarks by index: scatter them into a 21-landmark array.
        full = np.zeros((self.n_frames, N_LANDMARKS, 3))
        for i in PALM_LANDMARKS:
            full[:, i] = self.positions[LANDMARK_NAMES[i]]
        return wrist_frame(full)

    def local(self) -> dict[str, np.ndarray]:
        """Every track (T, 3) in the wrist frame, with ``palm`` added when the knuckles allow it."""
        pos, rot = self.wrist()
        out = {k: np.einsum("tji,tj->ti", rot, v - pos) for k, v in self.positions.items()}
        if "palm" not in out:
            knuckles = [LANDMARK_NAMES[i] for i in _KNUCKLES]
            if any(k not in out for k in knuckles):
                raise UserError(f"no palm track and the knuckles {knuckles} are missing to place one")
            full = np.zeros((self.n_frames, N_LANDMARKS, 3))
            for i in _KNUCKLES:
                full[:, i] = out[LANDMARK_NAMES[i]]
            out["palm"] = palm_point(full)
        return out


def source_from_customized(hand: RobotHand, qpos: np.ndarray) -> SourceKeypoints:
    """Landmark-site tracks and root-body pose of a customized hand over a trajectory qpos (T, nq)."""
    model = hand.compile()
    data = mujoco.MjData(model)
    qpos = np.atleast_2d(np.asarray(qpos, dtype=float))
    if qpos.shape[1] != model.nq:
        raise UserError(f"qpos must be (T, {model.nq}) for hand {hand.name!r}, got {qpos.shape}")
    names = [
        lm for lm in LANDMARK_NAMES + ("palm",) if mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, lm) >= 0
    ]
    site_ids = np.array([model.site(n).id for n in names])
    root = model.body(hand.root_body).id
    t = qpos.shape[0]
    tracks = np.empty((t, len(names), 3))
    wrist_pos = np.empty((t, 3))
    wrist_rot = np.empty((t, 3, 3))
    for i in range(t):
        data.qpos[:] = qpos[i]
        mujoco.mj_kinematics(model, data)
        tracks[i] = data.site_xpos[site_ids]
        wrist_pos[i] = data.xpos[root]
        wrist_rot[i] = data.xmat[root].reshape(3, 3)
    return SourceKeypoints.from_array(tracks, names, wrist_pos, wrist_rot)


# --------------------------------------------------------------------- roots


def euler_xyz(rot: np.ndarray) -> np.ndarray:
    """Intrinsic x-y-z angles (..., 3) of rotations (..., 3, 3): R = Rx(a) Ry(b) Rz(c), as the root hinges chain."""
    rot = np.asarray(rot, dtype=float)
    a = np.arctan2(-rot[..., 1, 2], rot[..., 2, 2])
    b = np.arctan2(rot[..., 0, 2], np.hypot(rot[..., 0, 0], rot[..., 0, 1]))
    c = np.arctan2(-rot[..., 0, 1], rot[..., 0, 0])
    return np.stack([a, b, c], axis=-1)


def flying_root_qpos(kin: HandKinematics, root_pos: np.ndarray, root_rot: np.ndarray) -> np.ndarray:
    """Root joint values (T, 6) of a flying hand (3 slides, then x-y-z hinges) placing its root body at the poses."""
    kin.reset()
    body = kin.model.body(kin.hand.root_body).id
    # The root joints act in the root body's rest frame (its pos/quat in the world).
    p0 = kin.model.body_pos[body].copy()
    r0 = np.zeros(9)
    mujoco.mju_quat2Mat(r0, kin.model.body_quat[body])
    r0 = r0.reshape(3, 3)
    slides = (root_pos - p0) @ r0
    angles = euler_xyz(np.einsum("ji,tjk->tik", r0, root_rot))
    # Unwrap so the hinge angles are continuous over time (no 2 pi jumps).
    return np.concatenate([slides, np.unwrap(angles, axis=0)], axis=1)


def _rotation_error(target: np.ndarray, current: np.ndarray) -> np.ndarray:
    """World-frame rotation vector taking ``current`` to ``target``."""
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, (target @ current.T).ravel())
    w, v = quat[0], quat[1:]
    s = np.linalg.norm(v)
    if s < 1e-12:
        return 2.0 * v
    angle = 2.0 * np.arctan2(s, w)
    if angle > np.pi:  # the short way round
        angle -= 2.0 * np.pi
    return angle * v / s


class ArmIK:
    """Damped least-squares IK of an arm-mounted hand's root body (6 arm joints), warm-started."""

    def __init__(self, hand: RobotHand, rotation_weight: float = 0.1) -> None:
        self.kin = HandKinematics(hand, sites=(), include_root=True)
        self.n_arm = len(hand.root_joints)
        self.body = hand.root_body
        # Rotation residuals in metres: 1 rad of orientation error weighs like 0.1 m.
        self.rotation_weight = rotation_weight
        key = mujoco.mj_name2id(self.kin.model, mujoco.mjtObj.mjOBJ_KEY, "home")
        qpos = self.kin.model.key_qpos[key] if key >= 0 else self.kin.model.qpos0
        self.home = self.kin.clip(self.kin.free(qpos[self.kin.qpos_adr]))

    def home_root_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """Root body pose at the home configuration."""
        self.kin.positions(self.home)
        return self.kin.body_pose(self.body)

    def solve(
        self,
        x: np.ndarray,
        target_pos: np.ndarray,
        target_rot: np.ndarray,
        max_iters: int = 50,
        tol: float = 1e-6,
    ) -> tuple[np.ndarray, float]:
        """Arm joints for one root pose from the full free vector x (fingers kept); returns (x, pose error)."""
        x = x.copy()
        n = self.n_arm
        lo, hi = self.kin.lower[:n], self.kin.upper[:n]
        w = self.rotation_weight

        def error(xv: np.ndarray) -> np.ndarray:
            self.kin.positions(xv)
            pos, rot = self.kin.body_pose(self.body)
            return np.concatenate([target_pos - pos, w * _rotation_error(target_rot, rot)])

        e = error(x)
        cost = float(e @ e)
        lam = 1e-4
        for _ in range(max_iters):
            jacp, jacr = self.kin.body_jacobian(self.body)
            jac = np.vstack([jacp[:, :n], w * jacr[:, :n]])
            step = np.linalg.solve(jac.T @ jac + lam * np.eye(n), jac.T @ e)
            trial = x.copy()
            trial[:n] = np.clip(x[:n] + step, lo, hi)
            e_new = error(trial)
            cost_new = float(e_new @ e_new)
            if cost_new < cost:
                moved = float(np.max(np.abs(trial[:n] - x[:n])))
                x, e, cost = trial, e_new, cost_new
                lam = max(lam * 0.3, 1e-8)
                if moved < tol:
                    break
            else:
                error(x)
                lam *= 10.0
                if lam > 1e4:
                    break
        return x, float(np.sqrt(cost))

    def track(
        self,
        x: np.ndarray,
        target_pos: np.ndarray,
        target_rot: np.ndarray,
        max_iters: int = 30,
        tol: float = 1e-3,
    ) -> tuple[np.ndarray, float]:
        """:meth:`solve` warm-started from x; if that misses by more than ``tol``, also from fresh starts.

        A warm-started arm can drift onto the wrong side of its wrist singularity
        (joint 5 through zero), from where a reachable pose is out of reach; the
        home pose and perturbations of it find another branch, and the best wins.
        """
        best_x, best_err = self.solve(x, target_pos, target_rot, max_iters=max_iters)
        if best_err <= tol:
            return best_x, best_err
        rng = np.random.default_rng(0)  # fixed: the same frames give the same result
        n = self.n_arm
        for k in range(6):
            start = x.copy()
            start[:n] = self.home[:n] + (rng.normal(0.0, 0.7, n) if k else 0.0)
            cand, err = self.solve(self.kin.clip(start), target_pos, target_rot, max_iters=200)
            if err < best_err - 1e-9:
                best_x, best_err = cand, err
            if best_err <= tol:
                break
        self.kin.positions(best_x)
        return best_x, best_err


# ----------------------------------------------------------------- trajectory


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


def _as_source(
    source: SourceKeypoints | Mapping[str, np.ndarray] | np.ndarray | Any,
    names: Sequence[str] | None,
    wrist_pos: np.ndarray | None,
    wrist_rot: np.ndarray | None,
) -> SourceKeypoints:
    if isinstance(source, SourceKeypoints):
        if wrist_pos is not None:
            return SourceKeypoints(source.positions, wrist_pos, wrist_rot)
        return source
    if isinstance(source, Mapping):
        return SourceKeypoints(dict(source), wrist_pos, wrist_rot)
    if hasattr(source, "keypoints") and hasattr(source, "wrist_pos"):
        # A recorded source trajectory (landmark dict plus wrist pose), e.g. the translation stage's.
        if wrist_pos is None:
            wrist_pos, wrist_rot = source.wrist_pos, getattr(source, "wrist_rot", None)
        return SourceKeypoints(dict(source.keypoints), wrist_pos, wrist_rot)
    array = np.asarray(source, dtype=float)
    if names is None:
        if array.ndim == 3 and array.shape[1] == N_LANDMARKS:
            names = LANDMARK_NAMES
        else:
            raise UserError("an array source (T, K, 3) needs its K keypoint names")
    return SourceKeypoints.from_array(array, tuple(names), wrist_pos, wrist_rot)


def position_problem(hand: RobotHand, config: RetargetConfig, objects: ObjectTrack | None = None) -> KeypointProblem:
    """The offline problem: every config keypoint matched in position (root frame), the object kept clear of."""
    sites = tuple(s for s, _ in config.keypoints)
    obstacles = None
    if objects is not None and config.clearance > 0:
        obstacles = (len(objects.bodies), objects.geoms, config.clearance)
    kin = HandKinematics(hand, sites, root_slack=config.root_slack, obstacles=obstacles)
    k = len(sites)
    weights = [config.weight_of(lm) for _, lm in config.keypoints]
    return KeypointProblem(
        kin, list(range(k)), [-1] * k, weights, config.alpha, config.root_slack_weight, config.clearance_weight
    )


def palm_anchored_targets(
    local: Mapping[str, np.ndarray], landmarks: Sequence[str], anchor: np.ndarray, scale: float
) -> np.ndarray:
    """Targets (T, K, 3) in the root frame: the anchor plus the scaled source offsets from the source palm."""
    palm = local["palm"]
    missing = [lm for lm in landmarks if lm not in local]
    if missing:
        raise UserError(f"the source has no track for the keypoints {missing}")
    return anchor + scale * np.stack([local[lm] - palm for lm in landmarks], axis=1)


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
    src = _as_source(source, names, wrist_pos, wrist_rot)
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
    weight_sum = float(problem.weights.sum())
    xs = np.empty((n_frames, kin.n_free))
    iterations = np.empty(n_frames, dtype=int)
    frame_ms = np.empty(n_frames)
    local_err = np.empty((n_frames, len(sites)))
    shift = np.zeros((n_frames, 3))  # root slack: the palm's shift off the wrist anchor, root frame
    required = np.full(n_frames, np.nan)
    if len(kin.obstacle_mocap):
        objects = _objects_in_rest_frame(objects, src, local["palm"] - anchor, problem)
        required = objects.required(config.clearance)
    root_id = kin.model.body(hand.root_body).id
    problem.reset()
    x_prev: np.ndarray | None = None
    rms_prev = np.inf
    for t in range(n_frames):
        start = time.perf_counter()
        if len(kin.obstacle_mocap):
            kin.set_obstacle_poses(objects.body_pos[t], objects.body_rot[t])
            problem.required = None if np.isnan(required[t]) else float(required[t])
        if x_prev is None:
            sol = problem.solve_multistart(
                problem.cold_starts(),
                targets[t],
                None,
                max_iters=config.cold_iters,
                tol=config.tol,
                rtol=config.rtol,
            )
        else:
            sol = problem.solve(
                x_prev, targets[t], x_prev, max_iters=config.max_iters, tol=config.tol, rtol=config.rtol
            )
            rms = np.sqrt(sol.cost / weight_sum)
            if rms > config.rescue_error and rms > 1.5 * rms_prev:
                # The error jumped: the source did, and the warm start may sit in a poor basin
                # (see KeypointProblem.cold_starts); try the cold starts too, keep the best.
                rescue = problem.solve_multistart(
                    problem.cold_starts(),
                    targets[t],
                    x_prev,
                    max_iters=config.cold_iters,
                    tol=config.tol,
                    rtol=config.rtol,
                )
                if rescue.cost < sol.cost:
                    rescue.iterations += sol.iterations
                    sol = rescue
                else:
                    problem.kin.positions(sol.x)
        frame_ms[t] = 1e3 * (time.perf_counter() - start)
        xs[t], iterations[t] = sol.x, sol.iterations
        rms_prev = np.sqrt(sol.cost / weight_sum)
        local_err[t] = np.linalg.norm(sol.positions - targets[t], axis=1)
        shift[t] = (kin.data.xpos[root_id] - problem.root_pos) @ problem.root_rot
        x_prev = sol.x
    n_slide = len(kin.slide_names)
    q_fingers = kin.full(xs)[:, n_slide:]
    finger_names = kin.joint_names[n_slide:]

    info: dict = {"scale": config.scale}
    if n_slide:
        info["max_root_shift_mm"] = float(1e3 * np.abs(shift).max())
    if len(kin.obstacle_mocap):
        info["clearance_frames"] = int(np.isfinite(required).sum())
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
        origin = home_pos - root_pos[0] if config.arm_origin is None else np.asarray(config.arm_origin)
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

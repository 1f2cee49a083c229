"""The per-frame retargeting problem (the paper's Sec. "Hand Pose Retargeting") and its solver.

Per frame t the robot's free finger joints x (coupled joints follow, q = E x + c) solve

    min_x  sum_i w_i || A_i f^R(q) - t_i ||^2  +  alpha || q_t - q_{t-1} ||^2,   lower <= x <= upper,

where ``A_i f^R`` is a robot keypoint (or a difference of two, for vector costs)
and ``t_i`` the matching target; in the paper's offline setting
``t_i = palm^R + s (f_i^C - palm^C)``, the customized hand's keypoints about its
palm, scaled by the per-hand ``s``. The smoothness term is in the objective *and*
its gradient (the paper's public code had it in the gradient only, so its line
search judged steps on a different function than it descended); with E it reads
``alpha (x - x_prev)^T E^T E (x - x_prev)``, i.e. it penalizes every joint,
coupled ones included, as the paper's ``q^R`` does. Two optional terms: root slack
(a quadratic cost on the flying root's translations, and on its hinge angles for
rotation slack, when they are among x),
object clearance (:mod:`manyhands.retarget.clearance`, for frames given a
``required`` clearance) and table clearance (every hand geom a margin above the
table top, for frames given the ``table`` plane; :func:`~manyhands.retarget.clearance.table_gaps`).

One function, :meth:`KeypointProblem.evaluate`, computes the objective, its
gradient and its Gauss-Newton matrix; :meth:`~KeypointProblem.cost`,
:meth:`~KeypointProblem.gradient` and :meth:`~KeypointProblem.solve` all call it,
so the finite-difference test of the gradient covers what the solver uses.

Solver: projected Levenberg-Marquardt (bounded Gauss-Newton). The cost is a sum
of squares of smooth residuals with an exact Jacobian, so Gauss-Newton converges
in a few steps where the residual is small -- and a warm start from the previous
frame makes it small. Bounds are handled the way they bind in practice (a finger
flat at its stop, a fist at the other): joints at a bound whose gradient pushes
outward are frozen (active set), the step is solved over the rest with joints it
would carry past a bound pinned there, and a trial that does not lower the cost is
rejected and the damping raised. The damping a frame ends with is returned
(:attr:`FrameSolution.damping`) for the caller to pass to the next frame.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass

import numba
import numpy as np

from manyhands.errors import UserError
from manyhands.retarget.clearance import hand_geoms, table_gaps
from manyhands.retarget.kinematics import HandKinematics
from manyhands.retarget.tree import KinematicTree, tree_kinematics

DAMPING_START = 1e-4  # Levenberg damping of a sequence's first frame (m^2/rad^2)
_DAMPING_MAX = 1e-3  # largest damping carried into a frame (Hessian diagonals are ~1e-3-1e-1)
_DAMPING_MIN = 1e-7
_MAX_TRIALS = 8  # damping raises (x10 each) before a frame gives up improving


@numba.njit(cache=True)
def _spd_solve(matrix, rhs):
    """Solve a symmetric positive definite system by Cholesky (least squares should it not be definite)."""
    n = rhs.shape[0]
    low = np.zeros((n, n))
    for j in range(n):
        diag = matrix[j, j]
        for k in range(j):
            diag -= low[j, k] * low[j, k]
        if diag <= 0.0:  # not positive definite after all (should not happen for lam > 0)
            return np.linalg.lstsq(matrix, rhs)[0]
        low[j, j] = np.sqrt(diag)
        for i in range(j + 1, n):
            value = matrix[i, j]
            for k in range(j):
                value -= low[i, k] * low[j, k]
            low[i, j] = value / low[j, j]
    y = np.empty(n)
    for i in range(n):
        value = rhs[i]
        for k in range(i):
            value -= low[i, k] * y[k]
        y[i] = value / low[i, i]
    out = np.empty(n)
    for i in range(n - 1, -1, -1):
        value = y[i]
        for k in range(i + 1, n):
            value -= low[k, i] * out[k]
        out[i] = value / low[i, i]
    return out


@numba.njit(cache=True)
def _bounded_step(system, grad, x, lo, hi, blocked):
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
        idx = np.flatnonzero(~fixed)
        if idx.size == 0:
            break
        pinned = np.flatnonzero(fixed)
        rhs = -grad[idx]
        for a in range(idx.size):
            for b in pinned:
                rhs[a] -= system[idx[a], b] * step[b]
        sub = np.empty((idx.size, idx.size))
        for a in range(idx.size):
            for b in range(idx.size):
                sub[a, b] = system[idx[a], idx[b]]
        step[idx] = _spd_solve(sub, rhs)
        moved = False
        for a in idx:
            if x[a] + step[a] > hi[a]:
                step[a], fixed[a], moved = hi[a] - x[a], True, True
            elif x[a] + step[a] < lo[a]:
                step[a], fixed[a], moved = lo[a] - x[a], True, True
        if not moved:
            break
    return step


@dataclass
class FrameSolution:
    """One frame's solution."""

    x: np.ndarray  # free joints at the optimum
    cost: float  # objective value there
    iterations: int  # Gauss-Newton iterations taken
    positions: np.ndarray  # (K, 3) robot keypoints in the root frame at x
    damping: float = DAMPING_START  # the Levenberg damping to start the next frame with
    root: np.ndarray | None = None  # (3,) root body position in its rest frame at x (moves with root slack)


@dataclass
class Evaluation:
    """The objective at one x: value, half gradient and Gauss-Newton matrix (when asked for), keypoints."""

    cost: float
    half_gradient: np.ndarray | None  # (n_free,) half the gradient, as Gauss-Newton's normal equations use
    hessian: np.ndarray | None  # (n_free, n_free) Gauss-Newton approximation of half the Hessian
    positions: np.ndarray  # (K, 3) robot keypoints in the root frame
    root: np.ndarray  # (3,) root body position in its rest frame


@numba.njit(cache=True)
def _objective(
    pos, jac, target, sqrt_w, task, origin, alpha, smooth, x, x_prev, prior, x_rest, want_derivatives,
    out_grad, out_hess,
):
    """Weighted keypoint residuals + smoothness + root-slack prior at keypoints ``pos``; with ``want_derivatives``
    half the gradient into ``out_grad`` and the Gauss-Newton matrix into ``out_hess``. Returns the value."""
    # Scalar loops: at these sizes (<= 60 x 22) numba's BLAS calls cost more than the arithmetic.
    n_rows = task.shape[0]
    n = x.shape[0]
    m = 3 * n_rows
    r = np.empty(m)
    for row in range(n_rows):
        a, b = task[row], origin[row]
        for i in range(3):
            value = pos[a, i] - target[3 * row + i]
            if b >= 0:
                value -= pos[b, i]
            r[3 * row + i] = sqrt_w[3 * row + i] * value
    cost = 0.0
    for i in range(m):
        cost += r[i] * r[i]
    d = x - x_prev
    sd = np.zeros(n)
    for i in range(n):
        for k in range(n):
            sd[i] += smooth[i, k] * d[k]
    for i in range(n):
        e = x[i] - x_rest[i]
        cost += alpha * d[i] * sd[i] + prior[i] * e * e
    if not want_derivatives:
        return cost
    # Rows of the weighted residual Jacobian: a task keypoint's rows minus its origin's.
    jr = np.empty((m, n))
    for row in range(n_rows):
        a, b = task[row], origin[row]
        for i in range(3):
            w = sqrt_w[3 * row + i]
            for k in range(n):
                value = jac[3 * a + i, k]
                if b >= 0:
                    value -= jac[3 * b + i, k]
                jr[3 * row + i, k] = w * value
    for k in range(n):
        g = alpha * sd[k] + prior[k] * (x[k] - x_rest[k])
        for i in range(m):
            g += jr[i, k] * r[i]
        out_grad[k] = g
        for l in range(k, n):
            h = alpha * smooth[k, l]
            for i in range(m):
                h += jr[i, k] * jr[i, l]
            out_hess[k, l] = h
            out_hess[l, k] = h
        out_hess[k, k] += prior[k]
    return cost


@numba.njit(cache=True)
def _evaluate_kernel(
    x, expand, offset, parent, body_pos, body_rot, jnt_body, jnt_type, jnt_axis, jnt_pos, jnt_q, jnt_q0,
    site_body, site_pos, depends, target, sqrt_w, task, origin, alpha, smooth, x_prev, prior, x_rest,
    want_derivatives, out_pos, out_jac, out_root, out_grad, out_hess,
):
    """:func:`tree_kinematics` then :func:`_objective`, in one compiled call (each call from Python costs)."""
    tree_kinematics(
        x, expand, offset, parent, body_pos, body_rot, jnt_body, jnt_type, jnt_axis, jnt_pos, jnt_q, jnt_q0,
        site_body, site_pos, depends, out_pos, out_jac, out_root, want_derivatives,
    )
    return _objective(
        out_pos, out_jac, target, sqrt_w, task, origin, alpha, smooth, x, x_prev, prior, x_rest,
        want_derivatives, out_grad, out_hess,
    )


@numba.njit(cache=True)
def _propose(hess, grad, x, lo, hi, lam):
    """A trial at damping ``lam``: the point (bounded step, projected), the model's predicted decrease, the largest move."""
    n = x.shape[0]
    system = hess.copy()
    blocked = np.zeros(n, dtype=np.bool_)
    for k in range(n):
        system[k, k] += lam
        # Active set: a joint on a bound that the gradient pushes further out stays put.
        blocked[k] = (x[k] <= lo[k] + 1e-10 and grad[k] > 0) or (x[k] >= hi[k] - 1e-10 and grad[k] < 0)
    step = _bounded_step(system, grad, x, lo, hi, blocked)
    predicted = 0.0
    largest = 0.0
    for k in range(n):
        hs = 0.0
        for l in range(n):
            hs += hess[k, l] * step[l]
        predicted -= 2.0 * grad[k] * step[k] + step[k] * hs
        largest = max(largest, abs(step[k]))
    return np.minimum(np.maximum(x + step, lo), hi), predicted, largest


class KeypointProblem:
    """The per-frame objective over a hand's free finger joints: residual rows plus the smoothness term.

    Each residual row i is ``f[task_i] - f[origin_i] - target_i`` (origin -1: no
    origin, the row matches a position), with the robot keypoints ``f`` in the
    root frame. Weights may change per frame (a pinch term does). An arm-mounted
    hand's kinematics built with its root (the arm joints) makes x the whole chain
    and the frame the arm base's (:mod:`manyhands.retarget.trajectory`).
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
        rotation_slack_weight: float = 0.0,
        table_weight: float = 0.0,
        table_margin: float = 0.0,
    ) -> None:
        if kin.include_root and kin.hand.mounting != "arm":
            raise UserError(
                "KeypointProblem works over finger joints (a flying root follows the wrist); build the "
                "kinematics without the root"
            )
        self.kin = kin
        self.alpha = float(alpha)
        self.weights = np.asarray(weights, dtype=float)
        self.task = np.asarray(task, dtype=np.int64)
        self.origin = np.asarray(origin, dtype=np.int64)
        if not (len(self.origin) == len(self.task) == len(self.weights)):
            raise UserError("task, origin and weights must have one entry per residual row")
        # The root stays at qpos0, so the world <-> root-frame map is fixed; the compiled
        # kinematics works in the root frame directly. An arm-mounted hand with its arm
        # joints among x is one chain from the arm's base (a fixed top-level body) to the
        # fingertips: its frame is the arm base frame.
        kin.reset()
        root = kin.model.body(kin.hand.root_body).id
        if kin.include_root:
            root = int(kin.model.body_rootid[root])
        self.root_pos = kin.data.xpos[root].copy()
        self.root_rot = kin.data.xmat[root].reshape(3, 3).copy()
        self.tree = KinematicTree(kin.model, root, kin.qpos_adr, kin.expand, kin.offset, kin.site_ids)
        self._tree_args = self.tree.arrays()
        self.smooth = np.ascontiguousarray(kin.expand.T @ kin.expand)  # ||q - q'||^2 = (x - x')^T E^T E (x - x')
        self._sqrt_w = np.repeat(np.sqrt(self.weights), 3)
        # Root slack (root translations among the free joints, see HandKinematics): each
        # metre of shift off the wrist anchor costs slack_weight per m^2, like keypoint error.
        # Rotation slack (the root's Euler hinges among them): rotation_slack_weight per rad^2
        # of each angle, whose sum is the turn's squared angle to second order.
        self.x_rest = kin.default_free()
        self.prior = np.zeros(kin.n_free)
        self.prior[[kin.free_names.index(n) for n in kin.slide_names]] = float(slack_weight)
        self.prior[[kin.free_names.index(n) for n in kin.turn_names]] = float(rotation_slack_weight)
        # Object clearance (kinematics built with obstacles): the term is on for a frame
        # given a required clearance, with the obstacle poses set on the kinematics.
        self.clearance_weight = float(clearance_weight)
        # Table clearance: every colliding hand geom at least table_margin above the table top (rows on frames
        # given the table plane), table_weight per m^2 missing.
        self.table_weight, self.table_margin = float(table_weight), float(table_margin)
        self._table_geoms = hand_geoms(kin.model, kin.hand) if self.table_active else np.zeros(0, dtype=int)
        # Placeholders for the derivative outputs of an evaluation without derivatives.
        self._no_jac, self._no_grad, self._no_hess = np.empty((0, kin.n_free)), np.empty(0), np.empty((0, 0))
        # Load the compiled kernels now, not inside the first frame (whose time budget they would eat).
        first = self.evaluate(self.x_rest, np.zeros((len(self.task), 3)), derivatives=True)
        _propose(first.hessian, first.half_gradient, self.x_rest, kin.lower, kin.upper, DAMPING_START)

    # ------------------------------------------------------------ evaluation

    def local_positions(self, x: np.ndarray) -> np.ndarray:
        """Robot keypoints (K, 3) in the root frame at free joints x."""
        return self.tree.positions(x)

    @property
    def table_active(self) -> bool:
        """Whether the table-clearance term is on (a weight and a margin); frames then pass the table plane."""
        return self.table_weight > 0 and self.table_margin > 0

    def _clearance_active(self, required: float | np.ndarray | None) -> bool:
        return required is not None and self.clearance_weight > 0 and len(self.kin.obstacle_mocap) > 0

    def evaluate(
        self,
        x: np.ndarray,
        targets: np.ndarray,
        x_prev: np.ndarray | None = None,
        weights: np.ndarray | None = None,
        required: float | np.ndarray | None = None,
        derivatives: bool = False,
        table: tuple[np.ndarray, np.ndarray] | None = None,
    ) -> Evaluation:
        """The objective at x (smoothness about x_prev when given; clearance when ``required`` is given: one
        distance, or one per hand part of :data:`~manyhands.retarget.clearance.HAND_PARTS`; table clearance when
        the term is on and ``table``, a point on the table top and its upward unit normal, is given).

        With ``derivatives``, also half the gradient and the Gauss-Newton matrix.
        """
        prev = None if x_prev is None else np.ascontiguousarray(x_prev, dtype=float)
        return self._evaluate(
            np.ascontiguousarray(x, dtype=float), self._target_vector(targets), self._row_weights(weights), prev,
            required, derivatives, table,
        )

    @staticmethod
    def _target_vector(targets: np.ndarray) -> np.ndarray:
        return np.ascontiguousarray(targets, dtype=float).ravel()

    def _row_weights(self, weights: np.ndarray | None) -> np.ndarray:
        """Square-rooted weights, one per residual component."""
        return self._sqrt_w if weights is None else np.repeat(np.sqrt(np.asarray(weights, dtype=float)), 3)

    def _evaluate(
        self, x: np.ndarray, target: np.ndarray, sqrt_w: np.ndarray, x_prev: np.ndarray | None,
        required: float | np.ndarray | None, derivatives: bool, table: tuple[np.ndarray, np.ndarray] | None = None,
    ) -> Evaluation:
        """:meth:`evaluate` on prepared arguments (the solver's entry: it prepares them once a frame)."""
        n, k = x.shape[0], self.tree.n_sites
        pos, root = np.empty((k, 3)), np.empty(3)
        if derivatives:
            jac, grad, hess = np.empty((3 * k, n)), np.empty(n), np.empty((n, n))
        else:
            jac, grad, hess = self._no_jac, self._no_grad, self._no_hess
        alpha, xp = (0.0, x) if x_prev is None else (self.alpha, x_prev)
        cost = _evaluate_kernel(
            x, *self._tree_args, target, sqrt_w, self.task, self.origin, alpha, self.smooth, xp, self.prior,
            self.x_rest, derivatives, pos, jac, root, grad, hess,
        )
        if self._clearance_active(required):
            # Contacts come from MuJoCo's collision detection: put its state at x first.
            self.kin.positions(x)
            gap, cjac = self.kin.obstacle_gaps(required, jacobian=derivatives)
            cost += self.clearance_weight * float(gap @ gap)
            if derivatives:
                grad -= self.clearance_weight * (cjac.T @ gap)
                hess += self.clearance_weight * (cjac.T @ cjac)
        if table is not None and self.table_active:
            kin = self.kin
            kin.positions(x)  # the geom poses at x
            gap, tjac = table_gaps(kin.model, kin.data, self._table_geoms, table[0], table[1], self.table_margin,
                                   kin.dof_expand if derivatives else None)
            cost += self.table_weight * float(gap @ gap)
            if derivatives:
                grad -= self.table_weight * (tjac.T @ gap)
                hess += self.table_weight * (tjac.T @ tjac)
        if not derivatives:
            return Evaluation(cost, None, None, pos, root)
        return Evaluation(cost, grad, hess, pos, root)

    def cost(
        self,
        x: np.ndarray,
        targets: np.ndarray,
        x_prev: np.ndarray | None = None,
        weights: np.ndarray | None = None,
        required: float | np.ndarray | None = None,
        table: tuple[np.ndarray, np.ndarray] | None = None,
    ) -> float:
        """Objective value: weighted squared residuals plus alpha ||q - q_prev||^2 (when x_prev is given)."""
        return self.evaluate(x, targets, x_prev, weights, required, table=table).cost

    def gradient(
        self,
        x: np.ndarray,
        targets: np.ndarray,
        x_prev: np.ndarray | None = None,
        weights: np.ndarray | None = None,
        required: float | np.ndarray | None = None,
        table: tuple[np.ndarray, np.ndarray] | None = None,
    ) -> np.ndarray:
        """Analytic gradient of :meth:`cost` (smoothness term included)."""
        return 2.0 * self.evaluate(x, targets, x_prev, weights, required, derivatives=True, table=table).half_gradient

    # ----------------------------------------------------------------- solve

    def solve(
        self,
        x0: np.ndarray,
        targets: np.ndarray,
        x_prev: np.ndarray | None = None,
        weights: np.ndarray | None = None,
        *,
        required: float | np.ndarray | None = None,
        table: tuple[np.ndarray, np.ndarray] | None = None,
        damping: float = DAMPING_START,
        max_iters: int = 30,
        tol: float = 1e-5,
        rtol: float = 1e-6,
        deadline: float | None = None,
    ) -> FrameSolution:
        """Projected Levenberg-Marquardt from x0; stops on a step below ``tol`` (rad), a relative cost
        decrease below ``rtol``, ``max_iters`` or the deadline.

        ``required``: this frame's object clearance (m; per hand part, or None: no clearance term).
        ``table``: this frame's table top (a point, the upward unit normal; None: no table-clearance term).
        ``damping``: the Levenberg damping to start with -- pass the previous frame's
        :attr:`FrameSolution.damping`: successive frames are alike, and a nearly flat
        direction (a finger whose keypoints barely move with one joint) keeps needing
        the damping it needed before, rather than being rediscovered by rejected
        trials every frame. ``deadline`` is a ``time.perf_counter()`` value: no new
        iteration starts after it.
        """
        kin = self.kin
        lo, hi = kin.lower, kin.upper
        x = kin.clip(np.asarray(x0, dtype=float))
        target, sqrt_w = self._target_vector(targets), self._row_weights(weights)
        prev = None if x_prev is None else np.ascontiguousarray(x_prev, dtype=float)

        def evaluate(at: np.ndarray) -> Evaluation:
            return self._evaluate(at, target, sqrt_w, prev, required, True, table)

        current = evaluate(x)
        cost = current.cost
        lam = damping
        iterations = 0
        while iterations < max_iters:
            if deadline is not None and iterations > 0 and time.perf_counter() > deadline:
                break
            iterations += 1
            grad, hess = current.half_gradient, current.hessian
            accepted = False
            for _ in range(_MAX_TRIALS):
                x_new, predicted, largest = _propose(hess, grad, x, lo, hi, lam)
                # Converged when the quadratic model promises (next to) nothing: stop
                # before a trial that round-off alone would reject, again and again.
                if predicted <= rtol * cost or largest < tol:
                    break
                trial = evaluate(x_new)
                if trial.cost < cost:
                    accepted = True
                    break
                lam *= 10.0
            if not accepted:
                break
            moved = float(np.max(np.abs(x_new - x)))
            gain = cost - trial.cost
            x, current, cost = x_new, trial, trial.cost
            lam = max(lam * 0.3, _DAMPING_MIN)
            if moved < tol or gain <= rtol * cost:
                break
        return FrameSolution(
            x=x, cost=cost, iterations=iterations, positions=current.positions,
            damping=min(max(lam, _DAMPING_MIN), _DAMPING_MAX), root=current.root,
        )

    def cold_starts(self, base: np.ndarray | None = None) -> list[np.ndarray]:
        """Starting points for a frame with no usable warm start: the rest pose, half and fully curled.

        Position costs have local minima across the bounds: from a flat hand, a fist's
        fingertips lie behind the fingers, where flexing first moves the tips away, and
        the solver stalls with the distal joints hyperextended. Starting also from
        curled poses (a fraction of the way from the rest pose to the upper bounds)
        reaches the fist's basin. Only the fingers start over: root slack starts at no
        shift and no turn, an arm's joints where ``base`` has them (default: qpos0).
        """
        kin = self.kin
        x0 = kin.default_free()
        if base is not None:
            x0 = np.where(kin.finger_mask, x0, kin.clip(np.asarray(base, dtype=float)))
        hi = np.where(np.isfinite(kin.upper) & kin.finger_mask, kin.upper, x0)
        return [x0] + [kin.clip(x0 + f * (hi - x0)) for f in (0.4, 0.8)]

    def solve_multistart(
        self,
        starts: Sequence[np.ndarray],
        targets: np.ndarray,
        x_prev: np.ndarray | None = None,
        weights: np.ndarray | None = None,
        *,
        damping: float = DAMPING_START,
        **kwargs,
    ) -> FrameSolution:
        """Best of :meth:`solve` from each start (iterations summed over the starts).

        The damping passes from each start to the next, as from frame to frame; the
        result carries the last start's.
        """
        best: FrameSolution | None = None
        total = 0
        for x0 in starts:
            sol = self.solve(x0, targets, x_prev, weights, damping=damping, **kwargs)
            damping = sol.damping
            total += sol.iterations
            if best is None or sol.cost < best.cost:
                best = sol
        assert best is not None
        best.iterations = total
        best.damping = damping
        return best

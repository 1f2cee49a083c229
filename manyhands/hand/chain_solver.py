"""Damped Gauss-Newton over finger chains with box limits, compiled (numba).

The inner loop of :func:`manyhands.hand.fitting.fit_pose`. A chain is one
finger (three joints of three angles each, abduction-flexion-twist, chained
``Rz Ry Rx`` as MuJoCo chains three hinges in a body) fitted to the three
landmarks after its base joint. Every (frame, chain) is a 9-DoF problem with
analytic Jacobians, a quadratic prior and box limits (active set plus
projection). All chains take the same number of steps: the loop stops when no
chain's quadratic model still promises a relative gain over ``rtol``.

Compiled because the live loop fits one frame at a time: written with numpy,
the same 45 unknowns cost about a hundred small array calls per step, most
of the teleoperation budget after detection, and more still on caches that
the detector has just turned over. Compiled code is cached on disk (numba's
``cache=True``), so only the first process on a machine pays the compilation.
"""

from __future__ import annotations

import math

import numba
import numpy as np

_BOUND_TOL = 1e-9
_MIN_DAMPING, _MAX_DAMPING = 1e-7, 1e7


@numba.njit(cache=True)
def _chain_forward(x, base_offset, base_rotation, lengths, positions, frames) -> None:
    """Landmarks (4, 3) and frames (4, 3, 3) of one chain's angles x (9,), in place.

    ``frames[0]`` is the base joint's rest frame, ``frames[k + 1]`` the frame
    after joint k; landmark k + 1 lies along its x axis.
    """
    frames[0] = base_rotation
    positions[0] = base_offset
    for k in range(3):
        ca, sa = math.cos(x[3 * k]), math.sin(x[3 * k])
        cf, sf = math.cos(x[3 * k + 1]), math.sin(x[3 * k + 1])
        ct, st = math.cos(x[3 * k + 2]), math.sin(x[3 * k + 2])
        # Rz(abd) @ Ry(flex) @ Rx(twist)
        r00, r01, r02 = ca * cf, ca * sf * st - sa * ct, ca * sf * ct + sa * st
        r10, r11, r12 = sa * cf, sa * sf * st + ca * ct, sa * sf * ct - ca * st
        r20, r21, r22 = -sf, cf * st, cf * ct
        p = frames[k]
        q = frames[k + 1]
        for i in range(3):
            a, b, c = p[i, 0], p[i, 1], p[i, 2]
            q[i, 0] = a * r00 + b * r10 + c * r20
            q[i, 1] = a * r01 + b * r11 + c * r21
            q[i, 2] = a * r02 + b * r12 + c * r22
        for i in range(3):
            positions[k + 1, i] = positions[k, i] + q[i, 0] * lengths[k]


@numba.njit(cache=True)
def chain_landmarks(x, base_offsets, base_rotations, lengths):
    """Landmarks (N, C, 4, 3) of every chain's angles x (N, C, 9), base joint first."""
    n, c = x.shape[0], x.shape[1]
    positions = np.empty((n, c, 4, 3))
    frames = np.empty((4, 3, 3))
    for f in range(n):
        for h in range(c):
            _chain_forward(x[f, h], base_offsets[h], base_rotations[h], lengths[h], positions[f, h], frames)
    return positions


@numba.njit(cache=True)
def _chain_cost(x, positions, targets, prior, center) -> float:
    """Squared landmark error plus the prior, metres squared."""
    total = 0.0
    for m in range(3):
        for i in range(3):
            r = positions[m + 1, i] - targets[m, i]
            total += r * r
    for j in range(9):
        dx = x[j] - center[j]
        total += prior[j] * dx * dx
    return total


@numba.njit(cache=True)
def _chain_jacobian(x, positions, frames, jac) -> None:
    """d landmark / d angle (9, 9), in place: rows (landmark 1..3, xyz), columns (joint, dof)."""
    jac[:] = 0.0
    axis = np.empty(3)
    for k in range(3):
        parent = frames[k]
        ca, sa = math.cos(x[3 * k]), math.sin(x[3 * k])
        for d in range(3):
            # Abduction about the parent's z, flexion about the parent's y turned by
            # the abduction, twist about the joint's own x.
            for i in range(3):
                if d == 0:
                    axis[i] = parent[i, 2]
                elif d == 1:
                    axis[i] = parent[i, 1] * ca - parent[i, 0] * sa
                else:
                    axis[i] = frames[k + 1][i, 0]
            col = 3 * k + d
            for m in range(k, 3):  # landmark m + 1 moves with joint k iff k <= m
                lx = positions[m + 1, 0] - positions[k, 0]
                ly = positions[m + 1, 1] - positions[k, 1]
                lz = positions[m + 1, 2] - positions[k, 2]
                jac[3 * m + 0, col] = axis[1] * lz - axis[2] * ly
                jac[3 * m + 1, col] = axis[2] * lx - axis[0] * lz
                jac[3 * m + 2, col] = axis[0] * ly - axis[1] * lx


@numba.njit(cache=True)
def _solve_spd(a, b, out) -> None:
    """Solve a (n, n) symmetric positive definite system a out = b by Cholesky (a is overwritten)."""
    n = a.shape[0]
    for j in range(n):
        s = a[j, j]
        for k in range(j):
            s -= a[j, k] * a[j, k]
        s = math.sqrt(s)
        a[j, j] = s
        for i in range(j + 1, n):
            t = a[i, j]
            for k in range(j):
                t -= a[i, k] * a[j, k]
            a[i, j] = t / s
    for i in range(n):
        t = b[i]
        for k in range(i):
            t -= a[i, k] * out[k]
        out[i] = t / a[i, i]
    for i in range(n - 1, -1, -1):
        t = out[i]
        for k in range(i + 1, n):
            t -= a[k, i] * out[k]
        out[i] = t / a[i, i]


@numba.njit(cache=True)
def _constrained_step(hess, grad, fixed, pinned, work, rhs, step) -> None:
    """Newton step with the ``fixed`` DoFs moved by ``pinned`` and the rest solved for, in place."""
    n = hess.shape[0]
    for i in range(n):
        if fixed[i]:
            rhs[i] = 0.0
        else:
            t = grad[i]
            for j in range(n):
                t += hess[i, j] * pinned[j]
            rhs[i] = -t
        for j in range(n):
            work[i, j] = hess[i, j] if not (fixed[i] or fixed[j]) else 0.0
        if fixed[i]:
            work[i, i] = 1.0
    _solve_spd(work, rhs, step)
    for i in range(n):
        step[i] += pinned[i]


@numba.njit(cache=True)
def solve_chains(x0, targets, base_offsets, base_rotations, lengths, lower, upper, prior, center,
                 iterations, rtol):
    """Fit every chain: x0 (N, C, 9) start, targets (N, C, 3, 3) -> angles, landmarks (N, C, 4, 3), costs (N, C).

    ``base_offsets`` (C, 3), ``base_rotations`` (C, 3, 3), ``lengths`` (C, 3),
    ``lower`` / ``upper`` (C, 9); ``prior`` and ``center`` (N, C, 9) are the
    quadratic prior's weights and where it pulls.
    """
    n, c = x0.shape[0], x0.shape[1]
    x = x0.copy()
    positions = np.empty((n, c, 4, 3))
    frames = np.empty((n, c, 4, 3, 3))
    cost = np.empty((n, c))
    damping = np.full((n, c), 1e-3)
    steps = np.zeros((n, c, 9))
    for f in range(n):
        for h in range(c):
            _chain_forward(x[f, h], base_offsets[h], base_rotations[h], lengths[h], positions[f, h], frames[f, h])
            cost[f, h] = _chain_cost(x[f, h], positions[f, h], targets[f, h], prior[f, h], center[f, h])

    jac = np.empty((9, 9))
    hess = np.empty((9, 9))
    work = np.empty((9, 9))
    grad = np.empty(9)
    rhs = np.empty(9)
    residual = np.empty(9)
    fixed = np.zeros(9, dtype=np.bool_)
    pinned = np.zeros(9)
    candidate = np.empty(9)
    c_positions = np.empty((4, 3))
    c_frames = np.empty((4, 3, 3))
    for _ in range(iterations):
        converged = True
        for f in range(n):
            for h in range(c):
                xs, lo, hi, w = x[f, h], lower[h], upper[h], prior[f, h]
                _chain_jacobian(xs, positions[f, h], frames[f, h], jac)
                for m in range(3):
                    for i in range(3):
                        residual[3 * m + i] = positions[f, h, m + 1, i] - targets[f, h, m, i]
                for j in range(9):
                    g = w[j] * (xs[j] - center[f, h, j])
                    for r in range(9):
                        g += jac[r, j] * residual[r]
                    grad[j] = g
                for i in range(9):
                    for j in range(i, 9):
                        s = 0.0
                        for r in range(9):
                            s += jac[r, i] * jac[r, j]
                        hess[i, j] = s
                        hess[j, i] = s
                for j in range(9):
                    hess[j, j] += w[j] + damping[f, h] * (hess[j, j] + w[j])
                # Active set: a DoF on a bound whose descent points outward stays put.
                for j in range(9):
                    fixed[j] = (xs[j] <= lo[j] + _BOUND_TOL and grad[j] > 0) or (
                        xs[j] >= hi[j] - _BOUND_TOL and grad[j] < 0)
                    pinned[j] = 0.0
                step = steps[f, h]
                _constrained_step(hess, grad, fixed, pinned, work, rhs, step)
                # DoFs the step drives through a bound stop there; the others re-solve.
                clipped = False
                for j in range(9):
                    target = xs[j] + step[j]
                    if target < lo[j] or target > hi[j]:
                        clipped = True
                        fixed[j] = True
                        pinned[j] = min(max(target, lo[j]), hi[j]) - xs[j]
                if clipped:
                    _constrained_step(hess, grad, fixed, pinned, work, rhs, step)
                # The damped step's promise, scaled back up by the damping.
                promise = 0.0
                for j in range(9):
                    promise -= 0.5 * grad[j] * step[j]
                promise *= 1.0 + damping[f, h]
                if promise > rtol * cost[f, h] + 1e-12:
                    converged = False
        if converged:
            break
        for f in range(n):
            for h in range(c):
                xs, lo, hi = x[f, h], lower[h], upper[h]
                for j in range(9):
                    candidate[j] = min(max(xs[j] + steps[f, h, j], lo[j]), hi[j])
                _chain_forward(candidate, base_offsets[h], base_rotations[h], lengths[h], c_positions, c_frames)
                c_cost = _chain_cost(candidate, c_positions, targets[f, h], prior[f, h], center[f, h])
                if c_cost < cost[f, h]:
                    xs[:] = candidate
                    positions[f, h] = c_positions
                    frames[f, h] = c_frames
                    cost[f, h] = c_cost
                    damping[f, h] = max(damping[f, h] * 0.2, _MIN_DAMPING)
                else:
                    damping[f, h] = min(damping[f, h] * 10.0, _MAX_DAMPING)
    return x, positions, cost

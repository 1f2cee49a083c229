"""Controllers shared by every task env.

* :class:`PalmVelocityController` -- a palm twist (world frame) becomes root joint
  velocities by damped least squares (DLS) on the palm site's Jacobian over the
  root joints. One code path serves the flying hands (6 root joints: 3 slides, 3
  hinges) and the arm-mounted hand (6 arm joints).
  :class:`DampedLeastSquares` is that solve alone (the action codec uses it).
* :func:`solve_pose_ik` -- DLS inverse kinematics to a site pose (the arm's start pose).

The teleop target filter lives in :mod:`manyhands.filters`, the teleop PD law in
:mod:`manyhands.sim.teleop_driver`.
"""

from __future__ import annotations

import math

import mujoco
import numpy as np


def dls_solve(jac: np.ndarray, err: np.ndarray, damping: float) -> np.ndarray:
    """Joint step ``dq = J^T (J J^T + damping^2 I)^-1 err`` (damped least squares)."""
    jjt = jac @ jac.T
    jjt.flat[:: jjt.shape[0] + 1] += damping * damping
    return jac.T @ np.linalg.solve(jjt, err)


# Damping of the palm twist -> root velocity solve: small next to the Jacobian's
# singular values away from singularities, so it only bites near them.
PALM_DLS_DAMPING = 0.01


class DampedLeastSquares:
    """``dq = J^T (J J^T + d^2 I)^-1 w`` for a (6, n) Jacobian, and its inverse.

    Every buffer is allocated once, and the small products and the 6 x 6 solve
    go through MuJoCo's own routines, which cost less per call than numpy's at
    this size (this runs every control step).
    """

    def __init__(self, damping: float = PALM_DLS_DAMPING) -> None:
        self.damping = float(damping)
        self._jjt = np.empty((6, 6))
        self._reg = np.eye(6) * self.damping**2
        self._x = np.empty(6)

    def solve(self, jac: np.ndarray, twist: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """Joint velocities (n,) that best produce ``twist`` (6,) through ``jac`` (6, n); ``out``: an (n,) float64 buffer."""
        if jac.dtype != np.float64 or not jac.flags.c_contiguous:
            jac = np.ascontiguousarray(jac, dtype=np.float64)  # MuJoCo's routines take dense float64
        if twist.dtype != np.float64 or not twist.flags.c_contiguous:
            twist = np.ascontiguousarray(twist, dtype=np.float64)
        jjt = self._jjt
        mujoco.mju_mulMatMatT(jjt, jac, jac)
        jjt += self._reg
        mujoco.mju_cholFactor(jjt, 0.0)
        mujoco.mju_cholSolve(self._x, jjt, twist)
        if out is None:
            out = np.empty(jac.shape[1])
        mujoco.mju_mulMatTVec(out, jac, self._x)
        return out

    def twist_for(self, jac: np.ndarray, dq: np.ndarray) -> np.ndarray:
        """The twist whose :meth:`solve` image is ``dq`` (exactly when the square ``jac`` is regular)."""
        # solve maps w -> J^T (J J^T + d^2 I)^-1 w; invert it: w = (J J^T + d^2 I) J^-T dq.
        try:
            x = np.linalg.solve(jac.T, dq)
        except np.linalg.LinAlgError:  # a singular palm Jacobian: the least-squares twist
            x = np.linalg.lstsq(jac.T, dq, rcond=None)[0]
        return jac @ (jac.T @ x) + self.damping**2 * x


class PalmVelocityController:
    """Maps a palm twist ``[v (m/s), w (rad/s)]`` in the world frame to root joint velocities.

    ``dof_ids`` are the velocity indices of the root joints (all 1-DoF); the
    solve is :class:`DampedLeastSquares` on the palm site's Jacobian.
    """

    def __init__(
        self, model: mujoco.MjModel, site_id: int, dof_ids: np.ndarray, damping: float = PALM_DLS_DAMPING
    ) -> None:
        self.model = model
        self.site_id = int(site_id)
        self.dof_ids = np.asarray(dof_ids, dtype=np.intp)
        self.dls = DampedLeastSquares(damping)
        self.damping = self.dls.damping
        self._jac = np.zeros((6, model.nv))
        self._jacp, self._jacr = self._jac[:3], self._jac[3:]
        # A contiguous block of DoFs is sliced (a view) instead of gathered.
        d = self.dof_ids
        self._cols = slice(int(d[0]), int(d[-1]) + 1) if np.all(np.diff(d) == 1) else d
        self._root_jac = np.zeros((6, len(d)))
        self._root_cols = self._jac[:, self._cols] if isinstance(self._cols, slice) else None  # a view, made once

    def jacobian(self, data: mujoco.MjData) -> np.ndarray:
        """Palm Jacobian (6, n): rows linear then angular velocity, columns the root DoFs.

        The array is this controller's buffer, overwritten by the next call (copy it to keep it).
        """
        mujoco.mj_jacSite(self.model, data, self._jacp, self._jacr, self.site_id)
        np.copyto(self._root_jac, self._root_cols if self._root_cols is not None else self._jac[:, self._cols])
        return self._root_jac

    def joint_velocity(
        self,
        data: mujoco.MjData,
        twist: np.ndarray,
        jac: np.ndarray | None = None,
        out: np.ndarray | None = None,
    ) -> np.ndarray:
        """Root joint velocities that best produce ``twist`` ((6,), linear then angular) at the palm site.

        ``jac``: the palm Jacobian if already known (else computed from ``data``);
        ``out``: an (n,) float64 array to write into (a new one by default).
        """
        return self.dls.solve(self.jacobian(data) if jac is None else jac, twist, out)


def orientation_error(target_quat: np.ndarray, current_quat: np.ndarray) -> np.ndarray:
    """Rotation vector (world frame) that turns ``current_quat`` into ``target_quat``."""
    conj = np.empty(4)
    mujoco.mju_negQuat(conj, current_quat)
    diff = np.empty(4)
    mujoco.mju_mulQuat(diff, target_quat, conj)
    err = np.empty(3)
    mujoco.mju_quat2Vel(err, diff, 1.0)
    return err


def solve_pose_ik(
    model: mujoco.MjModel,
    site_id: int,
    qpos_ids: np.ndarray,
    dof_ids: np.ndarray,
    target_pos: np.ndarray,
    target_quat: np.ndarray | None,
    q_init: np.ndarray,
    iterations: int = 300,
    damping: float = 0.1,
    tolerance: float = 1e-5,
    qpos_base: np.ndarray | None = None,
    rest_gain: float = 0.1,
) -> tuple[np.ndarray, float]:
    """DLS inverse kinematics: joint values (of ``qpos_ids``) that put the site at a pose.

    ``target_quat`` None solves for position only; with an orientation, the
    position is solved first (a full-pose start far away can wind the joints up).
    The null space pulls towards ``q_init`` (``rest_gain``), so of the many arm
    poses the one nearest the start wins. Joint limits are respected by clipping.
    Uses a scratch ``MjData`` (``qpos_base`` for the other joints); returns the
    solution and the final error norm.
    """
    data = mujoco.MjData(model)
    if qpos_base is not None:
        data.qpos[:] = qpos_base
    q_rest = np.array(q_init, dtype=float)
    q = q_rest.copy()
    jnt = model.dof_jntid[dof_ids]
    limited = model.jnt_limited[jnt].astype(bool)
    lo = np.where(limited, model.jnt_range[jnt, 0], -np.inf)
    hi = np.where(limited, model.jnt_range[jnt, 1], np.inf)
    jacp, jacr = np.zeros((3, model.nv)), np.zeros((3, model.nv))
    site_quat = np.empty(4)
    target_pos = np.asarray(target_pos, dtype=float)
    # Phases: (orientation target, iterations, null-space gain); the last one
    # refines without the pull to the start, which the damping lets leak in.
    phases = [(None, iterations // 3, rest_gain)] if target_quat is not None else []
    phases += [(target_quat, iterations, rest_gain), (target_quat, iterations // 3, 0.0)]
    err_norm = math.inf
    eye = np.eye(len(q))
    for quat, n_iter, gain in phases:
        for _ in range(n_iter):
            data.qpos[qpos_ids] = q
            mujoco.mj_kinematics(model, data)
            mujoco.mj_comPos(model, data)
            mujoco.mj_jacSite(model, data, jacp, jacr, site_id)
            err = [target_pos - data.site_xpos[site_id]]
            rows = [jacp[:, dof_ids]]
            if quat is not None:
                mujoco.mju_mat2Quat(site_quat, data.site_xmat[site_id])
                err.append(orientation_error(np.asarray(quat, dtype=float), site_quat))
                rows.append(jacr[:, dof_ids])
            e = np.concatenate(err)
            err_norm = float(np.linalg.norm(e))
            if err_norm < tolerance:
                break
            jac = np.vstack(rows)
            jjt = jac @ jac.T
            jjt.flat[:: jjt.shape[0] + 1] += damping * damping
            pinv = jac.T @ np.linalg.inv(jjt)
            dq = pinv @ e + (eye - pinv @ jac) @ (gain * (q_rest - q))
            q = np.clip(q + dq, lo, hi)
    return q, err_norm

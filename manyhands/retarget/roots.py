"""Root joints of a retargeted hand: a flying hand's slides and Euler hinges, an arm-mounted hand's arm IK.

Every hand's root body frame *is* the human wrist frame. A flying root's joints
(three slides, then x-y-z hinges: :func:`manyhands.geometry.mat_to_euler_xyz`)
place it at a pose directly; :class:`ArmIK` reaches a root pose through damped
least-squares IK of an arm's six joints alone. (The offline translation solves an
arm-mounted hand's arm and fingers as one chain instead, so that limits and reach trade
off against the keypoints and the arm stays on its start branch:
:mod:`manyhands.retarget.trajectory`.)
"""

from __future__ import annotations

import mujoco
import numpy as np

from manyhands.geometry import mat_to_euler_xyz, mat_to_quat, quat_to_mat
from manyhands.retarget.kinematics import HandKinematics
from manyhands.robots.base import RobotHand


def flying_root_qpos(kin: HandKinematics, root_pos: np.ndarray, root_rot: np.ndarray) -> np.ndarray:
    """Root joint values (T, 6) of a flying hand (3 slides, then x-y-z hinges) placing its root body at the poses."""
    kin.reset()
    body = kin.model.body(kin.hand.root_body).id
    # The root joints act in the root body's rest frame (its pos/quat in the world).
    p0 = kin.model.body_pos[body].copy()
    r0 = quat_to_mat(kin.model.body_quat[body])
    slides = (root_pos - p0) @ r0
    angles = mat_to_euler_xyz(np.einsum("ji,tjk->tik", r0, root_rot))
    # Unwrap so the hinge angles are continuous over time (no 2 pi jumps).
    return np.concatenate([slides, np.unwrap(angles, axis=0)], axis=1)


def _rotation_error(target: np.ndarray, current: np.ndarray) -> np.ndarray:
    """World-frame rotation vector taking ``current`` to ``target``."""
    quat = mat_to_quat(target @ current.T)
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

"""Compiled keypoint kinematics of a hand below its root body: site positions and Jacobians over the free joints.

The per-frame solver evaluates forward kinematics and a keypoint Jacobian a few
times a frame. Through MuJoCo that is ``mj_kinematics`` + ``mj_comPos`` + one
``mj_jacSite`` per site, each a Python call: most of a live frame's time went to
call overhead, not arithmetic. :class:`KinematicTree` copies the part of the
model that matters (the root body's subtree: body offsets, hinge and slide axes,
keypoint sites) into flat arrays once, and one compiled call (numba,
``cache=True``, as :mod:`manyhands.hand.chain_solver`) returns every site's
position and the Jacobian over the free vector ``x`` (``q = E x + c``).

It follows ``mj_kinematics`` exactly (a joint moves by ``q - qpos0``; a hinge
turns about its anchor), in the frame of the root body at ``qpos0`` -- the frame
the finger problem works in -- so its results match MuJoCo's to round-off
(checked in the tests). Joints of the subtree that are not optimized stay at
``qpos0`` and so move nothing.
"""

from __future__ import annotations

import math

import mujoco
import numba
import numpy as np

from manyhands.errors import UserError

_SLIDE, _HINGE = 0, 1


class KinematicTree:
    """Flat arrays of a hand's root subtree for :func:`tree_kinematics`."""

    def __init__(
        self,
        model: mujoco.MjModel,
        root_body: int,
        joint_qpos_adr: np.ndarray,
        expand: np.ndarray,
        offset: np.ndarray,
        site_ids: np.ndarray,
    ) -> None:
        # Bodies of the subtree, parents first (MuJoCo numbers a parent before its children).
        inside = {root_body: 0}
        bodies = [root_body]
        for b in range(root_body + 1, model.nbody):
            if int(model.body_parentid[b]) in inside:
                inside[b] = len(bodies)
                bodies.append(b)
        nb = len(bodies)
        self.parent = np.array([-1] + [inside[int(model.body_parentid[b])] for b in bodies[1:]], dtype=np.int64)
        self.body_pos = np.zeros((nb, 3))
        self.body_rot = np.zeros((nb, 3, 3))
        self.body_rot[0] = np.eye(3)  # the root body's own offset is the frame itself
        for k, b in enumerate(bodies[1:], start=1):
            self.body_pos[k] = model.body_pos[b]
            rot = np.empty(9)
            mujoco.mju_quat2Mat(rot, model.body_quat[b])
            self.body_rot[k] = rot.reshape(3, 3)
        # Optimized joints of the subtree, body by body in MuJoCo's order.
        q_of = {int(adr): i for i, adr in enumerate(joint_qpos_adr)}
        joints = [
            j
            for b in bodies
            for j in range(int(model.body_jntadr[b]), int(model.body_jntadr[b] + model.body_jntnum[b]))
            if int(model.jnt_qposadr[j]) in q_of
        ]
        if len(joints) != len(q_of):
            raise UserError("KinematicTree: every optimized joint must lie in the root body's subtree")
        kinds = {int(mujoco.mjtJoint.mjJNT_SLIDE): _SLIDE, int(mujoco.mjtJoint.mjJNT_HINGE): _HINGE}
        self.jnt_body = np.array([inside[int(model.jnt_bodyid[j])] for j in joints], dtype=np.int64)
        self.jnt_type = np.array([kinds[int(model.jnt_type[j])] for j in joints], dtype=np.int64)
        self.jnt_axis = np.array([model.jnt_axis[j] for j in joints], dtype=float).reshape(-1, 3)
        self.jnt_pos = np.array([model.jnt_pos[j] for j in joints], dtype=float).reshape(-1, 3)
        self.jnt_q = np.array([q_of[int(model.jnt_qposadr[j])] for j in joints], dtype=np.int64)
        self.jnt_q0 = np.array([model.qpos0[model.jnt_qposadr[j]] for j in joints], dtype=float)
        self.site_body = np.array([inside[int(model.site_bodyid[s])] for s in site_ids], dtype=np.int64)
        self.site_pos = np.array([model.site_pos[s] for s in site_ids], dtype=float).reshape(-1, 3)
        # Which joints move which site: those on the site body's path to the root.
        self.depends = np.zeros((len(site_ids), len(joints)), dtype=np.bool_)
        for s, body in enumerate(self.site_body):
            path = set()
            while body >= 0:
                path.add(int(body))
                body = self.parent[body]
            self.depends[s] = [int(jb) in path for jb in self.jnt_body]
        self.expand = np.ascontiguousarray(expand, dtype=float)
        self.offset = np.ascontiguousarray(offset, dtype=float)
        for value in vars(self).values():
            value.flags.writeable = False
        self.n_sites = len(site_ids)

    def arrays(self) -> tuple:
        """The arguments of :func:`tree_kinematics` after ``x``, in its order."""
        return (
            self.expand, self.offset, self.parent, self.body_pos, self.body_rot, self.jnt_body, self.jnt_type,
            self.jnt_axis, self.jnt_pos, self.jnt_q, self.jnt_q0, self.site_body, self.site_pos, self.depends,
        )

    def positions(self, x: np.ndarray) -> np.ndarray:
        """Site positions (K, 3) in the root body's rest frame at free vector x."""
        pos = np.empty((self.n_sites, 3))
        jac = np.empty((0, len(x)))
        root = np.empty(3)
        tree_kinematics(np.ascontiguousarray(x, dtype=float), *self.arrays(), pos, jac, root, False)
        return pos

    def positions_and_jacobian(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Site positions (K, 3), their Jacobian (3K, n_free) and the root body's position (3,), rest frame."""
        pos = np.empty((self.n_sites, 3))
        jac = np.empty((3 * self.n_sites, len(x)))
        root = np.empty(3)
        tree_kinematics(np.ascontiguousarray(x, dtype=float), *self.arrays(), pos, jac, root, True)
        return pos, jac, root


@numba.njit(cache=True)
def _rotate_local(rot, axis, angle, out):
    """``out = rot @ R(axis, angle)``: a frame turned about one of its own (unit) axes (Rodrigues)."""
    c, s = math.cos(angle), math.sin(angle)
    t = 1.0 - c
    x, y, z = axis[0], axis[1], axis[2]
    r00, r01, r02 = c + x * x * t, x * y * t - z * s, x * z * t + y * s
    r10, r11, r12 = y * x * t + z * s, c + y * y * t, y * z * t - x * s
    r20, r21, r22 = z * x * t - y * s, z * y * t + x * s, c + z * z * t
    for i in range(3):
        a0, a1, a2 = rot[i, 0], rot[i, 1], rot[i, 2]
        out[i, 0] = a0 * r00 + a1 * r10 + a2 * r20
        out[i, 1] = a0 * r01 + a1 * r11 + a2 * r21
        out[i, 2] = a0 * r02 + a1 * r12 + a2 * r22


@numba.njit(cache=True)
def tree_kinematics(
    x, expand, offset, parent, body_pos, body_rot, jnt_body, jnt_type, jnt_axis, jnt_pos, jnt_q, jnt_q0,
    site_body, site_pos, depends, out_pos, out_jac, out_root, want_jacobian,
):
    """Site positions into ``out_pos`` (K, 3), with ``want_jacobian`` their Jacobian over x into ``out_jac``
    (3K, n_free), and the root body's position into ``out_root`` (3,); all in the root body's rest frame."""
    # Scalar loops throughout: numba hands 3x3 products to BLAS, whose per-call cost dominated.
    n_q, n_x = expand.shape
    q = offset.copy()
    for i in range(n_q):
        for k in range(n_x):
            if expand[i, k] != 0.0:
                q[i] += expand[i, k] * x[k]
    nb, nj = parent.shape[0], jnt_body.shape[0]
    xpos = np.empty((nb, 3))
    xrot = np.empty((nb, 3, 3))
    anchor = np.empty((nj, 3))
    axis = np.empty((nj, 3))
    turned = np.empty((3, 3))
    j = 0
    for b in range(nb):
        p = parent[b]
        if p < 0:
            xpos[b] = body_pos[b]
            xrot[b] = body_rot[b]
        else:
            for i in range(3):
                xpos[b, i] = xpos[p, i] + xrot[p, i, 0] * body_pos[b, 0] + xrot[p, i, 1] * body_pos[b, 1] \
                    + xrot[p, i, 2] * body_pos[b, 2]
                for k in range(3):
                    xrot[b, i, k] = xrot[p, i, 0] * body_rot[b, 0, k] + xrot[p, i, 1] * body_rot[b, 1, k] \
                        + xrot[p, i, 2] * body_rot[b, 2, k]
        while j < nj and jnt_body[j] == b:
            for i in range(3):
                anchor[j, i] = xpos[b, i] + xrot[b, i, 0] * jnt_pos[j, 0] + xrot[b, i, 1] * jnt_pos[j, 1] \
                    + xrot[b, i, 2] * jnt_pos[j, 2]
                axis[j, i] = xrot[b, i, 0] * jnt_axis[j, 0] + xrot[b, i, 1] * jnt_axis[j, 1] \
                    + xrot[b, i, 2] * jnt_axis[j, 2]
            move = q[jnt_q[j]] - jnt_q0[j]
            if jnt_type[j] == 0:  # slide
                for i in range(3):
                    xpos[b, i] += axis[j, i] * move
            else:  # hinge about its anchor, as mj_kinematics: local-axis rotation, then re-anchor
                _rotate_local(xrot[b], jnt_axis[j], move, turned)
                xrot[b] = turned
                for i in range(3):
                    xpos[b, i] = anchor[j, i] - (turned[i, 0] * jnt_pos[j, 0] + turned[i, 1] * jnt_pos[j, 1]
                                                 + turned[i, 2] * jnt_pos[j, 2])
            j += 1
    out_root[:] = xpos[0]
    ns = site_body.shape[0]
    for s in range(ns):
        b = site_body[s]
        for i in range(3):
            out_pos[s, i] = xpos[b, i] + xrot[b, i, 0] * site_pos[s, 0] + xrot[b, i, 1] * site_pos[s, 1] \
                + xrot[b, i, 2] * site_pos[s, 2]
    if not want_jacobian:
        return
    out_jac[:, :] = 0.0
    for s in range(ns):
        for k in range(nj):
            if not depends[s, k]:
                continue
            if jnt_type[k] == 0:
                c0, c1, c2 = axis[k, 0], axis[k, 1], axis[k, 2]
            else:
                d0 = out_pos[s, 0] - anchor[k, 0]
                d1 = out_pos[s, 1] - anchor[k, 1]
                d2 = out_pos[s, 2] - anchor[k, 2]
                c0 = axis[k, 1] * d2 - axis[k, 2] * d1
                c1 = axis[k, 2] * d0 - axis[k, 0] * d2
                c2 = axis[k, 0] * d1 - axis[k, 1] * d0
            row = jnt_q[k]  # the joint's column over q, spread onto x through E
            for m in range(n_x):
                e = expand[row, m]
                if e != 0.0:
                    out_jac[3 * s, m] += c0 * e
                    out_jac[3 * s + 1, m] += c1 * e
                    out_jac[3 * s + 2, m] += c2 * e

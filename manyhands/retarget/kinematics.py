"""A lean MuJoCo kinematics wrapper for one hand: joint vectors, keypoint positions, analytic Jacobians.

Retargeting optimizes over a hand's *free* joints only: every joint listed in
:attr:`RobotHand.couplings` follows its master (``q_joint = m q_master + offset``),
so the SVH's 20 finger joints reduce to its 9 actuated DoF and Adroit's J0 joints
follow J1. The wrapper keeps that as one affine map ``q = E x + c`` from the free
vector ``x`` to the full joint vector ``q`` (root joints then finger joints, the
hand's order), so a result always respects the couplings exactly.

Keypoint Jacobians come from MuJoCo: ``mj_kinematics`` places the bodies and sites,
``mj_comPos`` refreshes the joint motion axes (``cdof``) and subtree centres that
``mj_jacSite`` reads -- ``mj_jacSite`` after ``mj_kinematics`` alone would use stale
axes. The column map ``E`` turns MuJoCo's (3, nv) Jacobian into one over ``x``
with a single matrix product. Everything runs on a private ``MjData``, so one
instance per thread; none is shared.
"""

from __future__ import annotations

from collections.abc import Sequence

import mujoco
import numpy as np

from manyhands.errors import UserError
from manyhands.retarget.clearance import OBSTACLE_TYPE, ObstacleGeom, add_obstacles, geom_parts
from manyhands.robots.base import RobotHand

# Sites on the root body at its origin and at ``frame_length`` along each of its axes: matched to the
# wrist pose's four points, they make an arm-mounted hand's wrist pose keypoint rows like any other.
WRIST_FRAME_SITES = ("wrist_frame_o", "wrist_frame_x", "wrist_frame_y", "wrist_frame_z")


def wrist_frame_offsets(length: float) -> np.ndarray:
    """The four wrist-frame points (4, 3) in the root body's frame: its origin, then ``length`` along x, y, z."""
    return np.vstack([np.zeros(3), length * np.eye(3)])


def _resolve_couplings(hand: RobotHand, names: Sequence[str]) -> dict[str, tuple[str, float, float]]:
    """Map every coupled joint to (free master, multiplier, offset), following chains of couplings."""
    direct = {c.joint: (c.master, float(c.multiplier), float(c.offset)) for c in hand.couplings}
    resolved: dict[str, tuple[str, float, float]] = {}
    for joint, (master, mult, off) in direct.items():
        seen = {joint}
        # A master may itself follow another joint: compose the affine maps.
        while master in direct:
            if master in seen:
                raise UserError(f"hand {hand.name!r}: coupling cycle through {master!r}")
            seen.add(master)
            m2, mult2, off2 = direct[master]
            master, mult, off = m2, mult * mult2, mult * off2 + off
        if joint in names and master not in names:
            raise UserError(
                f"hand {hand.name!r}: joint {joint!r} follows {master!r}, which is not optimized"
            )
        resolved[joint] = (master, mult, off)
    return resolved


class HandKinematics:
    """Keypoint forward kinematics and Jacobians of one hand over its free (uncoupled) joints."""

    def __init__(
        self,
        hand: RobotHand,
        sites: Sequence[str],
        include_root: bool = False,
        root_slack: float = 0.0,
        obstacles: tuple[int, Sequence[ObstacleGeom], float] | None = None,
        frame_length: float = 0.0,
        rotation_slack: float = 0.0,
    ) -> None:
        self.hand = hand
        # obstacles = (number of bodies, geoms, margin): mocap copies of an object
        # beside the hand, for the clearance rows (see manyhands.retarget.clearance).
        self.obstacle_mocap = np.zeros(0, dtype=int)
        self._moves, self._collided_at = 0, -1  # state changes so far; the one the contacts are of
        if obstacles is None and frame_length <= 0:
            self.model = hand.compile()
        else:
            spec = hand.spec.copy()
            if frame_length > 0:  # the WRIST_FRAME_SITES, for wrist pose rows (see wrist_frame_offsets)
                root_body = spec.body(hand.root_body)
                for name, pos in zip(WRIST_FRAME_SITES, wrist_frame_offsets(frame_length), strict=True):
                    root_body.add_site(name=name, pos=pos.tolist(), group=5)
            names = add_obstacles(spec, obstacles[0], obstacles[1], obstacles[2]) if obstacles is not None else []
            self.model = spec.compile()
            if obstacles is not None:
                self.obstacle_mocap = np.array([self.model.body(n).mocapid[0] for n in names], dtype=int)
                self._is_obstacle = self.model.geom_contype == OBSTACLE_TYPE
                # Each robot geom's hand part (clearance.HAND_PARTS), for a clearance required per part.
                self.geom_part = geom_parts(self.model, hand)
        self.data = mujoco.MjData(self.model)
        self.include_root = include_root
        m = self.model
        # root_slack > 0: the flying root's translations join the free joints, within
        # +-root_slack of the rest pose (the palm may shift off the wrist anchor).
        # rotation_slack > 0: its x-y-z Euler hinges join them too, within +-rotation_slack
        # of the rest pose: the root turns about the wrist by Rx(a) Ry(b) Rz(c) in its rest
        # frame, the same hinges the flying root is driven by, so nothing new to keep in step.
        self.slide_names: tuple[str, ...] = ()
        self.turn_names: tuple[str, ...] = ()
        if root_slack > 0:
            self.slide_names = self._flying_root_joints(mujoco.mjtJoint.mjJNT_SLIDE, include_root, "root slack")
        if rotation_slack > 0:
            self.turn_names = self._flying_root_joints(mujoco.mjtJoint.mjJNT_HINGE, include_root, "rotation slack")
        self.joint_names: tuple[str, ...] = (
            (tuple(hand.root_joints) if include_root else ()) + self.slide_names + self.turn_names
            + tuple(hand.all_finger_joints)
        )
        coupled = _resolve_couplings(hand, self.joint_names)
        self.free_names: tuple[str, ...] = tuple(j for j in self.joint_names if j not in coupled)
        free_index = {name: i for i, name in enumerate(self.free_names)}
        n, nf = len(self.joint_names), len(self.free_names)

        # q = E x + c over the joints we own; the hand's other joints stay at qpos0.
        self.expand = np.zeros((n, nf))
        self.offset = np.zeros(n)
        for i, name in enumerate(self.joint_names):
            if name in coupled:
                master, mult, off = coupled[name]
                self.expand[i, free_index[master]] = mult
                self.offset[i] = off
            else:
                self.expand[i, free_index[name]] = 1.0
        self.free_index = np.array([self.joint_names.index(name) for name in self.free_names], dtype=int)

        joints = [m.joint(name) for name in self.joint_names]
        scalar = (int(mujoco.mjtJoint.mjJNT_HINGE), int(mujoco.mjtJoint.mjJNT_SLIDE))
        bad = [j.name for j in joints if int(m.jnt_type[j.id]) not in scalar]
        if bad:
            raise UserError(f"hand {hand.name!r}: only hinge and slide joints can be retargeted, not {bad}")
        self.qpos_adr = np.array([j.qposadr[0] for j in joints], dtype=int)
        dof_adr = np.array([j.dofadr[0] for j in joints], dtype=int)
        # MuJoCo's (3, nv) Jacobian @ dof_expand = the Jacobian over x.
        self.dof_expand = np.zeros((m.nv, nf))
        self.dof_expand[dof_adr] = self.expand

        self.lower, self.upper = self._free_bounds(joints)
        for name in self.slide_names:
            k = self.free_names.index(name)
            q0 = m.qpos0[m.joint(name).qposadr[0]]
            self.lower[k], self.upper[k] = q0 - root_slack, q0 + root_slack
        for name in self.turn_names:
            k = self.free_names.index(name)
            q0 = m.qpos0[m.joint(name).qposadr[0]]
            self.lower[k], self.upper[k] = q0 - rotation_slack, q0 + rotation_slack
        self.qpos0 = m.qpos0.copy()
        # Which free joints are finger joints (the rest: root joints or root slack).
        fingers = set(hand.all_finger_joints)
        self.finger_mask = np.array([name in fingers for name in self.free_names], dtype=bool)
        self.site_names = tuple(sites)
        self.site_ids = np.array([m.site(s).id for s in self.site_names], dtype=int)
        self._jac = np.zeros((3 * len(self.site_ids), m.nv))
        self._jac_rows = [self._jac[3 * k : 3 * k + 3] for k in range(len(self.site_ids))]
        self.reset()

    def _flying_root_joints(self, kind: mujoco.mjtJoint, include_root: bool, what: str) -> tuple[str, ...]:
        """The flying root's joints of one kind (slides or hinges), in the hand's order, for a slack."""
        hand, m = self.hand, self.model
        names = tuple(j for j in hand.root_joints if int(m.jnt_type[m.joint(j).id]) == int(kind))
        if include_root or hand.mounting != "flying" or len(names) != 3:
            raise UserError(f"hand {hand.name!r}: {what} needs a flying root solved apart from the fingers")
        return names

    @property
    def n_root_slack(self) -> int:
        """Number of root joints among the free joints as slack (they lead x, before the finger joints)."""
        return len(self.slide_names) + len(self.turn_names)

    @property
    def n_free(self) -> int:
        """Number of optimized (free) joints."""
        return len(self.free_names)

    def _free_bounds(self, joints: list) -> tuple[np.ndarray, np.ndarray]:
        """Box on x: each free joint's range, narrowed so every joint it drives stays in range."""
        lo = np.full(self.n_free, -np.inf)
        hi = np.full(self.n_free, np.inf)
        for i, joint in enumerate(joints):
            if not self.model.jnt_limited[joint.id]:
                continue
            jlo, jhi = self.model.jnt_range[joint.id]
            k = int(np.flatnonzero(self.expand[i])[0])
            mult, off = self.expand[i, k], self.offset[i]
            # jlo <= mult x + off <= jhi, solved for x (the order flips for mult < 0).
            a, b = sorted(((jlo - off) / mult, (jhi - off) / mult))
            lo[k], hi[k] = max(lo[k], a), min(hi[k], b)
        if np.any(lo > hi):
            raise UserError(f"hand {self.hand.name!r}: couplings leave a joint no feasible range")
        return lo, hi

    def reset(self) -> None:
        """Put the private state back at the model's qpos0."""
        self.data.qpos[:] = self.model.qpos0
        mujoco.mj_kinematics(self.model, self.data)
        self._moves += 1

    def full(self, x: np.ndarray) -> np.ndarray:
        """Free vector(s) (..., n_free) -> full joint vector(s) (..., n_joints), couplings applied."""
        return np.asarray(x) @ self.expand.T + self.offset

    def free(self, q: np.ndarray) -> np.ndarray:
        """Full joint vector(s) (..., n_joints) -> the free entries (..., n_free)."""
        return np.asarray(q)[..., self.free_index]

    def clip(self, x: np.ndarray) -> np.ndarray:
        """Project a free vector onto the joint box."""
        return np.minimum(np.maximum(x, self.lower), self.upper)

    def default_free(self) -> np.ndarray:
        """The model's qpos0 as a free vector, projected into the bounds (the cold start)."""
        return self.clip(self.free(self.qpos0[self.qpos_adr]))

    def positions(self, x: np.ndarray) -> np.ndarray:
        """World positions (K, 3) of the sites at free vector ``x`` (also updates the private state)."""
        self.data.qpos[self.qpos_adr] = self.expand @ x + self.offset
        mujoco.mj_kinematics(self.model, self.data)
        self._moves += 1
        return self.data.site_xpos[self.site_ids]

    def jacobian(self) -> np.ndarray:
        """Site Jacobian (3K, n_free) at the state of the last :meth:`positions` call."""
        mujoco.mj_comPos(self.model, self.data)
        for k, site in enumerate(self.site_ids):
            mujoco.mj_jacSite(self.model, self.data, self._jac_rows[k], None, int(site))
        return self._jac @ self.dof_expand

    def set_obstacle_poses(self, pos: np.ndarray, rot: np.ndarray) -> None:
        """Place the obstacle bodies (B, 3) / (B, 3, 3) in the world (takes effect at the next :meth:`positions`)."""
        quat = np.empty(4)
        for k, mocap in enumerate(self.obstacle_mocap):
            self.data.mocap_pos[mocap] = pos[k]
            mujoco.mju_mat2Quat(quat, np.ascontiguousarray(rot[k]).ravel())
            self.data.mocap_quat[mocap] = quat
        self._moves += 1

    def obstacle_distances(self, required: float, jacobian: bool = False) -> tuple[np.ndarray, np.ndarray | None]:
        """Signed distances (n,) of the robot-obstacle contacts closer than ``required`` at the state of the last
        :meth:`positions` call, and with ``jacobian`` their gradients over x (n, n_free)."""
        gap, jac = self.obstacle_gaps(required, jacobian)
        return float(required) - gap, jac

    def obstacle_gaps(
        self, required: float | np.ndarray, jacobian: bool = False
    ) -> tuple[np.ndarray, np.ndarray | None]:
        """Clearance missing (n,) -- ``required`` minus the signed distance, > 0 -- of the robot-obstacle contacts
        closer than required at the state of the last :meth:`positions` call, and with ``jacobian`` the gradients of
        their distances over x (n, n_free). ``required``: one distance, or one per part of
        :data:`~manyhands.retarget.clearance.HAND_PARTS`, for the contacts of that robot part."""
        m, d = self.model, self.data
        # A solver asks twice at one state (the cost of an accepted step, then its
        # Gauss-Newton rows): the contacts of an unmoved state are still good.
        if self._collided_at != self._moves:
            mujoco.mj_collision(m, d)
            self._collided_at = self._moves
        if d.ncon == 0:
            return np.zeros(0), (np.zeros((0, self.n_free)) if jacobian else None)
        contacts = d.contact
        g1, g2 = contacts.geom1, contacts.geom2
        robot = np.where(self._is_obstacle[g1], g2, g1)
        # The normal points from geom1 to geom2: moving the robot's geom along it
        # (as geom2) or against it (as geom1) opens the gap.
        sign = np.where(self._is_obstacle[g1], 1.0, -1.0)
        need = np.asarray(required, dtype=float)
        need = need[self.geom_part[robot]] if need.ndim else np.full(len(robot), float(need))
        close = np.flatnonzero(contacts.dist < need)
        gap = need[close] - contacts.dist[close]
        if not jacobian:
            return gap, None
        mujoco.mj_comPos(m, d)
        jac = np.empty((len(close), self.n_free))
        point_jac = np.zeros((3, m.nv))
        for row, i in enumerate(close):
            mujoco.mj_jac(m, d, point_jac, None, contacts.pos[i], int(m.geom_bodyid[robot[i]]))
            jac[row] = sign[i] * (contacts.frame[i, :3] @ point_jac) @ self.dof_expand
        return gap, jac

    def body_pose(self, body: str) -> tuple[np.ndarray, np.ndarray]:
        """World position (3,) and rotation (3, 3) of a body at the current state."""
        b = self.model.body(body).id
        return self.data.xpos[b].copy(), self.data.xmat[b].reshape(3, 3).copy()

    def body_jacobian(self, body: str) -> tuple[np.ndarray, np.ndarray]:
        """Translational and rotational Jacobians (3, n_free) each of a body's origin at the current state."""
        mujoco.mj_comPos(self.model, self.data)
        jacp = np.zeros((3, self.model.nv))
        jacr = np.zeros((3, self.model.nv))
        mujoco.mj_jacBody(self.model, self.data, jacp, jacr, self.model.body(body).id)
        return jacp @ self.dof_expand, jacr @ self.dof_expand

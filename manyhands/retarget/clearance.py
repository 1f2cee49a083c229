"""Object clearance: where the operator's hand kept clear of the object, the robot hand keeps clear too.

Keypoint retargeting knows nothing of the object, and a robot hand is not the
operator's: its thumb may be longer, its palm bigger. Matching keypoints on the
approach, such a hand sweeps through space the operator's hand passed by (the
SVH's long thumb tips the soup can over before its fingers close). The
clearance term adds to each frame's objective

    w_c * sum_i max(0, c_t - d_i)^2,    c_t = min(clearance, s_t)

over the robot-object contact pairs MuJoCo's collision detection reports within
the margin, where d_i is a pair's signed distance and s_t the distance between
the operator's simulated hand and the object at frame t. Frames where the
operator's hand touches the object (s_t <= 0) carry no term: the grasp, whose
finger targets go into the object, is left to the keypoints.

Per part (``ClearanceConfig.per_part``): the hand is split into its palm and its
fingers (:data:`HAND_PARTS`; a finger is the bodies its joints move), and each
robot part keeps the distance the operator's same part kept, on every frame:
``c_{t,p} = min(clearance, s_{t,p})`` for the pairs of part p, with ``s_{t,p}``
measured at the operator's finger *targets* (:func:`part_distances`). That
distance is negative where a finger's target went into the object, so on a grasp
a robot finger may go as deep as the operator's did and no deeper, and a part the
operator kept off the object (a thumb beside a bottle while the fingers touch it)
stays off it too.

Table clearance (:func:`table_gaps`): every robot hand geom keeps a margin above
the table top, on every frame,

    w_tab * sum_g max(0, m - n . (p_g - o))^2,

with the table top the plane through ``o`` with upward normal ``n`` and ``p_g``
geom g's lowest point along ``n`` (its support point). The track carries that
plane per frame (:attr:`ObjectTrack.table_point`, ``table_normal``; by default
the task scenes' table top, the plane z = 0 of their world). A hand that goes
low beside an object would otherwise be retargeted through the table, and in
the replay the table pushes it back, joints included (the SVH's little-finger
palm segment, which drives its thumb's opposition).

The object enters as an :class:`ObjectTrack`: copies of its collision geoms and
the poses of their bodies per frame, read from the recorded scene. The robot
side (mocap copies of the geoms beside the hand, the contact rows and their
Jacobians) lives in :class:`~manyhands.retarget.kinematics.HandKinematics`.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from manyhands.errors import UserError
from manyhands.hand.skeleton import FINGERS

# Collision bits of the clearance models: robot geoms are found by obstacle
# geoms only, so hand self-contacts and obstacle-obstacle pairs never show up.
ROBOT_AFFINITY = 2
OBSTACLE_TYPE = 2
# How far out the operator's hand-object distance is measured (m): a bigger
# clearance than this is never asked for.
DISTANCE_CAP = 0.05
# The parts of a hand for the per-part clearance: the palm (every hand body no finger joint moves), then the fingers.
HAND_PARTS: tuple[str, ...] = ("palm",) + FINGERS
# The task scenes' table top (manyhands.sim.scene): the plane z = 0 of their world, facing up.
TABLE_POINT = (0.0, 0.0, 0.0)
TABLE_NORMAL = (0.0, 0.0, 1.0)


@dataclass(frozen=True)
class ObstacleGeom:
    """One collision geom of the object, as compiled: its body's index in the track, shape and placement."""

    body: int  # index into ObjectTrack.bodies
    type: int  # mjtGeom
    size: tuple[float, float, float]
    pos: tuple[float, float, float]  # in the body frame
    quat: tuple[float, float, float, float]
    vertices: np.ndarray | None = None  # (N, 3) mesh points in the geom frame (type mesh)


@dataclass
class ObjectTrack:
    """The object over a trajectory (T frames): geoms, body poses (world of the source), the operator's hand distance."""

    bodies: tuple[str, ...]
    geoms: tuple[ObstacleGeom, ...]
    body_pos: np.ndarray  # (T, B, 3)
    body_rot: np.ndarray  # (T, B, 3, 3)
    hand_distance: np.ndarray  # (T,) operator's hand to object, m (<= 0: touching; DISTANCE_CAP: at least that)
    # Where the operator's fingertips touched the object (manyhands.retarget.contacts): the
    # landmarks (fingertips) and per frame the touched surface point (T, F, 3), NaN where not touching.
    contact_landmarks: tuple[str, ...] = ()
    contact_points: np.ndarray | None = None
    # The operator's distance to the object per part of HAND_PARTS (T, P), with the fingers where the keypoints
    # are read (their PD targets by default); None: not measured.
    part_distance: np.ndarray | None = None
    # Per frame and contact landmark the operator's press (T, F, 3): its fingertip at the finger PD targets
    # minus its simulated fingertip, world vectors; zero where not measured.
    contact_press: np.ndarray | None = None
    # The table top per frame, a point on it (T, 3) and its upward unit normal (T, 3), in the track's world;
    # None: the task scenes' (TABLE_POINT, TABLE_NORMAL), as a track read from a task scene has it.
    table_point: np.ndarray | None = None
    table_normal: np.ndarray | None = None

    def __post_init__(self) -> None:
        n = len(self.hand_distance)
        if self.table_point is None:
            self.table_point = np.tile(np.asarray(TABLE_POINT, dtype=float), (n, 1))
        if self.table_normal is None:
            self.table_normal = np.tile(np.asarray(TABLE_NORMAL, dtype=float), (n, 1))
        if self.table_point.shape != (n, 3) or self.table_normal.shape != (n, 3):
            raise UserError("ObjectTrack: table_point and table_normal must be (T, 3) for T frames")
        if not (np.isfinite(self.table_point).all()
                and np.allclose(np.linalg.norm(self.table_normal, axis=1), 1.0, atol=1e-6)):
            raise UserError("ObjectTrack: the table's points must be finite and its normals unit vectors")
        if self.body_pos.shape != (n, len(self.bodies), 3) or self.body_rot.shape != (n, len(self.bodies), 3, 3):
            raise UserError("ObjectTrack: body poses must be (T, B, 3) and (T, B, 3, 3) for T distances")
        if self.contact_points is None:
            self.contact_points = np.full((n, len(self.contact_landmarks), 3), np.nan)
        if self.contact_points.shape != (n, len(self.contact_landmarks), 3):
            raise UserError("ObjectTrack: contact_points must be (T, F, 3) for T frames and F contact landmarks")
        if self.contact_press is None:
            self.contact_press = np.zeros_like(self.contact_points)
        if self.contact_press.shape != self.contact_points.shape or not np.isfinite(self.contact_press).all():
            raise UserError("ObjectTrack: contact_press must be finite and shaped like contact_points (T, F, 3)")
        if any(not 0 <= g.body < len(self.bodies) for g in self.geoms):
            raise UserError("ObjectTrack: a geom names a body the track does not have")
        if self.part_distance is not None and self.part_distance.shape != (n, len(HAND_PARTS)):
            raise UserError(f"ObjectTrack: part_distance must be (T, {len(HAND_PARTS)}), one column per hand part")

    @property
    def n_frames(self) -> int:
        """T."""
        return len(self.hand_distance)

    def contact_goals(self) -> np.ndarray:
        """Where each touching fingertip goes (T, F, 3, NaN where none): the touched point moved by the operator's press."""
        return self.contact_points + self.contact_press

    def required(self, clearance: float) -> np.ndarray:
        """Per frame the clearance the robot must keep (m), NaN where the operator's hand touches the object."""
        need = np.minimum(float(clearance), self.hand_distance)
        return np.where(self.hand_distance > 0, need, np.nan)

    def part_required(self, clearance: float) -> np.ndarray:
        """Per frame and part of :data:`HAND_PARTS` the distance (T, P) the robot's part must keep (m; negative: how
        deep it may go into the object), from the operator's; UserError when the track has no part distances."""
        if self.part_distance is None:
            raise UserError("the object track has no per-part distances of the operator's hand (record them first)")
        return np.minimum(float(clearance), self.part_distance)

    def moved(self, rot: np.ndarray, pos: np.ndarray) -> ObjectTrack:
        """The track with every body pose mapped by p -> rot[t] p + pos[t] (rot (T, 3, 3) or (3, 3), pos (T, 3) or (3,))."""
        rot = np.broadcast_to(rot, (self.n_frames, 3, 3))
        pos = np.broadcast_to(pos, (self.n_frames, 3))
        return ObjectTrack(
            self.bodies, self.geoms,
            np.einsum("tij,tbj->tbi", rot, self.body_pos) + pos[:, None, :],
            np.einsum("tij,tbjk->tbik", rot, self.body_rot),
            self.hand_distance.copy(),
            self.contact_landmarks,
            np.einsum("tij,tfj->tfi", rot, self.contact_points) + pos[:, None, :],  # NaN stays NaN
            None if self.part_distance is None else self.part_distance.copy(),
            np.einsum("tij,tfj->tfi", rot, self.contact_press),  # vectors: turned, not shifted
            np.einsum("tij,tj->ti", rot, self.table_point) + pos,
            np.einsum("tij,tj->ti", rot, self.table_normal),
        )


def obstacle_geoms(model: mujoco.MjModel, geom_ids) -> tuple[tuple[str, ...], tuple[ObstacleGeom, ...]]:
    """The bodies (names) and compiled geoms of ``geom_ids``, ready to be copied into another model."""
    body_ids = sorted({int(model.geom_bodyid[g]) for g in geom_ids})
    index = {b: k for k, b in enumerate(body_ids)}
    geoms = []
    for g in geom_ids:
        vertices = None
        if int(model.geom_type[g]) == int(mujoco.mjtGeom.mjGEOM_MESH):
            mesh = int(model.geom_dataid[g])
            start, count = model.mesh_vertadr[mesh], model.mesh_vertnum[mesh]
            vertices = model.mesh_vert[start : start + count].astype(float).copy()
        geoms.append(ObstacleGeom(
            body=index[int(model.geom_bodyid[g])], type=int(model.geom_type[g]),
            size=tuple(map(float, model.geom_size[g])), pos=tuple(map(float, model.geom_pos[g])),
            quat=tuple(map(float, model.geom_quat[g])), vertices=vertices,
        ))
    return tuple(model.body(b).name for b in body_ids), tuple(geoms)


def add_obstacles(spec: mujoco.MjSpec, n_bodies: int, geoms, margin: float) -> list[str]:
    """Add mocap bodies carrying copies of ``geoms`` to ``spec`` (robot geoms made to collide with them only); their names."""
    for geom in spec.geoms:
        if geom.contype or geom.conaffinity:
            geom.contype, geom.conaffinity, geom.margin = 0, ROBOT_AFFINITY, 0.0
    names = []
    for b in range(n_bodies):
        body = spec.worldbody.add_body(name=f"clearance_obstacle_{b}", mocap=True)
        names.append(body.name)
        for k, g in enumerate(geom for geom in geoms if geom.body == b):
            copy = body.add_geom(
                name=f"clearance_obstacle_{b}_{k}", type=mujoco.mjtGeom(g.type), size=list(g.size),
                pos=list(g.pos), quat=list(g.quat), contype=OBSTACLE_TYPE, conaffinity=0, margin=float(margin),
                group=5,
            )
            if g.vertices is not None:
                mesh = spec.add_mesh(name=f"clearance_obstacle_{b}_{k}_mesh", uservert=g.vertices.ravel().tolist())
                copy.meshname = mesh.name
    return names


def hand_object_distance(
    model: mujoco.MjModel, data: mujoco.MjData, hand_geoms: np.ndarray, object_geoms: np.ndarray, cap: float = DISTANCE_CAP
) -> float:
    """Smallest signed distance (m) between two geom sets at ``data``'s positions, ``cap`` when none is closer.

    Runs MuJoCo's collision detection with the object's margins raised to ``cap``
    (put back before returning); ``data``'s contacts are overwritten.
    """
    part = np.full(model.ngeom, -1, dtype=int)
    part[np.asarray(hand_geoms, dtype=int)] = 0
    return float(part_distances(model, data, part, object_geoms, cap, n_parts=1)[0])


def geom_parts(model: mujoco.MjModel, hand) -> np.ndarray:
    """Per geom of ``model`` the index into :data:`HAND_PARTS` of the hand part it belongs to (-1: no colliding
    hand geom). A finger is the bodies its joints (``hand.finger_joints``) move; the palm, the hand's other bodies."""
    root = model.body(hand.root_body).id
    # A body belongs to the finger of the nearest finger joint on its way to the root.
    finger_of_body = np.full(model.nbody, -1, dtype=int)
    for f, joints in zip(hand.fingers, hand.finger_joints):
        for name in joints:
            finger_of_body[model.jnt_bodyid[model.joint(name).id]] = HAND_PARTS.index(f)
    part = np.full(model.ngeom, -1, dtype=int)
    colliding = (model.geom_contype | model.geom_conaffinity) > 0
    for g in np.flatnonzero(colliding & (model.body_rootid[model.geom_bodyid] == model.body_rootid[root])):
        body = int(model.geom_bodyid[g])
        while body > 0 and finger_of_body[body] < 0:
            body = int(model.body_parentid[body])
        part[g] = finger_of_body[body] if body > 0 else 0
    return part


def part_distances(
    model: mujoco.MjModel, data: mujoco.MjData, geom_part: np.ndarray, object_geoms: np.ndarray,
    cap: float = DISTANCE_CAP, n_parts: int = len(HAND_PARTS),
) -> np.ndarray:
    """Per hand part (``geom_part``: part index per geom, -1: none) its smallest signed distance (n_parts,) to
    the object geoms at ``data``'s positions, ``cap`` where none is closer (see :func:`hand_object_distance`)."""
    object_geoms = np.asarray(object_geoms, dtype=int)
    saved = model.geom_margin[object_geoms].copy()
    try:
        model.geom_margin[object_geoms] = cap
        mujoco.mj_collision(model, data)
    finally:
        model.geom_margin[object_geoms] = saved
    out = np.full(n_parts, float(cap))
    contacts = data.contact[: data.ncon]
    if not len(contacts):
        return out
    g1, g2 = contacts.geom1, contacts.geom2
    hand = np.where(np.isin(g2, object_geoms), geom_part[g1], np.where(np.isin(g1, object_geoms), geom_part[g2], -1))
    for k in np.flatnonzero(hand >= 0):
        out[hand[k]] = min(out[hand[k]], float(contacts.dist[k]))
    return out


def hand_geoms(model: mujoco.MjModel, hand) -> np.ndarray:
    """The colliding geoms of ``hand`` in ``model`` (those :func:`geom_parts` gives a part)."""
    return np.flatnonzero(geom_parts(model, hand) >= 0)


def lowest_points(model: mujoco.MjModel, data: mujoco.MjData, geoms: np.ndarray, normal: np.ndarray) -> np.ndarray:
    """Each geom's lowest point along ``normal`` (n, 3; its support point in -normal) at ``data``'s geom poses.

    Spheres, capsules, cylinders, ellipsoids and boxes are exact; a mesh's is its lowest vertex. Planes and
    height fields (no hand has them) are refused.
    """
    down = -np.asarray(normal, dtype=float)
    out = np.empty((len(geoms), 3))
    for row, g in enumerate(geoms):
        rot = data.geom_xmat[g].reshape(3, 3)
        local = rot.T @ down  # the direction in the geom frame
        size = model.geom_size[g]
        kind = int(model.geom_type[g])
        if kind == mujoco.mjtGeom.mjGEOM_SPHERE:
            point = size[0] * local
        elif kind in (mujoco.mjtGeom.mjGEOM_CAPSULE, mujoco.mjtGeom.mjGEOM_CYLINDER):
            end = np.array([0.0, 0.0, np.copysign(size[1], local[2])])
            if kind == mujoco.mjtGeom.mjGEOM_CAPSULE:
                point = end + size[0] * local
            else:  # the rim point furthest along the direction's radial part
                radial = np.array([local[0], local[1], 0.0])
                norm = np.linalg.norm(radial)
                point = end + (size[0] * radial / norm if norm > 1e-12 else 0.0)
        elif kind == mujoco.mjtGeom.mjGEOM_BOX:
            point = np.copysign(size, local)
        elif kind == mujoco.mjtGeom.mjGEOM_ELLIPSOID:
            scaled = size * local
            point = size * scaled / np.linalg.norm(scaled)
        elif kind == mujoco.mjtGeom.mjGEOM_MESH:
            mesh = int(model.geom_dataid[g])
            start, count = model.mesh_vertadr[mesh], model.mesh_vertnum[mesh]
            vertices = model.mesh_vert[start : start + count]
            point = vertices[int(np.argmax(vertices @ local))].astype(float)
        else:
            raise UserError(f"table clearance: geom {model.geom(g).name!r} has a shape with no lowest point")
        out[row] = data.geom_xpos[g] + rot @ point
    return out


def table_gaps(
    model: mujoco.MjModel, data: mujoco.MjData, geoms: np.ndarray, point: np.ndarray, normal: np.ndarray,
    margin: float, dof_expand: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray | None]:
    """Clearance missing (n,) -- ``margin`` minus the height above the table, > 0 -- of the ``geoms`` lower than the
    margin at ``data``'s positions, and with ``dof_expand`` (nv, n_free) the gradients of their heights over the free
    joints (n, n_free). The table is the plane through ``point`` with upward unit ``normal``.

    A rigid body's support point moves with the body, so a height's gradient is the normal's component of that
    point's Jacobian (the support point's own motion along the surface does not change the height to first order).
    """
    normal = np.asarray(normal, dtype=float)
    low = lowest_points(model, data, geoms, normal)
    height = (low - np.asarray(point, dtype=float)) @ normal
    close = np.flatnonzero(height < margin)
    gap = float(margin) - height[close]
    if dof_expand is None:
        return gap, None
    mujoco.mj_comPos(model, data)
    jac = np.empty((len(close), dof_expand.shape[1]))
    point_jac = np.zeros((3, model.nv))
    for row, k in enumerate(close):
        mujoco.mj_jac(model, data, point_jac, None, low[k], int(model.geom_bodyid[geoms[k]]))
        jac[row] = (normal @ point_jac) @ dof_expand
    return gap, jac

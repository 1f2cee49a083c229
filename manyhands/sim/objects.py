"""Task objects built with ``MjSpec``: YCB objects as primitives, the mug, the latched door.

Every object's body frame has its origin at the centre of the object's bounding
box with z up (the object standing as it stands on a shelf), so an upright object
rests at a height of half its ``size[2]`` above the table. The mug is the
exception in x: its frame sits on the cup's axis (mid-height), the handle along +x.

Sizes and masses are those of the YCB object set (Calli et al., "The YCB object
and model set", 2015, table of physical properties): tomato soup can 66 x 101 mm,
349 g; potted meat can 102 x 51 x 83 mm, 370 g; mustard bottle 95 x 57 x 190 mm,
603 g; mug 80 mm across (117 mm with the handle) x 81 mm, 118 g. The shapes are
unions of primitives (cylinders, boxes, capsules) and convex hulls (the rounded
box of the potted meat can, the bottle's body), so collisions are cheap: an
upright object rests on the table on 4 contacts.

:data:`NOVEL_OBJECTS` are shapes no policy trains on, for evaluating transfer to
unseen objects (the paper's novel-object group): a box and a cylinder of other
proportions, a sphere, a bottle with a neck and a hexagonal frustum mesh. They
are not YCB objects (``ycb_id`` is empty); their sizes and masses are those of
everyday objects of the shape (docs/sim2real/training.md).

Collision filtering (``contype`` / ``conaffinity``): objects, table and door use
the MuJoCo default 1 / 1, so they collide with each other and with every hand
(the customized hand uses 2 / 1). The door latch uses a bit of its own
(:data:`LATCH_BIT`): its bolt collides with the strike plate and nothing else.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import mujoco
import numpy as np

from manyhands.errors import UnknownNameError, UserError

# Contact properties of the feasibility run (docs/feasibility.md).
OBJECT_FRICTION = (0.8, 0.005, 0.0001)
OBJECT_CONDIM = 4
LATCH_BIT = 4
VISUAL_GROUP = 1  # visual-only geoms (target markers) live in geom group 1

_GEOM = mujoco.mjtGeom


@dataclass(frozen=True)
class ObjectInfo:
    """Physical facts about one task object."""

    name: str  # our name, e.g. "tomato_soup_can"
    ycb_id: str  # directory name in the official YCB layout
    size: tuple[float, float, float]  # bounding box x, y, z in the object frame (m)
    mass: float  # kg
    rgba: tuple[float, float, float, float]
    description: str


OBJECTS: dict[str, ObjectInfo] = {
    o.name: o
    for o in (
        ObjectInfo(
            "tomato_soup_can", "005_tomato_soup_can", (0.066, 0.066, 0.101), 0.349,
            (0.80, 0.12, 0.10, 1.0), "cylinder, 66 mm diameter x 101 mm",
        ),
        ObjectInfo(
            "potted_meat_can", "010_potted_meat_can", (0.102, 0.051, 0.083), 0.370,
            (0.20, 0.35, 0.75, 1.0), "box with rounded vertical edges, 102 x 51 x 83 mm",
        ),
        ObjectInfo(
            "mustard_bottle", "006_mustard_bottle", (0.095, 0.057, 0.190), 0.603,
            (0.95, 0.80, 0.10, 1.0), "rounded bottle body, shoulder, cap and nozzle, 95 x 57 x 190 mm",
        ),
        ObjectInfo(
            "mug", "025_mug", (0.117, 0.080, 0.081), 0.118,
            (0.85, 0.85, 0.80, 1.0), "cylindrical cup (80 mm x 81 mm, 4 mm wall) with a C-shaped handle",
        ),
    )
}
RELOCATE_OBJECTS: tuple[str, ...] = ("tomato_soup_can", "potted_meat_can", "mustard_bottle")

# Evaluation-only objects for Relocate (never in RELOCATE_OBJECTS, so no training run picks them).
OBJECTS.update(
    (o.name, o)
    for o in (
        ObjectInfo(
            "novel_box", "", (0.055, 0.085, 0.130), 0.220,
            (0.90, 0.45, 0.10, 1.0), "box, 55 x 85 x 130 mm (a tea box)",
        ),
        ObjectInfo(
            "novel_sphere", "", (0.070, 0.070, 0.070), 0.150,
            (0.95, 0.55, 0.05, 1.0), "sphere, 70 mm diameter (an orange)",
        ),
        ObjectInfo(
            "novel_bottle", "", (0.065, 0.065, 0.200), 0.300,
            (0.30, 0.70, 0.90, 1.0), "bottle: cylinder 65 x 130 mm, conical shoulder, neck and cap; 200 mm tall",
        ),
        ObjectInfo(
            "novel_cylinder", "", (0.050, 0.050, 0.160), 0.250,
            (0.55, 0.25, 0.65, 1.0), "cylinder, 50 mm diameter x 160 mm (slimmer and taller than the soup can)",
        ),
        ObjectInfo(
            "novel_hex_frustum", "", (0.080, 0.040 * math.sqrt(3.0), 0.090), 0.200,
            (0.40, 0.75, 0.30, 1.0), "convex mesh: hexagonal frustum, 80 mm across corners below, 56 mm on top, 90 mm",
        ),
    )
)
NOVEL_OBJECTS: tuple[str, ...] = (
    "novel_box", "novel_sphere", "novel_bottle", "novel_cylinder", "novel_hex_frustum",
)

# Mug geometry (m); the handle sticks out along the mug's +x axis.
MUG_RADIUS = 0.040
MUG_HEIGHT = 0.081
MUG_WALL = 0.004
MUG_WALL_SEGMENTS = 16
MUG_HANDLE_RADIUS = 0.006
MUG_HANDLE_REACH = 0.037  # handle outer edge beyond the wall: 80 + 37 = 117 mm overall


@dataclass
class _Piece:
    """One primitive (or convex hull) of a compound object before it becomes a geom."""

    type: mujoco.mjtGeom
    size: tuple[float, ...] = (0.0,)
    pos: tuple[float, float, float] = (0.0, 0.0, 0.0)
    quat: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)
    fromto: tuple[float, ...] | None = None
    vertices: np.ndarray | None = None  # (N, 3) points of a convex hull (type mesh)
    hull_volume: float = 0.0  # volume of the hull's ideal shape, for the mass share

    def volume(self) -> float:
        """Volume of the primitive (m^3)."""
        if self.vertices is not None:
            return self.hull_volume
        if self.fromto is not None:
            r = self.size[0]
            length = float(np.linalg.norm(np.subtract(self.fromto[3:], self.fromto[:3])))
            return math.pi * r * r * length + 4.0 / 3.0 * math.pi * r**3
        if self.type == _GEOM.mjGEOM_BOX:
            return 8.0 * self.size[0] * self.size[1] * self.size[2]
        if self.type == _GEOM.mjGEOM_CYLINDER:
            return 2.0 * math.pi * self.size[0] ** 2 * self.size[1]
        if self.type == _GEOM.mjGEOM_CAPSULE:
            r, h = self.size[0], self.size[1]
            return 2.0 * math.pi * r * r * h + 4.0 / 3.0 * math.pi * r**3
        if self.type == _GEOM.mjGEOM_SPHERE:
            return 4.0 / 3.0 * math.pi * self.size[0] ** 3
        raise UserError(f"no volume formula for geom type {self.type}")


def _rounded_rectangle(hx: float, hy: float, r: float, n_arc: int = 5) -> np.ndarray:
    """Outline (M, 2) of a hx x hy half-size rectangle with corners rounded to radius r."""
    points = []
    for cx, cy, a0 in ((hx - r, hy - r, 0.0), (-(hx - r), hy - r, 90.0), (-(hx - r), -(hy - r), 180.0), (hx - r, -(hy - r), 270.0)):
        for k in range(n_arc):
            a = math.radians(a0 + 90.0 * k / (n_arc - 1))
            points.append((cx + r * math.cos(a), cy + r * math.sin(a)))
    return np.asarray(points)


def _prism(outline: np.ndarray, z0: float, z1: float) -> np.ndarray:
    """Vertices (2M, 3) of a prism over a 2-D outline between heights z0 and z1."""
    return np.vstack([np.c_[outline, np.full(len(outline), z0)], np.c_[outline, np.full(len(outline), z1)]])


def _tomato_soup_can() -> list[_Piece]:
    sx, _, sz = OBJECTS["tomato_soup_can"].size
    return [_Piece(_GEOM.mjGEOM_CYLINDER, (0.5 * sx, 0.5 * sz))]


def _potted_meat_can() -> list[_Piece]:
    # One convex hull (a rounded box) rather than a union of boxes and cylinders:
    # resting on the table it makes 4 contacts instead of 24.
    sx, sy, sz = OBJECTS["potted_meat_can"].size
    hx, hy, hz, r = 0.5 * sx, 0.5 * sy, 0.5 * sz, 0.012
    volume = (4 * hx * hy - (4 - math.pi) * r * r) * 2 * hz
    return [_Piece(_GEOM.mjGEOM_MESH, vertices=_prism(_rounded_rectangle(hx, hy, r), -hz, hz), hull_volume=volume)]


def _mustard_bottle() -> list[_Piece]:
    sx, sy, sz = OBJECTS["mustard_bottle"].size
    hx, hy, bottom = 0.5 * sx, 0.5 * sy, -0.5 * sz
    body_h, shoulder_h, cap_h = 0.145, 0.018, 0.017
    nozzle_h = sz - body_h - shoulder_h - cap_h
    # Body: a prism over a stadium (semicircular ends), tapering into the shoulder;
    # one convex hull.
    stadium = _rounded_rectangle(hx, hy, hy, n_arc=7)
    shoulder = _rounded_rectangle(0.6 * hx, 0.7 * hy, 0.5 * hy, n_arc=4)
    top = bottom + body_h + shoulder_h
    vertices = np.vstack([_prism(stadium, bottom, bottom + body_h), np.c_[shoulder, np.full(len(shoulder), top)]])
    volume = (4 * hx * hy - (4 - math.pi) * hy * hy) * (body_h + 0.6 * shoulder_h)
    z = top
    return [
        _Piece(_GEOM.mjGEOM_MESH, vertices=vertices, hull_volume=volume),
        _Piece(_GEOM.mjGEOM_CYLINDER, (0.016, 0.5 * cap_h), (0.0, 0.0, z + 0.5 * cap_h)),
        _Piece(_GEOM.mjGEOM_CYLINDER, (0.006, 0.5 * nozzle_h), (0.0, 0.0, z + cap_h + 0.5 * nozzle_h)),
    ]


def _mug() -> list[_Piece]:
    half_h = 0.5 * MUG_HEIGHT
    pieces = [_Piece(_GEOM.mjGEOM_CYLINDER, (MUG_RADIUS, 0.5 * MUG_WALL), (0.0, 0.0, -half_h + 0.5 * MUG_WALL))]
    # The wall: boxes around the circle, each as wide as its chord so the ring is
    # closed (primitives keep the cavity, so a finger can hook inside).
    n = MUG_WALL_SEGMENTS
    r_mid = MUG_RADIUS - 0.5 * MUG_WALL
    half_w = MUG_RADIUS * math.tan(math.pi / n)
    wall_hz = 0.5 * (MUG_HEIGHT - MUG_WALL)
    for k in range(n):
        a = 2.0 * math.pi * (k + 0.5) / n
        pieces.append(
            _Piece(
                _GEOM.mjGEOM_BOX,
                (0.5 * MUG_WALL, half_w, wall_hz),
                (r_mid * math.cos(a), r_mid * math.sin(a), 0.5 * MUG_WALL),
                (math.cos(0.5 * a), 0.0, 0.0, math.sin(0.5 * a)),
            )
        )
    # The handle: a C of three capsules in the x-z plane.
    x0, x1, z0 = MUG_RADIUS - 0.002, MUG_RADIUS + MUG_HANDLE_REACH - MUG_HANDLE_RADIUS, 0.024
    for fromto in (
        (x0, 0.0, z0, x1, 0.0, z0 - 0.004),
        (x1, 0.0, z0 - 0.004, x1, 0.0, -z0 + 0.004),
        (x1, 0.0, -z0 + 0.004, x0, 0.0, -z0),
    ):
        pieces.append(_Piece(_GEOM.mjGEOM_CAPSULE, (MUG_HANDLE_RADIUS,), fromto=fromto))
    return pieces


# -- novel objects (evaluation only)
def _novel_box() -> list[_Piece]:
    sx, sy, sz = OBJECTS["novel_box"].size
    return [_Piece(_GEOM.mjGEOM_BOX, (0.5 * sx, 0.5 * sy, 0.5 * sz))]


def _novel_sphere() -> list[_Piece]:
    return [_Piece(_GEOM.mjGEOM_SPHERE, (0.5 * OBJECTS["novel_sphere"].size[0],))]


def _polygon(r: float, n: int) -> np.ndarray:
    """Outline (n, 2) of a regular n-gon of circumradius r, a vertex on +x."""
    a = np.linspace(0.0, 2.0 * math.pi, n, endpoint=False)
    return np.c_[r * np.cos(a), r * np.sin(a)]


def _frustum(r0: float, r1: float, z0: float, z1: float, n: int) -> _Piece:
    """Convex hull of an n-gon of circumradius r0 at z0 and one of r1 at z1, with its exact volume."""
    vertices = np.vstack([np.c_[_polygon(r0, n), np.full(n, z0)], np.c_[_polygon(r1, n), np.full(n, z1)]])
    area0, area1 = (0.5 * n * r * r * math.sin(2.0 * math.pi / n) for r in (r0, r1))
    volume = (z1 - z0) / 3.0 * (area0 + area1 + math.sqrt(area0 * area1))
    return _Piece(_GEOM.mjGEOM_MESH, vertices=vertices, hull_volume=volume)


def _novel_bottle() -> list[_Piece]:
    sx, _, sz = OBJECTS["novel_bottle"].size
    r, bottom = 0.5 * sx, -0.5 * sz
    body_h, shoulder_h, neck_h, neck_r, cap_r = 0.130, 0.035, 0.020, 0.013, 0.015
    cap_h = sz - body_h - shoulder_h - neck_h
    z = bottom + body_h
    return [
        _Piece(_GEOM.mjGEOM_CYLINDER, (r, 0.5 * body_h), (0.0, 0.0, bottom + 0.5 * body_h)),
        # The shoulder's 16-gon is inscribed in the body's circle, so the body alone sets the width.
        _frustum(r * math.cos(math.pi / 16), neck_r, z, z + shoulder_h, 16),
        _Piece(_GEOM.mjGEOM_CYLINDER, (neck_r, 0.5 * neck_h), (0.0, 0.0, z + shoulder_h + 0.5 * neck_h)),
        _Piece(_GEOM.mjGEOM_CYLINDER, (cap_r, 0.5 * cap_h), (0.0, 0.0, 0.5 * sz - 0.5 * cap_h)),
    ]


def _novel_cylinder() -> list[_Piece]:
    sx, _, sz = OBJECTS["novel_cylinder"].size
    return [_Piece(_GEOM.mjGEOM_CYLINDER, (0.5 * sx, 0.5 * sz))]


def _novel_hex_frustum() -> list[_Piece]:
    sx, _, sz = OBJECTS["novel_hex_frustum"].size
    return [_frustum(0.5 * sx, 0.35 * sx, -0.5 * sz, 0.5 * sz, 6)]


_SHAPES = {
    "tomato_soup_can": _tomato_soup_can,
    "potted_meat_can": _potted_meat_can,
    "mustard_bottle": _mustard_bottle,
    "mug": _mug,
    "novel_box": _novel_box,
    "novel_sphere": _novel_sphere,
    "novel_bottle": _novel_bottle,
    "novel_cylinder": _novel_cylinder,
    "novel_hex_frustum": _novel_hex_frustum,
}


def add_object_geoms(
    spec: mujoco.MjSpec,
    body: mujoco.MjsBody,
    name: str,
    *,
    visual_only: bool = False,
    rgba: tuple[float, float, float, float] | None = None,
    prefix: str | None = None,
) -> list[mujoco.MjsGeom]:
    """Add the primitives of object ``name`` to ``body``; masses sum to the real YCB mass.

    With ``visual_only`` the geoms neither collide nor weigh anything (for target
    markers). Geom names are ``{prefix}_{k}`` (prefix defaults to ``name``);
    hull meshes are spec assets ``{name}_hull{k}``, shared by every copy.
    """
    if name not in _SHAPES:
        raise UnknownNameError(f"unknown object {name!r}; known: {', '.join(_SHAPES)}")
    info = OBJECTS[name]
    pieces = _SHAPES[name]()
    total = sum(p.volume() for p in pieces)
    prefix = prefix or name
    geoms = []
    for k, piece in enumerate(pieces):
        geom = body.add_geom(name=f"{prefix}_{k}", type=piece.type, rgba=rgba or info.rgba)
        if piece.vertices is not None:
            mesh_name = f"{name}_hull{k}"
            if spec.mesh(mesh_name) is None:
                spec.add_mesh(name=mesh_name, uservert=piece.vertices.ravel().tolist())
            geom.meshname = mesh_name
        elif piece.fromto is not None:
            geom.fromto = piece.fromto
            geom.size = [piece.size[0], 0.0, 0.0]
        else:
            geom.size = list(piece.size) + [0.0] * (3 - len(piece.size))
            geom.pos = piece.pos
            geom.quat = piece.quat
        if visual_only:
            geom.contype = geom.conaffinity = 0
            geom.group = VISUAL_GROUP
            geom.density = 0.0
        else:
            # Mass by volume share: the body's inertia then follows from the shape.
            geom.mass = info.mass * piece.volume() / total
            geom.friction = OBJECT_FRICTION
            geom.condim = OBJECT_CONDIM
        geoms.append(geom)
    return geoms


def add_free_object(
    spec: mujoco.MjSpec, name: str, body_name: str = "object", pos=(0.0, 0.0, 0.5)
) -> mujoco.MjsBody:
    """A free-floating body named ``body_name`` carrying object ``name`` (free joint ``{body_name}_joint``)."""
    body = spec.worldbody.add_body(name=body_name, pos=pos)
    body.add_freejoint(name=f"{body_name}_joint")
    add_object_geoms(spec, body, name)
    return body


def add_marker(
    spec: mujoco.MjSpec,
    name: str,
    body_name: str = "target",
    rgba=(0.1, 0.9, 0.2, 0.35),
) -> mujoco.MjsBody:
    """A mocap body with a see-through, contact-free copy of object ``name`` (the target)."""
    body = spec.worldbody.add_body(name=body_name, mocap=True, pos=(0.0, 0.0, 0.25))
    add_object_geoms(spec, body, name, visual_only=True, rgba=rgba, prefix=body_name)
    body.add_site(name=f"{body_name}_site", size=[0.005, 0, 0], rgba=list(rgba[:3]) + [0.8])
    return body


# --------------------------------------------------------------------------- door


@dataclass(frozen=True)
class DoorGeometry:
    """Sizes of the door (m, kg, N m) in the door frame's coordinates.

    Door frame coordinates: x points from the door towards the operator (the side
    the door opens to), z up from the table top, y along the door; the hinge line
    is vertical at y = ``hinge_y``, the free edge at y = ``hinge_y - width``.
    """

    width: float = 0.40
    height: float = 0.45
    thickness: float = 0.03
    mass: float = 2.0
    hinge_y: float = 0.30
    bottom_gap: float = 0.005
    hinge_damping: float = 0.3  # N m s/rad
    hinge_frictionloss: float = 0.02
    handle_height: float = 0.20  # handle axis above the table
    handle_inset: float = 0.05  # handle axis from the free edge
    lever_length: float = 0.11  # from the axis towards the hinge
    lever_radius: float = 0.011
    lever_standoff: float = 0.055  # lever centreline in front of the door face
    handle_range: float = 1.0  # rad; the lever turns down from 0 to this
    handle_stiffness: float = 0.3  # N m/rad return spring ...
    handle_preload: float = 0.5  # ... with its rest angle this far beyond the stop (rad), so the lever stays up
    handle_damping: float = 0.01
    bolt_reach: float = 0.022  # bolt tip beyond the free edge
    bolt_half_height: float = 0.005
    strike_half_height: float = 0.016  # strike plate extends this far above/below the axis
    post_width: float = 0.04

    @property
    def unlock_angle(self) -> float:
        """Handle angle (rad) at which the turning bolt clears the strike plate."""
        # The bolt is a bar along -y from the handle axis; turning the handle
        # raises it. It is clear once its underside, where it crosses the free
        # edge, is above the strike: inset * tan(a) - half_height / cos(a) >= strike.
        lo, hi = 0.0, 0.5 * math.pi - 1e-3
        for _ in range(60):
            a = 0.5 * (lo + hi)
            clear = self.handle_inset * math.tan(a) - self.bolt_half_height / math.cos(a)
            lo, hi = (lo, a) if clear >= self.strike_half_height else (a, hi)
        return hi


DOOR = DoorGeometry()


def _set_linear(joint: mujoco.MjsJoint, stiffness: float | None = None, damping: float | None = None) -> None:
    """Set a joint's linear spring / damper (MuJoCo 4 stores polynomial coefficients, 3.x scalars)."""
    for attr, value in (("stiffness", stiffness), ("damping", damping)):
        if value is None:
            continue
        current = getattr(joint, attr)
        setattr(joint, attr, [value] + [0.0] * (len(current) - 1) if np.ndim(current) else value)


def add_door(spec: mujoco.MjSpec, geometry: DoorGeometry = DOOR) -> mujoco.MjsBody:
    """A door in a frame on the table; the handle must be turned before the hinge opens.

    Bodies: ``door_frame`` (mocap, so its position is part of the simulation state),
    ``door`` (hinge ``door_hinge``, range [0, pi/2], opening towards +x of the
    frame), ``door_handle`` (hinge ``door_handle_hinge``, range [0, handle_range],
    return spring). The latch is plain contact physics: a bolt fixed to the handle
    reaches past the door's free edge behind a strike plate on the frame; turning
    the handle swings the bolt up past the plate (:attr:`DoorGeometry.unlock_angle`).
    Sites: ``door_handle_grip`` (the middle of the lever).
    """
    g = geometry
    # Joint ranges follow the spec's angle unit (a hand loaded from MJCF may use degrees).
    unit = 180.0 / math.pi if spec.compiler.degree else 1.0
    frame = spec.worldbody.add_body(name="door_frame", mocap=True)
    wood, metal = (0.55, 0.38, 0.22, 1.0), (0.75, 0.75, 0.78, 1.0)
    post_h = g.height + g.bottom_gap + 0.03
    free_y = g.hinge_y - g.width
    gap = 0.004
    for name, y in (("door_post_free", free_y - gap - 0.5 * g.post_width), ("door_post_hinge", g.hinge_y + gap + 0.5 * g.post_width)):
        frame.add_geom(
            name=name, type=_GEOM.mjGEOM_BOX, size=[0.5 * g.thickness + 0.01, 0.5 * g.post_width, 0.5 * post_h],
            pos=[0.0, y, 0.5 * post_h], rgba=wood, friction=OBJECT_FRICTION,
        )
    frame.add_geom(
        name="door_lintel", type=_GEOM.mjGEOM_BOX,
        size=[0.5 * g.thickness + 0.01, 0.5 * g.width + g.post_width + gap, 0.02],
        pos=[0.0, g.hinge_y - 0.5 * g.width, post_h + 0.02], rgba=wood, friction=OBJECT_FRICTION,
    )
    # Strike plate: in front of (on the opening side of) the bolt, inside the free post.
    frame.add_geom(
        name="door_strike", type=_GEOM.mjGEOM_BOX,
        size=[0.004, 0.5 * g.bolt_reach, g.strike_half_height],
        pos=[0.5 * g.thickness + 0.0045, free_y - 0.5 * g.bolt_reach, g.handle_height],
        contype=0, conaffinity=LATCH_BIT, condim=1, rgba=metal, group=3,
    )

    door = frame.add_body(name="door", pos=[0.0, g.hinge_y, 0.0])
    hinge = door.add_joint(
        name="door_hinge", type=mujoco.mjtJoint.mjJNT_HINGE, axis=[0.0, 0.0, 1.0],
        pos=[0.5 * g.thickness, 0.0, 0.0], range=[0.0, 0.5 * math.pi * unit], limited=mujoco.mjtLimited.mjLIMITED_TRUE,
        frictionloss=g.hinge_frictionloss, armature=0.01,
    )
    _set_linear(hinge, damping=g.hinge_damping)
    door.add_geom(
        name="door_panel", type=_GEOM.mjGEOM_BOX, size=[0.5 * g.thickness, 0.5 * g.width, 0.5 * g.height],
        pos=[0.0, -0.5 * g.width, g.bottom_gap + 0.5 * g.height], mass=g.mass, rgba=(0.70, 0.52, 0.33, 1.0),
        friction=OBJECT_FRICTION,
    )

    axis_y = -g.width + g.handle_inset
    handle = door.add_body(name="door_handle", pos=[0.5 * g.thickness, axis_y, g.handle_height])
    # Positive angle turns the lever (which points towards the hinge, +y) down.
    handle_joint = handle.add_joint(
        name="door_handle_hinge", type=mujoco.mjtJoint.mjJNT_HINGE, axis=[-1.0, 0.0, 0.0],
        range=[0.0, g.handle_range * unit], limited=mujoco.mjtLimited.mjLIMITED_TRUE, armature=0.001,
    )
    _set_linear(handle_joint, stiffness=g.handle_stiffness, damping=g.handle_damping)
    handle_joint.springref = -g.handle_preload * unit
    handle.add_geom(
        name="door_handle_neck", type=_GEOM.mjGEOM_CYLINDER, size=[0.009, 0.5 * g.lever_standoff, 0.0],
        pos=[0.5 * g.lever_standoff, 0.0, 0.0], quat=[math.sqrt(0.5), 0.0, math.sqrt(0.5), 0.0],
        mass=0.05, rgba=metal, friction=OBJECT_FRICTION,
    )
    handle.add_geom(
        name="door_handle_lever", type=_GEOM.mjGEOM_CAPSULE, size=[g.lever_radius, 0.0, 0.0],
        fromto=[g.lever_standoff, 0.0, 0.0, g.lever_standoff, g.lever_length, 0.0],
        mass=0.1, rgba=metal, friction=OBJECT_FRICTION, condim=OBJECT_CONDIM,
    )
    handle.add_site(name="door_handle_grip", pos=[g.lever_standoff, 0.6 * g.lever_length, 0.0], size=[0.006, 0, 0])
    # The bolt turns with the handle; it runs inside the door and out past the free edge.
    handle.add_geom(
        name="door_bolt", type=_GEOM.mjGEOM_BOX,
        size=[0.004, 0.5 * (g.handle_inset + g.bolt_reach), g.bolt_half_height],
        pos=[-0.0045, -0.5 * (g.handle_inset + g.bolt_reach), 0.0],
        # condim 1: a frictionless latch, so a pull on the door does not jam the handle.
        contype=LATCH_BIT, conaffinity=0, condim=1, mass=0.02, rgba=metal, group=3,
    )
    return frame

"""Task objects from a triangle mesh: a visual mesh, a CoACD convex decomposition for contact, exact inertia.

MuJoCo collides a mesh geom as its convex hull, so a non-convex object (a mug, a
bowl, a bottle with a waist) needs several convex pieces. :func:`build_mesh_object`
reads a mesh file (OBJ, STL, PLY through trimesh), checks it, splits it into convex
hulls with CoACD (Wei et al., "Approximate convex decomposition for 3D meshes with
collision-aware concavity and tree search", SIGGRAPH 2022) and computes the mass
properties:

* a watertight mesh (after filling holes of 3 or 4 edges, which scans often have):
  exactly, by the divergence theorem over its triangles (trimesh's
  ``mass_properties``), with ``--density`` or ``--mass``;
* any other mesh: from the union of the hulls (each hull exactly, the sum shifted to
  the common centre of mass by the parallel-axis theorem) scaled to ``--mass``; a
  density needs a volume, so an open mesh must be given its mass.

The result is set on the body explicitly (mass, centre of mass, full inertia):
MjSpec's default mesh inertia (LEGACY) over-counts the volume of a non-convex mesh
(MuJoCo XML reference, ``mesh/inertia``; measured in docs/tasks/objects.md).

Like the primitive objects (:mod:`manyhands.sim.objects`), the body frame has its
origin at the centre of the mesh's bounding box, axes as in the file (z up). The
visual mesh is geom group 2 and collides with nothing; the hulls are group 3 (hidden
in renders, as MuJoCo Menagerie does) with the objects' friction and condim. Only
the file import needs the ``objects`` extra (trimesh, coacd); a built
:class:`MeshObject` is plain arrays, so an env that uses one imports neither.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import mujoco
import numpy as np

from manyhands.errors import UserError
from manyhands.sim.objects import OBJECT_CONDIM, OBJECT_FRICTION, VISUAL_GROUP, ObjectInfo

MESH_SUFFIXES = (".obj", ".stl", ".ply")
MAX_FILE_BYTES = 512 * 2**20
MAX_FACES = 2_000_000
# A hand grasps objects from about a centimetre to half a metre; outside this the scale is wrong
# (a mesh in millimetres read as metres is 1000 x too big).
MIN_EXTENT, MAX_EXTENT = 0.01, 1.0  # m, the largest side of the bounding box
MIN_THICKNESS = 0.001  # m, the smallest side: a flat sheet has no volume to collide with
MASS_RANGE = (0.001, 20.0)  # kg
DENSITY_RANGE = (10.0, 25_000.0)  # kg/m^3: foam to tungsten
FRICTION_RANGE = (0.01, 5.0)
DEFAULT_DENSITY = 1000.0  # kg/m^3: the YCB cans are 860-1010 kg/m^3
MIN_HULL_VOLUME = 1e-9  # m^3 (1 mm^3): MuJoCo refuses flat hulls, and slivers carry no contact
VISUAL_RGBA = (0.25, 0.55, 0.85, 1.0)  # a blue that stands out from the wooden table
COLLISION_GROUP = 3
OBJECT_VISUAL_GROUP = 2


@dataclass(frozen=True)
class DecompositionConfig:
    """CoACD settings (the defaults are CoACD's, except the hull cap)."""

    threshold: float = 0.05  # concavity threshold, 0.01..1: lower gives more, tighter hulls
    max_hulls: int = 32  # hulls are merged down to at most this many
    resolution: int = 2000  # surface samples per concavity evaluation
    preprocess_resolution: int = 50  # voxels per side of the manifold remeshing
    mcts_iterations: int = 150
    mcts_nodes: int = 20
    mcts_max_depth: int = 3
    seed: int = 0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.threshold) and 0.01 <= self.threshold <= 1.0):
            raise UserError(f"--threshold must be from 0.01 to 1 (CoACD's concavity), got {self.threshold}")
        if not 1 <= self.max_hulls <= 256:
            raise UserError(f"--max-hulls must be from 1 to 256, got {self.max_hulls}")
        for name in ("resolution", "preprocess_resolution", "mcts_iterations", "mcts_nodes", "mcts_max_depth"):
            if getattr(self, name) < 1:
                raise UserError(f"decomposition {name} must be at least 1, got {getattr(self, name)}")


@dataclass(frozen=True)
class MeshProvenance:
    """Where a mesh object came from and how its figures were found (for its report)."""

    source: str  # the mesh file as given
    scale: float
    faces: int  # of the visual mesh
    watertight: bool
    holes_filled: bool  # small holes were closed to make it watertight
    inertia_method: str  # "exact mesh" or "convex hulls"
    mass_from: str  # "mass" (given) or "density"
    mesh_volume: float | None  # m^3, None for an open mesh
    hull_volume: float  # m^3, sum over the hulls (overlaps counted twice)
    threshold: float
    max_hulls: int
    decompose_seconds: float


@dataclass(frozen=True)
class MeshObject:
    """An object made from a mesh, in its body frame (origin at the bounding-box centre, m and kg)."""

    name: str
    visual_vertices: np.ndarray  # (N, 3) float
    visual_faces: np.ndarray  # (M, 3) int32
    hulls: tuple[np.ndarray, ...]  # vertices (K, 3) of each convex collision piece
    mass: float
    com: tuple[float, float, float]
    inertia: tuple[float, float, float, float, float, float]  # ixx iyy izz ixy ixz iyz about com (kg m^2)
    friction: float = OBJECT_FRICTION[0]
    rgba: tuple[float, float, float, float] = VISUAL_RGBA
    provenance: MeshProvenance | None = field(default=None, compare=False)

    @property
    def size(self) -> tuple[float, float, float]:
        """Bounding-box size x, y, z (m)."""
        extent = self.visual_vertices.max(axis=0) - self.visual_vertices.min(axis=0)
        return tuple(float(x) for x in extent)

    def inertia_matrix(self) -> np.ndarray:
        """The 3 x 3 inertia tensor about the centre of mass (kg m^2)."""
        ixx, iyy, izz, ixy, ixz, iyz = self.inertia
        return np.array([[ixx, ixy, ixz], [ixy, iyy, iyz], [ixz, iyz, izz]])

    def info(self) -> ObjectInfo:
        """The object's :class:`~manyhands.sim.objects.ObjectInfo` (no YCB id)."""
        sx, sy, sz = (1000 * s for s in self.size)
        return ObjectInfo(self.name, "", self.size, self.mass, self.rgba,
                          f"mesh object, {sx:.0f} x {sy:.0f} x {sz:.0f} mm, {len(self.hulls)} convex hulls")


# ----------------------------------------------------------------- reading and checking a mesh
def load_mesh(path: str | Path, scale: float = 1.0):
    """The mesh of an OBJ, STL or PLY file as a ``trimesh.Trimesh``, scaled, with its bounding box centred on 0."""
    import trimesh

    path = Path(path)
    if path.suffix.lower() not in MESH_SUFFIXES:
        raise UserError(f"{path}: a mesh must be {', '.join(MESH_SUFFIXES)}, not {path.suffix or 'no suffix'!r}")
    if not path.is_file():
        raise UserError(f"{path}: no such file")
    if path.stat().st_size > MAX_FILE_BYTES:
        raise UserError(f"{path}: {path.stat().st_size / 2**20:.0f} MB is more than the {MAX_FILE_BYTES // 2**20} MB "
                        "a mesh may have; simplify it first")
    if not (isinstance(scale, int | float) and math.isfinite(scale) and scale > 0):
        raise UserError(f"--scale must be a positive number, got {scale!r}")
    try:
        # load_mesh joins the parts of a scene (an OBJ with several objects) into one mesh.
        mesh = trimesh.load_mesh(path)
    except Exception as exc:  # a parser of a user's file fails in many ways; all of them mean "unreadable"
        raise UserError(f"{path}: not a readable {path.suffix.lower()} mesh ({type(exc).__name__}: {exc})") from exc
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise UserError(f"{path}: the file holds no triangles")
    if len(mesh.faces) > MAX_FACES:
        raise UserError(f"{path}: {len(mesh.faces)} faces is more than {MAX_FACES}; simplify the mesh first")
    if not np.isfinite(mesh.vertices).all():
        raise UserError(f"{path}: the mesh has non-finite vertex coordinates")
    mesh.update_faces(mesh.nondegenerate_faces())
    mesh.remove_unreferenced_vertices()
    if len(mesh.faces) == 0:
        raise UserError(f"{path}: every triangle of the mesh is degenerate (zero area)")
    mesh.apply_scale(float(scale))
    extent = mesh.extents
    if not MIN_EXTENT <= extent.max() <= MAX_EXTENT:
        hint = " (a mesh in millimetres needs --scale 0.001)" if extent.max() > MAX_EXTENT else ""
        raise UserError(f"{path}: the object is {1000 * extent.max():.4g} mm across at --scale {scale}; it must be "
                        f"{1000 * MIN_EXTENT:.0f} to {1000 * MAX_EXTENT:.0f} mm{hint}")
    if extent.min() < MIN_THICKNESS:
        raise UserError(f"{path}: the object is {1000 * extent.min():.3g} mm thin at --scale {scale}: a flat mesh "
                        f"has no volume (at least {1000 * MIN_THICKNESS:.0f} mm)")
    mesh.apply_translation(-mesh.bounds.mean(axis=0))
    return mesh


def _closed_volume(mesh) -> bool:
    """Whether the mesh encloses a volume (watertight, consistently wound); turns an inside-out mesh outside in."""
    if not (mesh.is_watertight and mesh.is_winding_consistent):
        return False
    if mesh.volume < 0:
        mesh.invert()
    return mesh.volume > MIN_HULL_VOLUME


def close_small_holes(mesh) -> tuple[object, bool]:
    """``(mesh, filled)``: the mesh with its 3- and 4-edge holes filled where that makes it watertight.

    A scan often misses a triangle or two; filled, it has a volume (exact inertia, a
    density) and CoACD sees a solid rather than a shell with a hole.
    """
    import trimesh

    if _closed_volume(mesh):
        return mesh, False
    filled = mesh.copy()
    if trimesh.repair.fill_holes(filled) and _closed_volume(filled):
        return filled, True
    return mesh, False


# ----------------------------------------------------------------- convex decomposition
def decompose(mesh, config: DecompositionConfig | None = None) -> tuple[list[np.ndarray], float]:
    """CoACD's convex pieces of ``mesh`` as hull vertex arrays, and the seconds it took.

    Pieces too thin to hold a volume are dropped (MuJoCo cannot take their hull).
    """
    import importlib.util

    # Open3D fails to import after CoACD in one process (std::bad_cast); import it first where present.
    if importlib.util.find_spec("open3d") is not None:
        try:
            import open3d  # noqa: F401
        except (ImportError, OSError):  # an Open3D that cannot load (no libusb) cannot be broken by CoACD either
            pass
    import coacd

    config = config or DecompositionConfig()
    coacd.set_log_level("error")
    start = time.perf_counter()
    parts = coacd.run_coacd(
        coacd.Mesh(np.asarray(mesh.vertices, dtype=np.float64), np.asarray(mesh.faces, dtype=np.int32)),
        threshold=config.threshold, max_convex_hull=config.max_hulls, resolution=config.resolution,
        preprocess_resolution=config.preprocess_resolution, mcts_iterations=config.mcts_iterations,
        mcts_nodes=config.mcts_nodes, mcts_max_depth=config.mcts_max_depth, seed=config.seed,
    )
    seconds = time.perf_counter() - start
    hulls = [hull for hull in (_solid_hull(np.asarray(v, dtype=float)) for v, _ in parts) if hull is not None]
    if not hulls:
        raise UserError("the convex decomposition left no piece with a volume; is the mesh a closed surface?")
    return hulls, seconds


def _solid_hull(vertices: np.ndarray) -> np.ndarray | None:
    """The vertices of the convex hull of ``vertices``, or None where it holds no volume (flat, a sliver)."""
    from scipy.spatial import ConvexHull, QhullError

    centred = vertices - vertices.mean(axis=0)
    if len(vertices) < 4 or np.linalg.svd(centred, compute_uv=False)[-1] < 1e-6:
        return None  # (nearly) coplanar: qhull and MuJoCo both refuse it
    try:
        hull = ConvexHull(vertices)
    except QhullError:
        return None
    return vertices[hull.vertices] if hull.volume > MIN_HULL_VOLUME else None


# ----------------------------------------------------------------- mass properties
@dataclass(frozen=True)
class MassProperties:
    """Volume (m^3), centre of mass (m) and inertia about it (kg m^2) of a uniform solid of a given mass."""

    volume: float
    com: np.ndarray
    inertia: np.ndarray  # 3 x 3


def exact_mass_properties(mesh, mass: float) -> MassProperties:
    """Mass properties of a closed mesh of uniform density and total ``mass`` (divergence theorem)."""
    props = mesh.mass_properties  # trimesh: for density 1, inertia about the centre of mass
    volume = float(props["volume"])
    return MassProperties(volume, np.asarray(props["center_mass"], float), np.asarray(props["inertia"]) * mass / volume)


def hull_mass_properties(hulls: list[np.ndarray], mass: float) -> MassProperties:
    """Mass properties of the union of convex hulls (each exact; overlaps counted twice), scaled to ``mass``."""
    import trimesh

    pieces = []
    for vertices in hulls:
        props = trimesh.convex.convex_hull(vertices).mass_properties
        pieces.append((float(props["volume"]), np.asarray(props["center_mass"]), np.asarray(props["inertia"])))
    volume = sum(v for v, _, _ in pieces)
    com = sum(v * c for v, c, _ in pieces) / volume
    inertia = np.zeros((3, 3))
    for v, c, i in pieces:
        d = c - com  # parallel-axis theorem, per unit density
        inertia += i + v * (d @ d * np.eye(3) - np.outer(d, d))
    return MassProperties(volume, com, inertia * mass / volume)


def _check_range(value: float, limits: tuple[float, float], what: str, unit: str) -> float:
    if not (isinstance(value, int | float) and math.isfinite(value) and limits[0] <= value <= limits[1]):
        raise UserError(f"{what} must be from {limits[0]:g} to {limits[1]:g} {unit}, got {value!r}")
    return float(value)


def build_mesh_object(
    path: str | Path,
    name: str,
    *,
    mass: float | None = None,
    density: float | None = None,
    friction: float = OBJECT_FRICTION[0],
    scale: float = 1.0,
    config: DecompositionConfig | None = None,
    rgba: tuple[float, float, float, float] = VISUAL_RGBA,
) -> MeshObject:
    """Read, check, decompose and weigh the mesh at ``path``; give at most one of ``mass`` and ``density``."""
    if mass is not None and density is not None:
        raise UserError("give --mass or --density, not both")
    if mass is not None:
        _check_range(mass, MASS_RANGE, "--mass", "kg")
    if density is not None:
        _check_range(density, DENSITY_RANGE, "--density", "kg/m^3")
    friction = _check_range(friction, FRICTION_RANGE, "--friction", "")
    config = config or DecompositionConfig()
    mesh, filled = close_small_holes(load_mesh(path, scale))
    closed = _closed_volume(mesh)
    if not closed and mass is None:
        given = f"--density {density:g}" if density is not None else "a density (the default)"
        raise UserError(f"{path}: the mesh is not watertight, so it has no volume for {given}; "
                        "give its --mass (the hulls then set its inertia)")
    hulls, seconds = decompose(mesh, config)
    hull_volume = float(sum(hull_mass_properties([h], 1.0).volume for h in hulls))
    if closed:
        volume = float(mesh.volume)
        total = mass if mass is not None else (density or DEFAULT_DENSITY) * volume
        if mass is None:
            _check_range(total, MASS_RANGE, f"the mass ({density or DEFAULT_DENSITY:g} kg/m^3 x {volume * 1e6:.4g} "
                         "cm^3)", "kg")
        props = exact_mass_properties(mesh, total)
    else:
        volume, total = None, float(mass)
        props = hull_mass_properties(hulls, total)
    inertia = props.inertia
    if not (np.isfinite(inertia).all() and np.linalg.eigvalsh(inertia).min() > 0):
        raise UserError(f"{path}: the mesh gives no positive-definite inertia; is it a closed surface?")
    provenance = MeshProvenance(
        source=str(path), scale=float(scale), faces=len(mesh.faces), watertight=bool(closed), holes_filled=filled,
        inertia_method="exact mesh" if closed else "convex hulls", mass_from="mass" if mass is not None else "density",
        mesh_volume=volume, hull_volume=hull_volume, threshold=config.threshold, max_hulls=config.max_hulls,
        decompose_seconds=seconds,
    )
    obj = MeshObject(
        name=name, visual_vertices=np.asarray(mesh.vertices, float), visual_faces=np.asarray(mesh.faces, np.int32),
        hulls=tuple(hulls), mass=float(total), com=tuple(float(c) for c in props.com),
        inertia=tuple(float(inertia[i, j]) for i, j in ((0, 0), (1, 1), (2, 2), (0, 1), (0, 2), (1, 2))),
        friction=friction, rgba=tuple(rgba), provenance=provenance,
    )
    check_compiles(obj)
    return obj


def check_compiles(obj: MeshObject) -> mujoco.MjModel:
    """Compile ``obj`` alone in a scene; MuJoCo's refusal becomes one line."""
    spec = mujoco.MjSpec()
    add_free_mesh_object(spec, obj)
    try:
        return spec.compile()
    except ValueError as exc:  # MuJoCo's compile errors are ValueErrors
        raise UserError(f"object {obj.name!r}: MuJoCo refuses the mesh: {' '.join(str(exc).split())}") from exc


# ----------------------------------------------------------------- MjSpec
def add_mesh_object_geoms(
    spec: mujoco.MjSpec,
    body: mujoco.MjsBody,
    obj: MeshObject,
    *,
    visual_only: bool = False,
    rgba: tuple[float, float, float, float] | None = None,
    prefix: str | None = None,
) -> list[mujoco.MjsGeom]:
    """Add ``obj``'s visual mesh and collision hulls to ``body`` and set its mass, centre of mass and inertia.

    With ``visual_only`` only the visual mesh is added, contact-free and weightless
    (for target markers), in geom group 1. Geoms are ``{prefix}_visual`` and
    ``{prefix}_hull{k}`` (prefix defaults to the object's name); mesh assets are
    ``{name}_visual`` and ``{name}_hull{k}``, added once per spec and shared.
    """
    prefix = prefix or obj.name
    visual_mesh = f"{obj.name}_visual"
    if spec.mesh(visual_mesh) is None:
        mesh = spec.add_mesh(name=visual_mesh, uservert=obj.visual_vertices.ravel().tolist(),
                             userface=obj.visual_faces.ravel().tolist())
        # Weightless anyway; the surface's area is defined even for an open mesh, where a volume is not.
        mesh.inertia = mujoco.mjtMeshInertia.mjMESH_INERTIA_SHELL
    visual = body.add_geom(name=f"{prefix}_visual", type=mujoco.mjtGeom.mjGEOM_MESH, meshname=visual_mesh,
                           rgba=rgba or obj.rgba, contype=0, conaffinity=0, density=0.0,
                           group=VISUAL_GROUP if visual_only else OBJECT_VISUAL_GROUP)
    if visual_only:
        return [visual]
    geoms = [visual]
    for k, vertices in enumerate(obj.hulls):
        hull_mesh = f"{obj.name}_hull{k}"
        if spec.mesh(hull_mesh) is None:
            mesh = spec.add_mesh(name=hull_mesh, uservert=vertices.ravel().tolist())
            mesh.inertia = mujoco.mjtMeshInertia.mjMESH_INERTIA_CONVEX
        geoms.append(body.add_geom(
            name=f"{prefix}_hull{k}", type=mujoco.mjtGeom.mjGEOM_MESH, meshname=hull_mesh, group=COLLISION_GROUP,
            rgba=_HULL_COLOURS[k % len(_HULL_COLOURS)], friction=(obj.friction, *OBJECT_FRICTION[1:]),
            condim=OBJECT_CONDIM, density=0.0,
        ))
    # The body's inertia is the one computed from the mesh, not MuJoCo's from the geoms.
    body.explicitinertial = True
    body.mass = obj.mass
    body.ipos = list(obj.com)
    body.fullinertia = list(obj.inertia)
    return geoms


_HULL_COLOURS = tuple(
    (r, g, b, 1.0) for r, g, b in (
        (1.0, 0.50, 0.05), (0.12, 0.47, 0.71), (0.17, 0.63, 0.17), (0.84, 0.15, 0.16), (0.58, 0.40, 0.74),
        (0.55, 0.34, 0.29), (0.89, 0.47, 0.76), (0.50, 0.50, 0.50), (0.74, 0.74, 0.13), (0.09, 0.75, 0.81),
    )
)


def add_free_mesh_object(spec: mujoco.MjSpec, obj: MeshObject, body_name: str = "object",
                         pos=(0.0, 0.0, 0.5)) -> mujoco.MjsBody:
    """A free-floating body ``body_name`` carrying ``obj`` (free joint ``{body_name}_joint``)."""
    body = spec.worldbody.add_body(name=body_name, pos=list(pos))
    body.add_freejoint(name=f"{body_name}_joint")
    add_mesh_object_geoms(spec, body, obj)
    return body


def add_mesh_marker(spec: mujoco.MjSpec, obj: MeshObject, body_name: str = "target",
                    rgba=(0.1, 0.9, 0.2, 0.35)) -> mujoco.MjsBody:
    """A mocap body with a see-through, contact-free copy of ``obj`` (the target)."""
    body = spec.worldbody.add_body(name=body_name, mocap=True, pos=[0.0, 0.0, 0.25])
    add_mesh_object_geoms(spec, body, obj, visual_only=True, rgba=rgba, prefix=body_name)
    body.add_site(name=f"{body_name}_site", size=[0.005, 0, 0], rgba=list(rgba[:3]) + [0.8])
    return body


# ----------------------------------------------------------------- picture
def render_preview(obj: MeshObject, size: int = 320) -> np.ndarray:
    """An RGB picture (size x 2 size) of the object on a floor: the visual mesh left, its coloured hulls right.

    Call :func:`manyhands.sim.rendering.choose_gl_backend` before MuJoCo is first imported.
    """
    from manyhands.sim.rendering import offscreen_renderer

    spec = mujoco.MjSpec()
    spec.visual.headlight.ambient = [0.35, 0.35, 0.35]
    spec.visual.headlight.diffuse = [0.5, 0.5, 0.5]
    half = 0.5 * np.asarray(obj.size)
    floor = spec.worldbody.add_geom(type=mujoco.mjtGeom.mjGEOM_PLANE, size=[5, 5, 0.01], pos=[0, 0, -half[2]],
                                    rgba=[0.85, 0.85, 0.88, 1.0])
    floor.group = 0
    spec.worldbody.add_light(pos=[0.3, -0.3, 1.0], dir=[-0.3, 0.3, -1.0], diffuse=[0.6, 0.6, 0.6])
    body = spec.worldbody.add_body(name="object")
    add_mesh_object_geoms(spec, body, obj)
    model = spec.compile()
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    camera = mujoco.MjvCamera()
    camera.type = mujoco.mjtCamera.mjCAMERA_FREE
    camera.lookat[:] = (0.0, 0.0, 0.0)
    camera.distance = 2.2 * float(np.linalg.norm(2 * half))
    camera.azimuth, camera.elevation = 135.0, -25.0
    renderer = offscreen_renderer(model, size, size)
    images = []
    try:
        for shown in (OBJECT_VISUAL_GROUP, COLLISION_GROUP):
            option = mujoco.MjvOption()
            option.geomgroup[:] = 0
            option.geomgroup[0] = option.geomgroup[shown] = 1
            renderer.update_scene(data, camera=camera, scene_option=option)
            images.append(renderer.render())
    finally:
        renderer.close()
    return np.concatenate(images, axis=1)

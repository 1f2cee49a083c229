"""Real YCB meshes from a directory in the official layout, as an alternative to primitives.

The official YCB download unpacks to ``<root>/<object_id>/<variant>/textured.obj``
(variants ``google_16k``, ``tsdf``, ``poisson``), e.g.
``<root>/005_tomato_soup_can/google_16k/textured.obj``, with ``texture_map.png``
beside it. Meshes are in metres with z up. MuJoCo collides with the convex hull of
a mesh, which suits the cans and the bottle; the mug's cavity is lost (use the
primitive mug, :mod:`manyhands.sim.objects`, to hook a finger inside it).

Like the primitives, the object's body frame is put at the centre of the mesh's
bounding box, and the object weighs its real YCB mass.
"""

from __future__ import annotations

from pathlib import Path

import mujoco
import numpy as np

from manyhands.errors import UnknownNameError, UserError
from manyhands.sim.objects import OBJECT_CONDIM, OBJECT_FRICTION, OBJECTS, VISUAL_GROUP

YCB_VARIANTS: tuple[str, ...] = ("google_16k", "tsdf", "poisson")
MESH_FILE = "textured.obj"
TEXTURE_FILE = "texture_map.png"


def find_ycb_mesh(root: str | Path, object_id: str, variants: tuple[str, ...] = YCB_VARIANTS) -> Path:
    """Path of ``<root>/<object_id>/<variant>/textured.obj`` for the first variant present."""
    root = Path(root).expanduser()
    tried = []
    for variant in variants:
        path = root / object_id / variant / MESH_FILE
        if path.is_file():
            return path
        tried.append(str(path))
    raise FileNotFoundError(f"no YCB mesh for {object_id!r}; looked for: {', '.join(tried)}")


def read_obj_vertices(path: str | Path) -> np.ndarray:
    """The vertex positions ``(N, 3)`` of a Wavefront OBJ file (only ``v`` lines are read)."""
    vertices = []
    with open(path, encoding="utf-8", errors="replace") as f:
        for line in f:
            if line.startswith("v "):
                vertices.append([float(x) for x in line.split()[1:4]])
    if len(vertices) < 4:
        raise UserError(f"{path}: a mesh needs at least 4 vertices, found {len(vertices)}")
    return np.asarray(vertices, dtype=float)


def mesh_bounds(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Lower and upper corners of the OBJ mesh's axis-aligned bounding box (m)."""
    v = read_obj_vertices(path)
    return v.min(axis=0), v.max(axis=0)


def add_ycb_mesh_geoms(
    spec: mujoco.MjSpec,
    body: mujoco.MjsBody,
    name: str,
    root: str | Path,
    *,
    visual_only: bool = False,
    rgba: tuple[float, float, float, float] | None = None,
    prefix: str | None = None,
) -> tuple[list[mujoco.MjsGeom], np.ndarray]:
    """Add object ``name``'s YCB mesh to ``body`` (frame at the bounding-box centre).

    Returns the geoms and the bounding-box size ``(3,)``. The mesh asset is added
    once per spec and shared by a visual-only marker.
    """
    if name not in OBJECTS:
        raise UnknownNameError(f"unknown object {name!r}; known: {', '.join(OBJECTS)}")
    info = OBJECTS[name]
    path = find_ycb_mesh(root, info.ycb_id)
    lower, upper = mesh_bounds(path)
    centre = 0.5 * (lower + upper)
    mesh_name = f"ycb_{name}"
    if spec.mesh(mesh_name) is None:
        mesh = spec.add_mesh(name=mesh_name, file=str(path.resolve()))
        # The convex hull's volume is well defined even where a scan has holes.
        mesh.inertia = mujoco.mjtMeshInertia.mjMESH_INERTIA_CONVEX
        texture = path.parent / TEXTURE_FILE
        if texture.is_file():
            spec.add_texture(name=f"{mesh_name}_tex", type=mujoco.mjtTexture.mjTEXTURE_2D, file=str(texture.resolve()))
            material = spec.add_material(name=f"{mesh_name}_mat")
            material.textures[mujoco.mjtTextureRole.mjTEXROLE_RGB] = f"{mesh_name}_tex"
    has_material = spec.material(f"{mesh_name}_mat") is not None
    geom = body.add_geom(
        name=f"{prefix or name}_mesh", type=mujoco.mjtGeom.mjGEOM_MESH, meshname=mesh_name, pos=-centre,
    )
    if has_material and rgba is None:
        geom.material = f"{mesh_name}_mat"
    else:
        geom.rgba = rgba or info.rgba
    if visual_only:
        geom.contype = geom.conaffinity = 0
        geom.group = VISUAL_GROUP
        geom.density = 0.0
    else:
        geom.mass = info.mass
        geom.friction = OBJECT_FRICTION
        geom.condim = OBJECT_CONDIM
    return [geom], upper - lower

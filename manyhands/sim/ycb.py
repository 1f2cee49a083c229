"""Real YCB meshes from a directory in the official layout, as an alternative to primitives.

The official YCB download unpacks to ``<root>/<object_id>/<variant>/textured.obj``
(variants ``google_16k``, ``tsdf``, ``poisson``), e.g.
``<root>/005_tomato_soup_can/google_16k/textured.obj``, with ``texture_map.png``
beside it. Meshes are in metres with z up. MuJoCo collides with the convex hull of
a mesh, which suits the cans and the bottle; the mug's cavity is lost (use the
primitive mug, :mod:`manyhands.sim.objects`, to hook a finger inside it).

Like the primitives, the object's body frame is put at the centre of the mesh's
bounding box, and the object weighs its real YCB mass.

Where the YCB set lives is the env option ``ycb_root``; the command line takes
it as ``--ycb-root`` or from ``$MANYHANDS_YCB_ROOT`` (:func:`ycb_root_option`).
Without either the primitives are used, and nothing is ever downloaded. A mesh
in other units than metres is refused (its size is checked against the object's).
"""

from __future__ import annotations

import os
from pathlib import Path

import mujoco
import numpy as np

from manyhands.errors import UnknownNameError, UserError
from manyhands.sim.objects import OBJECT_CONDIM, OBJECT_FRICTION, OBJECTS, VISUAL_GROUP

YCB_VARIANTS: tuple[str, ...] = ("google_16k", "tsdf", "poisson")
MESH_FILE = "textured.obj"
TEXTURE_FILE = "texture_map.png"
YCB_ROOT_ENV = "MANYHANDS_YCB_ROOT"
# A scan's bounding box may differ from the published size (a label, a lid); by more than
# this factor the mesh is in other units (millimetres) or is another object.
SIZE_TOLERANCE = 1.5


class YcbMeshNotFound(UserError, FileNotFoundError):
    """The YCB folder lacks an object's mesh (a ``UserError``, and a ``FileNotFoundError`` for lookups)."""


def find_ycb_mesh(root: str | Path, object_id: str, variants: tuple[str, ...] = YCB_VARIANTS) -> Path:
    """Path of ``<root>/<object_id>/<variant>/textured.obj`` for the first variant present."""
    root = Path(root).expanduser()
    tried = []
    for variant in variants:
        path = root / object_id / variant / MESH_FILE
        if path.is_file():
            return path
        tried.append(str(path))
    raise YcbMeshNotFound(f"no YCB mesh for {object_id!r}; looked for: {', '.join(tried)}")


def check_ycb_root(root: str | Path, object_id: str) -> Path:
    """``root`` as a Path, once it is a folder holding ``object_id``'s mesh (else one line saying what is missing)."""
    if not isinstance(root, str | Path) or not str(root):
        raise UserError(f"ycb_root must be a folder path, got {root!r}")
    path = Path(root).expanduser()
    if not path.is_dir():
        raise UserError(f"ycb_root {path} is not a folder (the YCB object set, e.g. "
                        f"{path / object_id / YCB_VARIANTS[0] / MESH_FILE})")
    find_ycb_mesh(path, object_id)
    return path


def ycb_root_option(flag: str | Path | None, applies: bool) -> Path | None:
    """The YCB folder a command uses: ``--ycb-root``, else ``$MANYHANDS_YCB_ROOT`` where it ``applies``.

    The variable is a standing default, so it is left out where the object has no
    YCB mesh (an added or a novel object, a door); a flag given there is passed on,
    for the env to refuse.
    """
    if flag is not None:
        return Path(flag)
    value = os.environ.get(YCB_ROOT_ENV, "").strip()
    if not value or not applies:
        return None
    path = Path(value).expanduser()
    if not path.is_dir():
        raise UserError(f"${YCB_ROOT_ENV}={value} is not a folder (the YCB object set)")
    return path


def read_obj_vertices(path: str | Path) -> np.ndarray:
    """The vertex positions ``(N, 3)`` of a Wavefront OBJ file (only ``v`` lines are read)."""
    vertices = []
    with open(path, encoding="utf-8", errors="replace") as f:
        for number, line in enumerate(f, 1):
            if line.startswith("v "):
                try:
                    x, y, z = (float(v) for v in line.split()[1:4])
                except ValueError:
                    raise UserError(f"{path}:{number}: a vertex needs 3 numbers, got {line.strip()[:80]!r}") from None
                vertices.append([x, y, z])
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
    ratio = float((upper - lower).max() / max(info.size))
    if not 1.0 / SIZE_TOLERANCE <= ratio <= SIZE_TOLERANCE:
        raise UserError(f"{path}: the mesh is {1000 * (upper - lower).max():.4g} mm across, {name} is "
                        f"{1000 * max(info.size):.0f} mm: YCB meshes are in metres")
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

"""The user's object library: mesh objects added with ``manyhands objects add``, kept on disk by name.

Each object is a folder ``<library>/<name>/`` holding ``object.json`` (mass,
centre of mass, inertia, friction, colour and where the figures came from),
``mesh.npz`` (the visual mesh and the convex hulls, in the body frame) and
``picture.png``. A folder appears whole or not at all: it is written under a
temporary name and renamed. Loading an object needs numpy and MuJoCo only, so a
Relocate env built from a library object imports neither trimesh nor CoACD.

The library lives at ``$MANYHANDS_HOME/objects``, else
``$XDG_DATA_HOME/manyhands/objects``, else ``~/.local/share/manyhands/objects``:
a data folder, unlike :func:`manyhands.user_cache.cache_dir` (files that may be
deleted at any time).
"""

from __future__ import annotations

import json
import math
import os
import re
import shutil
import zipfile
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from manyhands.errors import UnknownNameError, UserError
from manyhands.files import fsync_path
from manyhands.sim.mesh_objects import MeshObject, MeshProvenance
from manyhands.sim.objects import OBJECTS

HOME_ENV = "MANYHANDS_HOME"
FORMAT = 1
OBJECT_FILE, MESH_FILE, PICTURE_FILE = "object.json", "mesh.npz", "picture.png"
NAME_PATTERN = re.compile(r"[a-z][a-z0-9_]{0,47}")
MAX_JSON_BYTES = 1 << 20


def library_dir() -> Path:
    """``$MANYHANDS_HOME/objects``, else ``$XDG_DATA_HOME/manyhands/objects``, else ``~/.local/share/manyhands/objects``."""
    if os.environ.get(HOME_ENV):
        return Path(os.environ[HOME_ENV]).expanduser() / "objects"
    base = os.environ.get("XDG_DATA_HOME") or os.path.join(os.path.expanduser("~"), ".local", "share")
    return Path(base) / "manyhands" / "objects"


def check_name(name: object) -> str:
    """A valid name for a new object: lower-case letters, digits and ``_``, and no built-in object's name."""
    if not isinstance(name, str) or not NAME_PATTERN.fullmatch(name):
        raise UserError(f"object name {name!r} must be 1-48 lower-case letters, digits or '_', starting with a letter")
    if name in OBJECTS:
        raise UserError(f"object name {name!r} is a built-in object's; choose another name")
    return name


@dataclass(frozen=True)
class LibraryEntry:
    """One folder of the library as listed: its object, or why it could not be read."""

    name: str
    path: Path
    object: MeshObject | None
    error: str = ""


def _root(root: str | Path | None) -> Path:
    return Path(root) if root is not None else library_dir()


def object_names(root: str | Path | None = None) -> list[str]:
    """Names of the objects in the library, sorted (folders being written or removed are left out)."""
    folder = _root(root)
    if not folder.is_dir():
        return []
    return sorted(p.name for p in folder.iterdir()
                  if NAME_PATTERN.fullmatch(p.name) and (p / OBJECT_FILE).is_file())


def save_object(obj: MeshObject, picture: np.ndarray | None = None, root: str | Path | None = None) -> Path:
    """Write ``obj`` (and its picture) as ``<library>/<name>/``; an object of that name is never replaced."""
    import imageio.v2 as imageio

    name = check_name(obj.name)
    folder = _root(root)
    final = folder / name
    if final.exists():
        raise UserError(f"object {name!r} exists in {folder}; remove it first (manyhands objects remove {name})")
    folder.mkdir(parents=True, exist_ok=True)
    tmp = folder / f".{name}.tmp-{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir()
    try:
        record = {
            "format": FORMAT, "name": name, "mass": obj.mass, "com": list(obj.com), "inertia": list(obj.inertia),
            "friction": obj.friction, "rgba": list(obj.rgba), "size": list(obj.size), "hulls": len(obj.hulls),
            "provenance": None if obj.provenance is None else asdict(obj.provenance),
        }
        (tmp / OBJECT_FILE).write_text(json.dumps(record, indent=2) + "\n")
        counts = np.array([len(h) for h in obj.hulls], dtype=np.int64)
        with open(tmp / MESH_FILE, "wb") as f:
            np.savez_compressed(f, visual_vertices=obj.visual_vertices, visual_faces=obj.visual_faces,
                                hull_vertices=np.concatenate(obj.hulls), hull_counts=counts)
        if picture is not None:
            imageio.imwrite(tmp / PICTURE_FILE, picture)
        for path in tmp.iterdir():
            fsync_path(path)
        if final.exists():  # added meanwhile by another process: keep theirs
            raise UserError(f"object {name!r} was added to {folder} meanwhile; it is never replaced")
        os.rename(tmp, final)
        fsync_path(folder)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return final


def remove_object(name: str, root: str | Path | None = None) -> Path:
    """Delete the library object ``name`` (its folder); returns the folder it was in."""
    folder = _find(name, root)
    # Renamed first, so no reader ever sees half a folder.
    doomed = folder.with_name(f".{folder.name}.removing-{os.getpid()}")
    os.rename(folder, doomed)
    shutil.rmtree(doomed)
    return folder


def _find(name: object, root: str | Path | None, builtin: tuple[str, ...] = ()) -> Path:
    folder = _root(root)
    if isinstance(name, str) and NAME_PATTERN.fullmatch(name) and (folder / name / OBJECT_FILE).is_file():
        return folder / name
    added = object_names(root)
    known = f"added: {', '.join(added)}" if added else f"none added to {folder}: manyhands objects add"
    if builtin:
        raise UnknownNameError(f"object must be one of {', '.join(builtin)}, or an object added from a mesh "
                               f"({known}); got {name!r}")
    raise UnknownNameError(f"unknown object {name!r}; {known}")


def load_object(name: str, root: str | Path | None = None, builtin: tuple[str, ...] = ()) -> MeshObject:
    """The library object ``name``, checked; an unknown name's error lists ``builtin`` and the added objects."""
    folder = _find(name, root, builtin)
    where = folder / OBJECT_FILE
    try:
        if where.stat().st_size > MAX_JSON_BYTES:
            raise UserError(f"{where}: larger than {MAX_JSON_BYTES} bytes; not an object record")
        record = json.loads(where.read_text())
        with np.load(folder / MESH_FILE, allow_pickle=False) as arrays:
            mesh = {key: arrays[key] for key in ("visual_vertices", "visual_faces", "hull_vertices", "hull_counts")}
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as exc:
        raise UserError(f"object {name!r} in {folder} is damaged ({type(exc).__name__}: {exc}); "
                        f"remove it (manyhands objects remove {name}) and add it again") from exc
    return _object_from(record, mesh, folder)


def _floats(record: dict, key: str, n: int, where: Path) -> tuple[float, ...]:
    """``record[key]``: ``n`` finite numbers (a bare number where ``n`` is 1)."""
    value = record.get(key)
    if n == 1 and isinstance(value, int | float) and not isinstance(value, bool):
        value = [value]
    if not (isinstance(value, list) and len(value) == n and all(isinstance(x, int | float) for x in value)
            and all(math.isfinite(x) for x in value)):
        raise UserError(f"{where}: {key!r} must be {'a finite number' if n == 1 else f'{n} finite numbers'}, "
                        f"got {value!r}"[:300])
    return tuple(float(x) for x in value)


def _object_from(record: object, mesh: dict[str, np.ndarray], folder: Path) -> MeshObject:
    where = folder / OBJECT_FILE
    if not isinstance(record, dict) or record.get("format") != FORMAT:
        raise UserError(f"{where}: not a format-{FORMAT} object record")
    if record.get("name") != folder.name:
        raise UserError(f"{where}: names object {record.get('name')!r}, but its folder is {folder.name!r}")
    (mass,) = _floats(record, "mass", 1, where)
    (friction,) = _floats(record, "friction", 1, where)
    com = _floats(record, "com", 3, where)
    inertia = _floats(record, "inertia", 6, where)
    rgba = _floats(record, "rgba", 4, where)
    if mass <= 0 or friction <= 0:
        raise UserError(f"{where}: mass and friction must be positive")
    ixx, iyy, izz, ixy, ixz, iyz = inertia
    if np.linalg.eigvalsh(np.array([[ixx, ixy, ixz], [ixy, iyy, iyz], [ixz, iyz, izz]])).min() <= 0:
        raise UserError(f"{where}: the inertia is not positive definite")
    vertices, faces = mesh["visual_vertices"], mesh["visual_faces"]
    hull_vertices, counts = mesh["hull_vertices"], mesh["hull_counts"]
    bad = ""
    if vertices.ndim != 2 or vertices.shape[1] != 3 or len(vertices) < 4 or not np.isfinite(vertices).all():
        bad = "visual vertices"
    elif (faces.ndim != 2 or faces.shape[1] != 3 or len(faces) == 0 or faces.dtype.kind not in "iu"
          or faces.min() < 0 or faces.max() >= len(vertices)):
        bad = "visual faces"
    elif (hull_vertices.ndim != 2 or hull_vertices.shape[1] != 3 or not np.isfinite(hull_vertices).all()
          or counts.ndim != 1 or len(counts) == 0 or counts.dtype.kind not in "iu" or counts.min() < 4
          or counts.sum() != len(hull_vertices)):
        bad = "hulls"
    if bad:
        raise UserError(f"{folder / MESH_FILE}: its {bad} are malformed")
    hulls = tuple(np.split(hull_vertices.astype(float), np.cumsum(counts)[:-1]))
    provenance = None
    if isinstance(record.get("provenance"), dict):
        try:
            provenance = MeshProvenance(**record["provenance"])
        except TypeError:
            provenance = None  # the report's facts only; the object itself is complete without them
    return MeshObject(
        name=folder.name, visual_vertices=vertices.astype(float), visual_faces=faces.astype(np.int32), hulls=hulls,
        mass=mass, com=com, inertia=inertia, friction=friction, rgba=rgba, provenance=provenance,
    )


def list_objects(root: str | Path | None = None) -> list[LibraryEntry]:
    """Every object of the library, each loaded, or with the reason it could not be."""
    entries = []
    for name in object_names(root):
        try:
            entries.append(LibraryEntry(name, _root(root) / name, load_object(name, root)))
        except UserError as exc:
            entries.append(LibraryEntry(name, _root(root) / name, None, str(exc)))
    return entries

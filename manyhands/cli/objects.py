"""``manyhands objects``: add your own objects from meshes (Relocate's ``--object NAME``), list, show, remove them."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from manyhands.errors import UserError


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``objects`` command group."""
    # Flags default to None and the library's defaults apply: building the parser imports no MuJoCo.
    objects = subparsers.add_parser("objects", help="your own task objects from meshes: add, list, info, remove")
    sub = objects.add_subparsers(dest="objects_command", required=True)

    p = sub.add_parser("add", help="make a MuJoCo object from a mesh (convex decomposition, inertia) and keep it "
                                   "for Relocate's --object")
    p.add_argument("name", help="the object's name: lower-case letters, digits, '_'")
    p.add_argument("--mesh", type=Path, required=True,
                   help="FILE.obj, .stl or .ply, in metres with z up (see --scale)")
    weight = p.add_mutually_exclusive_group()
    weight.add_argument("--mass", type=float, help="kg (an open, non-watertight mesh needs it)")
    weight.add_argument("--density", type=float,
                        help="kg/m^3 of a watertight mesh (default 1000, water)")
    p.add_argument("--friction", type=float, help="sliding friction coefficient (default 0.8, the task objects')")
    p.add_argument("--scale", type=float, default=1.0, help="multiplies the file's coordinates (0.001: millimetres)")
    p.add_argument("--threshold", type=float,
                   help="CoACD concavity threshold, 0.01..1 (default 0.05): lower gives more, tighter convex hulls")
    p.add_argument("--max-hulls", type=int, help="at most this many convex hulls (default 32)")
    p.add_argument("--json", action="store_true", help="print the report as JSON")
    p.set_defaults(func=_add)

    p = sub.add_parser("list", help="the added objects")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_list)

    p = sub.add_parser("info", help="an added object's report (size, mass, inertia, hulls, picture)")
    p.add_argument("name")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_info)

    p = sub.add_parser("remove", help="delete an added object")
    p.add_argument("name")
    p.set_defaults(func=_remove)


def _add(args: argparse.Namespace) -> int:
    from manyhands.sim.rendering import choose_gl_backend

    try:
        choose_gl_backend()  # before MuJoCo is imported: it reads MUJOCO_GL once
    except UserError as exc:
        no_gl = str(exc)
    else:
        no_gl = ""
    from manyhands.sim.mesh_objects import DecompositionConfig, build_mesh_object, render_preview
    from manyhands.sim.object_library import check_name, library_dir, save_object

    name = check_name(args.name)
    if (library_dir() / name).exists():  # before minutes of decomposition, not after
        raise UserError(f"object {name!r} exists in {library_dir()}; remove it first (manyhands objects remove {name})")
    given = {"threshold": args.threshold, "max_hulls": args.max_hulls}
    config = DecompositionConfig(**{k: v for k, v in given.items() if v is not None})
    extra = {} if args.friction is None else {"friction": args.friction}
    obj = build_mesh_object(args.mesh, name, mass=args.mass, density=args.density, scale=args.scale, config=config,
                            **extra)
    picture = None
    if not no_gl:
        try:
            picture = render_preview(obj)
        except UserError as exc:
            no_gl = str(exc)
    folder = save_object(obj, picture)
    if no_gl:
        print(f"manyhands: note: no picture: {no_gl}", file=sys.stderr)
    _print_report(obj, folder, args.json, added=True)
    return 0


def _report(obj, folder: Path) -> dict:
    import numpy as np

    from manyhands.sim.object_library import PICTURE_FILE

    p = obj.provenance
    picture = folder / PICTURE_FILE
    return {
        "name": obj.name, "folder": str(folder), "size_m": list(obj.size), "mass_kg": obj.mass,
        "com_m": list(obj.com), "inertia_kg_m2": list(obj.inertia),
        "principal_moments_kg_m2": np.linalg.eigvalsh(obj.inertia_matrix()).tolist(), "friction": obj.friction,
        "hulls": len(obj.hulls), "picture": str(picture) if picture.is_file() else None,
        "provenance": None if p is None else vars(p),
    }


def _print_report(obj, folder: Path, as_json: bool, added: bool = False) -> None:
    report = _report(obj, folder)
    if as_json:
        print(json.dumps(report, indent=2))
        return
    p = obj.provenance
    sx, sy, sz = (1000 * s for s in obj.size)
    print(f"{'added' if added else 'object'} {obj.name}: {folder}")
    if p is not None:
        print(f"  mesh       {p.source}: {p.faces} faces, {_closure(p)}, "
              f"scale {p.scale:g}")
    print(f"  size       {sx:.1f} x {sy:.1f} x {sz:.1f} mm (x y z; z up)")
    mass = f"  mass       {obj.mass:.4g} kg"
    if p is not None:
        mass += f" ({'given' if p.mass_from == 'mass' else 'from the density'})"
        if p.mesh_volume:
            mass += f"; volume {p.mesh_volume * 1e6:.4g} cm^3, density {obj.mass / p.mesh_volume:.4g} kg/m^3"
    print(mass)
    cx, cy, cz = (round(1000 * c, 1) + 0.0 for c in obj.com)  # + 0.0: no "-0.0"
    moments = " ".join(f"{m:.3g}" for m in report["principal_moments_kg_m2"])
    method = f"{p.inertia_method}; " if p is not None else ""
    print(f"  inertia    {method}centre of mass ({cx:+.1f}, {cy:+.1f}, {cz:+.1f}) mm from the box centre; "
          f"principal moments {moments} kg m^2")
    hulls = f"  collision  {len(obj.hulls)} convex hull{'s' if len(obj.hulls) != 1 else ''}"
    if p is not None:
        hulls += f" (CoACD threshold {p.threshold:g}) in {p.decompose_seconds:.1f} s"
        if p.mesh_volume:
            hulls += f"; they hold {100 * p.hull_volume / p.mesh_volume:.0f} % of the mesh's volume"
    print(hulls)
    print(f"  friction   {obj.friction:g}")
    print(f"  picture    {report['picture'] or 'none'}")
    if added:
        print(f"use it:      manyhands envs render Relocate-v0 --object {obj.name} --out {obj.name}.png")


def _closure(p) -> str:
    if not p.watertight:
        return "open (not watertight)"
    return "watertight once small holes were filled" if p.holes_filled else "watertight"


def _list(args: argparse.Namespace) -> int:
    from manyhands.sim.object_library import library_dir, list_objects

    entries = list_objects()
    if args.json:
        rows = [_report(e.object, e.path) if e.object is not None else {"name": e.name, "error": e.error}
                for e in entries]
        print(json.dumps({"library": str(library_dir()), "objects": rows}, indent=2))
        return 0
    if not entries:
        print(f"no objects added yet ({library_dir()}); add one: manyhands objects add NAME --mesh FILE")
        return 0
    print(f"{'name':24s} {'size (mm)':>18s} {'mass (kg)':>10s} {'hulls':>6s}  inertia")
    for e in entries:
        if e.object is None:
            print(f"{e.name:24s} unreadable: {e.error}")
            continue
        o = e.object
        size = " x ".join(f"{1000 * s:.0f}" for s in o.size)
        method = o.provenance.inertia_method if o.provenance is not None else "?"
        print(f"{o.name:24s} {size:>18s} {o.mass:10.3f} {len(o.hulls):6d}  {method}")
    print(f"({len(entries)} in {library_dir()})")
    return 0


def _info(args: argparse.Namespace) -> int:
    from manyhands.sim.object_library import library_dir, load_object

    obj = load_object(args.name)
    _print_report(obj, library_dir() / obj.name, args.json)
    return 0


def _remove(args: argparse.Namespace) -> int:
    from manyhands.sim.object_library import remove_object

    folder = remove_object(args.name)
    print(f"removed {args.name} ({folder})")
    return 0

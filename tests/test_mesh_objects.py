"""Objects from meshes (``manyhands objects``): decomposition, inertia against analytic values, the library, Relocate.

Also ``--ycb-root`` / ``$MANYHANDS_YCB_ROOT`` on a fake YCB tree of small OBJ files.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

trimesh = pytest.importorskip("trimesh", reason="objects from meshes need trimesh: pip install 'manyhands[objects]'")
pytest.importorskip("coacd", reason="objects from meshes need CoACD: pip install 'manyhands[objects]'")

import gymnasium as gym
import mujoco

from manyhands.cli.main import main
from manyhands.errors import UnknownNameError, UserError
from manyhands.sim.mesh_objects import DecompositionConfig, MeshObject, build_mesh_object, check_compiles
from manyhands.sim.object_library import library_dir, list_objects, load_object, save_object

RELOCATE = "manyhands/Relocate-v0"
# CoACD at a coarse setting: a mug in about 2 s instead of 15 (the hull count, not its quality, is tested).
QUICK = DecompositionConfig(threshold=0.1, resolution=500, preprocess_resolution=30, mcts_iterations=30,
                            mcts_nodes=10)
needs_gl = pytest.mark.skipif(
    os.environ.get("MUJOCO_GL") not in ("egl", "osmesa") and "DISPLAY" in os.environ,
    reason="offscreen rendering needs MUJOCO_GL=egl (set by the CLI when there is no display)",
)


@pytest.fixture(autouse=True)
def library(tmp_path, monkeypatch) -> Path:
    """Every test gets an empty object library of its own (and no YCB folder from the environment)."""
    monkeypatch.setenv("MANYHANDS_HOME", str(tmp_path / "home"))
    monkeypatch.delenv("MANYHANDS_YCB_ROOT", raising=False)
    return tmp_path / "home" / "objects"


def _box_file(tmp_path: Path, size=(0.102, 0.051, 0.083), suffix=".stl") -> Path:
    path = tmp_path / f"box{suffix}"
    trimesh.creation.box(size).export(path)
    return path


def _cup(outer=0.04, inner=0.036, height=0.081, base=0.004, sections=64):
    """A mug without a handle: a cylinder hollowed from the top, revolved from its (r, z) profile."""
    profile = [[0.0, 0.0], [outer, 0.0], [outer, height], [inner, height], [inner, base], [0.0, base]]
    return trimesh.creation.revolve(np.array(profile), sections=sections)


def _analytic_cup(density, outer=0.04, inner=0.036, height=0.081, base=0.004):
    """Mass, centre-of-mass height above the bottom, Ixx (= Iyy) and Izz about the centre of mass of :func:`_cup`."""
    m_base = density * math.pi * outer**2 * base
    m_wall = density * math.pi * (outer**2 - inner**2) * (height - base)
    z_base, z_wall = 0.5 * base, base + 0.5 * (height - base)
    mass = m_base + m_wall
    z = (m_base * z_base + m_wall * z_wall) / mass
    ixx = (m_base * (3 * outer**2 + base**2) / 12 + m_base * (z_base - z) ** 2
           + m_wall * (3 * (outer**2 + inner**2) + (height - base) ** 2) / 12 + m_wall * (z_wall - z) ** 2)
    izz = m_base * outer**2 / 2 + m_wall * (outer**2 + inner**2) / 2
    return mass, z, ixx, izz


def _compiled_body(obj: MeshObject) -> tuple[float, np.ndarray, np.ndarray]:
    """MuJoCo's mass, principal moments and centre of mass of the object's body, as compiled."""
    model = check_compiles(obj)
    body = model.body("object").id
    return float(model.body_mass[body]), np.sort(model.body_inertia[body]), model.body_ipos[body].copy()


# ----------------------------------------------------------------- inertia against analytic values
def test_box_of_known_density_has_the_analytic_mass_and_inertia(tmp_path):
    a, b, c = 0.102, 0.051, 0.083
    obj = build_mesh_object(_box_file(tmp_path), "meat_box", density=800.0)
    mass = 800.0 * a * b * c
    assert obj.mass == pytest.approx(mass, rel=1e-6)
    np.testing.assert_allclose(obj.com, 0.0, atol=1e-9)
    expected = mass / 12 * np.array([b * b + c * c, a * a + c * c, a * a + b * b])
    np.testing.assert_allclose(obj.inertia[:3], expected, rtol=1e-5)
    np.testing.assert_allclose(obj.inertia[3:], 0.0, atol=1e-12)
    np.testing.assert_allclose(obj.size, (a, b, c), rtol=1e-6)
    assert obj.provenance.inertia_method == "exact mesh" and len(obj.hulls) == 1
    # What MuJoCo simulates is what was computed, not its own estimate from the geoms.
    body_mass, moments, com = _compiled_body(obj)
    assert body_mass == pytest.approx(mass)
    np.testing.assert_allclose(moments, np.sort(expected), rtol=1e-5)
    np.testing.assert_allclose(com, 0.0, atol=1e-9)


def test_cylinder_from_an_obj_file_with_a_given_mass(tmp_path):
    r, h, mass = 0.033, 0.101, 0.349
    path = tmp_path / "can.obj"
    trimesh.creation.cylinder(r, h, sections=128).export(path)
    obj = build_mesh_object(path, "soup", mass=mass, friction=1.1)
    assert obj.mass == pytest.approx(mass)
    # A 128-gon holds 99.96 % of the circle's area.
    np.testing.assert_allclose(obj.inertia[:3], [mass * (3 * r * r + h * h) / 12] * 2 + [mass * r * r / 2], rtol=2e-3)
    assert obj.friction == 1.1 and obj.provenance.mass_from == "mass"


def test_non_convex_mug_shape_exact_inertia_and_several_hulls(tmp_path):
    path = tmp_path / "cup.ply"
    _cup().export(path)
    obj = build_mesh_object(path, "cup", density=1000.0, config=QUICK)
    mass, z, ixx, izz = _analytic_cup(1000.0)
    # A 64-gon holds 99.84 % of the circle's area.
    assert obj.mass == pytest.approx(mass, rel=3e-3)
    assert obj.com[2] == pytest.approx(z - 0.5 * 0.081, abs=2e-4)  # the base pulls it below the box centre
    np.testing.assert_allclose(np.sort(obj.inertia[:3]), np.sort([ixx, ixx, izz]), rtol=5e-3)
    # The hollow needs several convex pieces, and together they hold more than the cup: inertia from
    # them (or MuJoCo's LEGACY mesh inertia) would over-count the mass; the exact one does not.
    assert len(obj.hulls) > 1
    assert obj.provenance.hull_volume > 1.05 * obj.provenance.mesh_volume
    body_mass, moments, com = _compiled_body(obj)
    assert body_mass == pytest.approx(obj.mass) and com[2] == pytest.approx(obj.com[2])
    np.testing.assert_allclose(moments, np.sort(np.linalg.eigvalsh(obj.inertia_matrix())), rtol=1e-6)
    model = check_compiles(obj)
    hull_geoms = [g for g in range(model.ngeom) if model.geom_contype[g] and model.geom_bodyid[g] == 1]
    assert len(hull_geoms) == len(obj.hulls) and all(model.geom_group[g] == 3 for g in hull_geoms)


def test_small_holes_are_filled_so_the_mesh_has_a_volume(tmp_path):
    r, h = 0.03, 0.08
    can = trimesh.creation.cylinder(r, h, sections=32)
    side = np.flatnonzero(np.abs(can.face_normals[:, 2]) < 0.1)
    can.update_faces(np.arange(len(can.faces)) != side[0])  # a scan missing a triangle of its side
    assert not can.is_watertight
    path = tmp_path / "holed_can.obj"
    can.export(path)
    obj = build_mesh_object(path, "holed_can", density=500.0)
    assert obj.provenance.holes_filled and obj.provenance.inertia_method == "exact mesh"
    volume = 0.5 * 32 * r * r * math.sin(2 * math.pi / 32) * h  # the 32-gon prism
    assert obj.mass == pytest.approx(500.0 * volume, rel=1e-6)


def _open_top_can(tmp_path: Path) -> Path:
    """A can without its lid: a hole no filling closes (32 edges)."""
    can = trimesh.creation.cylinder(0.03, 0.08, sections=32)
    can.update_faces(can.triangles_center[:, 2] < 0.039)
    path = tmp_path / "open_can.obj"
    can.export(path)
    return path


def test_an_open_mesh_has_no_volume_for_a_density(tmp_path):
    path = _open_top_can(tmp_path)
    with pytest.raises(UserError, match="not watertight.*--mass"):
        build_mesh_object(path, "open_can", density=500.0)
    with pytest.raises(UserError, match="not watertight"):
        build_mesh_object(path, "open_can")  # the default density needs a volume too


@pytest.mark.slow
def test_an_open_mesh_with_a_mass_gets_its_inertia_from_the_hulls(tmp_path):
    # CoACD reads an open surface as a thin shell (a minute of decomposition): a cup of thin walls.
    obj = build_mesh_object(_open_top_can(tmp_path), "open_can", mass=0.2, config=QUICK)
    assert obj.provenance.inertia_method == "convex hulls" and obj.provenance.mesh_volume is None
    assert obj.mass == pytest.approx(0.2) and len(obj.hulls) > 1
    # A shell's moments exceed the solid's; its centre of mass sits below the box centre (no lid).
    solid = [0.2 * (3 * 0.03**2 + 0.08**2) / 12] * 2 + [0.2 * 0.03**2 / 2]
    assert (np.asarray(obj.inertia[:3]) > solid).all() and obj.com[2] < -0.002


def test_hull_union_inertia_uses_the_parallel_axis_theorem():
    from manyhands.sim.mesh_objects import hull_mass_properties

    # Two boxes side by side along x (no overlap): 60 x 40 x 30 mm at x < 0, 20 x 20 x 20 mm at x > 0.
    a = trimesh.creation.box((0.06, 0.04, 0.03))
    a.apply_translation((-0.03, 0.0, 0.0))
    b = trimesh.creation.box((0.02, 0.02, 0.02))
    b.apply_translation((0.01, 0.0, 0.0))
    props = hull_mass_properties([np.asarray(a.vertices), np.asarray(b.vertices)], mass=1.0)
    va, vb = 0.06 * 0.04 * 0.03, 0.02**3
    ma, mb = va / (va + vb), vb / (va + vb)
    x = ma * -0.03 + mb * 0.01
    assert props.volume == pytest.approx(va + vb)
    np.testing.assert_allclose(props.com, [x, 0.0, 0.0], atol=1e-12)
    iyy = (ma * (0.06**2 + 0.03**2) / 12 + ma * (-0.03 - x) ** 2
           + mb * (0.02**2 + 0.02**2) / 12 + mb * (0.01 - x) ** 2)
    izz = (ma * (0.06**2 + 0.04**2) / 12 + ma * (-0.03 - x) ** 2
           + mb * (0.02**2 + 0.02**2) / 12 + mb * (0.01 - x) ** 2)
    ixx = ma * (0.04**2 + 0.03**2) / 12 + mb * (0.02**2 + 0.02**2) / 12
    np.testing.assert_allclose(np.diag(props.inertia), [ixx, iyy, izz], rtol=1e-9)
    np.testing.assert_allclose(props.inertia - np.diag(np.diag(props.inertia)), 0.0, atol=1e-15)


def test_scale_turns_millimetres_into_metres(tmp_path):
    path = tmp_path / "box_mm.stl"
    trimesh.creation.box((102.0, 51.0, 83.0)).export(path)
    with pytest.raises(UserError, match=r"--scale 0\.001"):
        build_mesh_object(path, "mm_box", mass=0.37)
    obj = build_mesh_object(path, "mm_box", mass=0.37, scale=0.001)
    np.testing.assert_allclose(obj.size, (0.102, 0.051, 0.083), rtol=1e-6)


# ----------------------------------------------------------------- bad input: one line each
def _refused(capsys, library: Path, *argv: str) -> str:
    code = main(list(argv))
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert code == 2, err
    assert len(lines) == 1 and lines[0].startswith("manyhands: error: "), err
    assert "Traceback" not in err
    assert not library.exists() or not any(library.iterdir()), "a refused add left something in the library"
    return lines[0]


@pytest.mark.parametrize(("make", "args", "expected"), [
    ("open", ["--density", "700"], "not watertight"),
    ("empty", [], "no triangles"),
    ("garbage", [], "not a readable .obj mesh|no triangles"),
    ("missing", [], "no such file"),
    ("txt", [], "must be .obj, .stl, .ply"),
    ("box", ["--scale", "1000"], "mm across"),
    ("box", ["--scale", "0"], "--scale must be a positive number"),
    ("box", ["--scale", "nan"], "--scale must be a positive number"),
    ("box", ["--mass", "-1"], "--mass must be from"),
    ("box", ["--mass", "inf"], "--mass must be from"),
    ("box", ["--density", "1e9"], "--density must be from"),
    ("box", ["--friction", "0"], "--friction must be from"),
    ("box", ["--threshold", "3"], "--threshold must be from"),
    ("flat", [], "thin"),
])
def test_bad_meshes_and_flags_get_one_line(tmp_path, capsys, library, make, args, expected):
    if make == "open":
        mesh = _open_top_can(tmp_path)
    elif make == "empty":
        mesh = tmp_path / "empty.obj"
        mesh.write_text("")
    elif make == "garbage":
        mesh = tmp_path / "garbage.obj"
        mesh.write_bytes(b"\x00\xff" * 100 + b"\nf 1 2 3\n")
    elif make == "missing":
        mesh = tmp_path / "nowhere.obj"
    elif make == "txt":
        mesh = tmp_path / "mesh.txt"
        mesh.write_text("v 0 0 0\n")
    elif make == "flat":
        mesh = tmp_path / "sheet.stl"
        trimesh.creation.box((0.1, 0.1, 0.0002)).export(mesh)
    else:
        mesh = _box_file(tmp_path)
    line = _refused(capsys, library, "objects", "add", "thing", "--mesh", str(mesh), *args)
    assert any(part in line for part in expected.split("|")), line


@pytest.mark.parametrize(("name", "expected"), [
    ("tomato_soup_can", "built-in"), ("mug", "built-in"), ("novel_box", "built-in"),
    ("Bad Name", "lower-case"), ("9lives", "starting with a letter"), ("a" * 60, "1-48"),
])
def test_names_that_clash_or_are_malformed_are_refused(tmp_path, capsys, library, name, expected):
    line = _refused(capsys, library, "objects", "add", name, "--mesh", str(_box_file(tmp_path)))
    assert expected in line


def test_an_added_object_is_never_replaced(tmp_path, capsys, library):
    box = _box_file(tmp_path)
    assert main(["objects", "add", "meat_box", "--mesh", str(box), "--mass", "0.37"]) == 0
    before = (library / "meat_box" / "object.json").read_bytes()
    capsys.readouterr()
    assert main(["objects", "add", "meat_box", "--mesh", str(box), "--mass", "0.5"]) == 2
    assert "exists" in capsys.readouterr().err
    assert (library / "meat_box" / "object.json").read_bytes() == before
    assert main(["objects", "remove", "nothing_here"]) == 2
    assert "unknown object 'nothing_here'" in capsys.readouterr().err


def test_envs_list_names_added_objects_as_relocate_choices(tmp_path, capsys, library):
    assert main(["objects", "add", "meat_box", "--mesh", str(_box_file(tmp_path)), "--mass", "0.37"]) == 0
    capsys.readouterr()
    assert main(["envs", "list", "--json"]) == 0
    envs = {e["id"]: e for e in json.loads(capsys.readouterr().out)["envs"]}
    choices = envs["manyhands/Relocate-v0"]["kwargs"]["object"]["values"]
    assert "meat_box" in choices and "tomato_soup_can" in choices
    assert main(["envs", "list"]) == 0
    assert "meat_box" in capsys.readouterr().out


def test_a_damaged_library_entry_is_one_line(tmp_path, capsys, library):
    obj = build_mesh_object(_box_file(tmp_path), "meat_box", mass=0.37)
    folder = save_object(obj)
    record = json.loads((folder / "object.json").read_text())
    record["inertia"] = [1.0, -1.0, 1.0, 0.0, 0.0, 0.0]
    (folder / "object.json").write_text(json.dumps(record))
    with pytest.raises(UserError, match="not positive definite"):
        load_object("meat_box")
    (folder / "mesh.npz").write_bytes(b"not a zip")
    with pytest.raises(UserError, match="damaged"):
        load_object("meat_box")
    assert main(["objects", "list"]) == 0  # listed as unreadable, not a traceback
    assert "meat_box" in capsys.readouterr().out and list_objects()[0].error


# ----------------------------------------------------------------- the library across processes
def test_added_object_persists_for_another_process(tmp_path, capsys, library):
    assert main(["objects", "add", "meat_box", "--mesh", str(_box_file(tmp_path)), "--mass", "0.370"]) == 0
    out = capsys.readouterr().out
    assert "102.0 x 51.0 x 83.0 mm" in out and "0.37 kg" in out and "1 convex hull" in out
    assert library_dir() == library and (library / "meat_box" / "mesh.npz").is_file()
    env = {**os.environ, "MANYHANDS_HOME": str(library.parent)}
    listed = subprocess.run([sys.executable, "-m", "manyhands.cli.main", "objects", "list", "--json"],
                            capture_output=True, text=True, env=env, check=True)
    rows = json.loads(listed.stdout)["objects"]
    assert [r["name"] for r in rows] == ["meat_box"] and rows[0]["mass_kg"] == pytest.approx(0.37)
    assert rows[0]["provenance"]["inertia_method"] == "exact mesh"
    assert main(["objects", "remove", "meat_box"]) == 0
    assert not (library / "meat_box").exists()
    with pytest.raises(UnknownNameError, match="none added"):
        load_object("meat_box")


def test_an_env_with_an_added_object_needs_neither_trimesh_nor_coacd(tmp_path, library):
    save_object(build_mesh_object(_box_file(tmp_path), "meat_box", mass=0.37))
    code = ("import sys, gymnasium as gym, manyhands; e = gym.make('manyhands/Relocate-v0', object='meat_box'); "
            "e.reset(seed=0); print(sorted({'trimesh', 'coacd'} & set(sys.modules)))")
    env = {**os.environ, "MANYHANDS_HOME": str(library.parent)}
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, check=True)
    assert done.stdout.strip() == "[]"


# ----------------------------------------------------------------- Relocate with an added object
def test_relocate_with_an_added_object_rests_steps_and_renders(tmp_path, library):
    path = tmp_path / "cup.obj"
    _cup().export(path)
    obj = build_mesh_object(path, "cup_like", density=1000.0, config=QUICK)
    save_object(obj)
    env = gym.make(RELOCATE, object="cup_like", render_mode="rgb_array", render_width=64, render_height=48)
    u = env.unwrapped
    assert u.object_info.size == pytest.approx(obj.size) and u.object_info.ycb_id == ""
    body = u.model.body("object").id
    assert u.model.body_mass[body] == pytest.approx(obj.mass)
    env.reset(seed=1)
    start = u.object_pose()[0]
    assert start[2] == pytest.approx(0.5 * obj.size[2], abs=3e-3)  # upright on the table
    for _ in range(40):
        _, reward, _, _, info = env.step(np.zeros(env.action_space.shape, dtype=np.float32))
    assert np.isfinite(reward) and not info["unstable"]
    np.testing.assert_allclose(u.object_pose()[0], start, atol=3e-3)
    frame = env.render()
    assert frame.shape == (48, 64, 3) and frame.std() > 1
    env.close()
    with pytest.raises(UserError, match="not a YCB object"):
        gym.make(RELOCATE, object="cup_like", ycb_root=tmp_path)
    with pytest.raises(UnknownNameError, match="novel_box.*cup_like"):
        gym.make(RELOCATE, object="teapot")


@needs_gl
def test_objects_add_picture_and_envs_render_with_the_object(tmp_path, capsys, library):
    import imageio.v2 as imageio

    assert main(["objects", "add", "meat_box", "--mesh", str(_box_file(tmp_path)), "--density", "860"]) == 0
    picture = imageio.imread(library / "meat_box" / "picture.png")
    assert picture.shape == (320, 640, 3) and picture.std() > 5
    assert main(["objects", "info", "meat_box"]) == 0
    assert "picture.png" in capsys.readouterr().out
    out = tmp_path / "scene.png"
    assert main(["envs", "render", "Relocate-v0", "--object", "meat_box", "--out", str(out),
                 "--width", "96", "--height", "72"]) == 0
    assert imageio.imread(out).shape == (72, 96, 3)


# ----------------------------------------------------------------- --ycb-root on a fake YCB tree
YCB_SHAPES = {
    "005_tomato_soup_can": lambda: trimesh.creation.cylinder(0.033, 0.101, sections=16),
    "010_potted_meat_can": lambda: trimesh.creation.box((0.102, 0.051, 0.083)),
    "006_mustard_bottle": lambda: trimesh.creation.box((0.095, 0.057, 0.190)),
}


def _fake_ycb(root: Path, scale: float = 1.0) -> Path:
    for object_id, make in YCB_SHAPES.items():
        mesh = make()
        mesh.apply_scale(scale)
        mesh.apply_translation((0.01, -0.02, 0.5 * mesh.extents[2]))  # standing on z = 0, off centre
        folder = root / object_id / "google_16k"
        folder.mkdir(parents=True)
        mesh.export(folder / "textured.obj")
    return root


@pytest.mark.parametrize("name", ["tomato_soup_can", "potted_meat_can", "mustard_bottle"])
def test_ycb_root_gives_the_relocate_objects_their_meshes(tmp_path, name):
    from manyhands.sim.objects import OBJECTS

    env = gym.make(RELOCATE, object=name, ycb_root=_fake_ycb(tmp_path / "ycb"))
    m = env.unwrapped.model
    geoms = np.flatnonzero(m.geom_bodyid == m.body("object").id)
    assert [mujoco.mjtGeom(int(m.geom_type[g])) for g in geoms] == [mujoco.mjtGeom.mjGEOM_MESH]
    assert m.body_mass[m.body("object").id] == pytest.approx(OBJECTS[name].mass)
    env.reset(seed=0)
    assert env.unwrapped.object_pose()[0][2] == pytest.approx(0.5 * OBJECTS[name].size[2], abs=3e-3)


def test_ycb_root_refusals(tmp_path):
    with pytest.raises(UserError, match="not a folder"):
        gym.make(RELOCATE, object="potted_meat_can", ycb_root=tmp_path / "nowhere")
    with pytest.raises(UserError, match="no YCB mesh for '010_potted_meat_can'"):
        gym.make(RELOCATE, object="potted_meat_can", ycb_root=tmp_path)
    with pytest.raises(UserError, match="YCB meshes are in metres"):
        gym.make(RELOCATE, object="potted_meat_can", ycb_root=_fake_ycb(tmp_path / "mm", scale=1000.0))
    with pytest.raises(UserError, match="no YCB mesh for '025_mug'"):  # the flip checks its folder up front too
        gym.make("manyhands/FlipMug-v0", ycb_root=tmp_path)


@needs_gl
def test_ycb_root_flag_and_variable_in_envs_render(tmp_path, capsys, monkeypatch):
    ycb = _fake_ycb(tmp_path / "ycb")
    out = tmp_path / "scene.png"
    render = ["envs", "render", "Relocate-v0", "--object", "mustard_bottle", "--out", str(out),
              "--width", "64", "--height", "48"]
    assert main([*render, "--ycb-root", str(ycb)]) == 0
    # The variable is used where no flag is given: pointing at an empty folder, the mesh is missing.
    monkeypatch.setenv("MANYHANDS_YCB_ROOT", str(tmp_path))
    assert main(render) == 2
    assert "no YCB mesh for '006_mustard_bottle'" in capsys.readouterr().err
    monkeypatch.setenv("MANYHANDS_YCB_ROOT", str(ycb))
    assert main(render) == 0
    # ... and left out where there is no YCB mesh to use (the door, a novel object).
    assert main(["envs", "render", "OpenDoor-v0", "--out", str(out), "--width", "64", "--height", "48"]) == 0
    assert main([*render[:3], "--object", "novel_box", *render[5:]]) == 0
    assert main([*render[:3], "--object", "novel_box", *render[5:], "--ycb-root", str(ycb)]) == 2
    assert "not a YCB object" in capsys.readouterr().err


# ----------------------------------------------------------------- the scripted operator and translation
@pytest.mark.slow
def test_operator_and_translation_on_added_objects(tmp_path, capsys, library):
    """A box of potted-meat size and a cylinder of soup-can size, made from meshes: demos, then Allegro demos."""
    cylinder = tmp_path / "can.obj"
    trimesh.creation.cylinder(0.033, 0.101, sections=48).export(cylinder)
    assert main(["objects", "add", "meat_box", "--mesh", str(_box_file(tmp_path)), "--mass", "0.37"]) == 0
    assert main(["objects", "add", "soup_cyl", "--mesh", str(cylinder), "--mass", "0.349"]) == 0
    for name in ("meat_box", "soup_cyl"):
        demos = tmp_path / f"demos_{name}"
        assert main(["operator", "--task", "relocate", "--object", name, "--successes", "2",
                     "--out", str(demos), "--json"]) == 0
        capsys.readouterr()
        assert main(["translate", str(demos), "--hands", "allegro", "--out", str(tmp_path / f"tr_{name}"),
                     "--workers", "1", "--json"]) == 0
        report = json.loads(capsys.readouterr().out)
        assert report["hands"]["allegro"]["demos"] >= 1


def test_decomposition_does_not_break_a_later_open3d_import(tmp_path):
    pytest.importorskip("open3d", reason="the import-order hazard needs Open3D: pip install 'manyhands[real]'")
    code = ("import trimesh; from manyhands.sim.mesh_objects import decompose; "
            "decompose(trimesh.creation.box((0.05, 0.05, 0.05))); import open3d; "
            "print(open3d.geometry.PointCloud().is_empty())")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=False)
    assert done.returncode == 0 and done.stdout.strip() == "True", done.stderr[-500:]

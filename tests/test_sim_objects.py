"""Task objects: real YCB sizes and masses, the mug, the latched door, real meshes from the YCB layout."""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest

from manyhands.sim.objects import DOOR, OBJECTS, add_door, add_free_object
from manyhands.sim.ycb import find_ycb_mesh, mesh_bounds, read_obj_vertices


def _compile_object(name: str) -> tuple[mujoco.MjModel, mujoco.MjData]:
    spec = mujoco.MjSpec()
    spec.compiler.degree = False
    add_free_object(spec, name, pos=(0.0, 0.0, 0.0))
    model = spec.compile()
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    return model, data


def _bounding_box(model: mujoco.MjModel, data: mujoco.MjData, body: int) -> tuple[np.ndarray, np.ndarray]:
    """World AABB of a body's colliding geoms from their oriented boxes."""
    lo, hi = np.full(3, np.inf), np.full(3, -np.inf)
    for g in np.flatnonzero(model.geom_bodyid == body):
        centre = data.geom_xpos[g] + data.geom_xmat[g].reshape(3, 3) @ model.geom_aabb[g, :3]
        half = np.abs(data.geom_xmat[g].reshape(3, 3)) @ model.geom_aabb[g, 3:]
        lo, hi = np.minimum(lo, centre - half), np.maximum(hi, centre + half)
    return lo, hi


@pytest.mark.parametrize("name", sorted(OBJECTS))
def test_objects_have_real_ycb_mass_and_size(name):
    model, data = _compile_object(name)
    body = model.body("object").id
    info = OBJECTS[name]
    assert model.body_mass[body] == pytest.approx(info.mass, rel=1e-6)
    lo, hi = _bounding_box(model, data, body)
    # Frame at the bounding-box centre, sizes within 2 mm of the YCB figures.
    np.testing.assert_allclose(hi - lo, info.size, atol=0.002)
    centre = 0.5 * (lo + hi)
    if name == "mug":  # frame on the cup's axis, the handle along +x
        centre[0] -= 0.5 * (info.size[0] - info.size[1])
    np.testing.assert_allclose(centre, 0.0, atol=0.003)
    assert np.all(model.body_inertia[body] > 0)


def test_mug_is_hollow_and_has_a_handle():
    model, data = _compile_object("mug")
    # A ray straight down the mug's axis enters the cavity and stops at the bottom, not the rim.
    geomid = np.zeros(1, dtype=np.int32)
    dist = mujoco.mj_ray(model, data, np.array([0.0, 0.0, 0.2]), np.array([0.0, 0.0, -1.0]), None, 1, -1, geomid)
    bottom_top = -0.5 * OBJECTS["mug"].size[2] + 0.004
    assert dist == pytest.approx(0.2 - bottom_top, abs=1e-4)
    # The handle sticks out along +x: the bounding box is off-centre along x only.
    lo, hi = _bounding_box(model, data, model.body("object").id)
    assert hi[0] > 0.07 and lo[0] == pytest.approx(-0.040, abs=1e-3)


def _door_model() -> tuple[mujoco.MjModel, mujoco.MjData]:
    spec = mujoco.MjSpec()
    spec.worldbody.add_geom(type=mujoco.mjtGeom.mjGEOM_PLANE, size=[1, 1, 0.1])
    add_door(spec)  # degrees on by default here: the ranges must follow the spec's unit
    model = spec.compile()
    return model, mujoco.MjData(model)


def test_door_ranges_and_unlock_angle():
    model, _ = _door_model()
    np.testing.assert_allclose(model.jnt_range[model.joint("door_hinge").id], [0.0, math.pi / 2])
    np.testing.assert_allclose(model.jnt_range[model.joint("door_handle_hinge").id], [0.0, DOOR.handle_range])
    assert 0.2 < DOOR.unlock_angle < DOOR.handle_range


def _pull_door(handle_torque: float, pull: float = 5.0, steps: int = 500) -> tuple[float, float]:
    """Pull the handle towards the opening side while torquing the handle; final hinge and handle angles."""
    model, data = _door_model()
    handle = model.body("door_handle").id
    grip = model.site("door_handle_grip").id
    dof = model.jnt_dofadr[model.joint("door_handle_hinge").id]
    for _ in range(steps):
        data.qfrc_applied[:] = 0.0
        data.qfrc_applied[dof] = handle_torque
        mujoco.mj_applyFT(model, data, np.array([pull, 0, 0]), np.zeros(3), data.site_xpos[grip], handle, data.qfrc_applied)
        mujoco.mj_step(model, data)
    hinge = data.qpos[model.jnt_qposadr[model.joint("door_hinge").id]]
    handle_angle = data.qpos[model.jnt_qposadr[model.joint("door_handle_hinge").id]]
    return float(hinge), float(handle_angle)


def test_latch_holds_the_door_until_the_handle_turns():
    hinge, handle = _pull_door(0.0, pull=50.0)
    assert handle < 0.05 and hinge < 0.01  # locked: a strong pull does not open it
    hinge, handle = _pull_door(0.3)
    assert handle > DOOR.unlock_angle and hinge > 0.3  # unlocked: the same kind of pull opens it


def _write_cylinder_obj(path, radius=0.033, height=0.1, n=12, z0=0.0):
    path.parent.mkdir(parents=True, exist_ok=True)
    lines = []
    for z in (z0, z0 + height):
        for k in range(n):
            a = 2 * math.pi * k / n
            lines.append(f"v {radius * math.cos(a):.6f} {radius * math.sin(a) + 0.01:.6f} {z:.6f}")
    for k in range(n):
        k1 = (k + 1) % n
        lines.append(f"f {k + 1} {k1 + 1} {n + k1 + 1} {n + k + 1}")
    lines.append("f " + " ".join(str(k + 1) for k in reversed(range(n))))
    lines.append("f " + " ".join(str(n + k + 1) for k in range(n)))
    path.write_text("\n".join(lines) + "\n")


def test_find_ycb_mesh_prefers_google_16k_then_tsdf(tmp_path):
    with pytest.raises(FileNotFoundError):
        find_ycb_mesh(tmp_path, "005_tomato_soup_can")
    _write_cylinder_obj(tmp_path / "005_tomato_soup_can" / "tsdf" / "textured.obj")
    assert find_ycb_mesh(tmp_path, "005_tomato_soup_can").parent.name == "tsdf"
    _write_cylinder_obj(tmp_path / "005_tomato_soup_can" / "google_16k" / "textured.obj")
    assert find_ycb_mesh(tmp_path, "005_tomato_soup_can").parent.name == "google_16k"
    lo, hi = mesh_bounds(find_ycb_mesh(tmp_path, "005_tomato_soup_can"))
    np.testing.assert_allclose(hi - lo, [0.066, 0.066 * math.sin(math.radians(60)) * 2 / math.sqrt(3), 0.1], atol=2e-3)
    assert read_obj_vertices(find_ycb_mesh(tmp_path, "005_tomato_soup_can")).shape == (24, 3)


def test_relocate_with_a_real_ycb_mesh(tmp_path):
    from manyhands.sim.tasks import RelocateEnv

    # An off-centre mesh standing on z = 0.02: the body frame still ends up at its box centre.
    _write_cylinder_obj(tmp_path / "005_tomato_soup_can" / "google_16k" / "textured.obj", z0=0.02)
    env = RelocateEnv("customized", object="tomato_soup_can", ycb_root=tmp_path)
    m = env.model
    geoms = np.flatnonzero(m.geom_bodyid == m.body("object").id)
    assert [mujoco.mjtGeom(int(m.geom_type[g])) for g in geoms] == [mujoco.mjtGeom.mjGEOM_MESH]
    assert m.body_mass[m.body("object").id] == pytest.approx(OBJECTS["tomato_soup_can"].mass)
    env.reset(seed=0)
    pos, _ = env.object_pose()
    assert pos[2] == pytest.approx(0.05, abs=0.003)  # rests on the table at half its height
    for _ in range(20):
        env.step(np.zeros(env.action_space.shape, dtype=np.float32))
    assert env.object_pose()[0][2] == pytest.approx(0.05, abs=0.003)


def test_flip_mug_with_a_real_ycb_mesh(tmp_path):
    from manyhands.sim.tasks import FlipMugEnv

    _write_cylinder_obj(tmp_path / "025_mug" / "google_16k" / "textured.obj", radius=0.04, height=0.081)
    env = FlipMugEnv("customized", ycb_root=tmp_path)
    assert env.model.body_mass[env.object_body_id] == pytest.approx(OBJECTS["mug"].mass)
    env.reset(seed=0)
    assert abs(env.mug_axis_cos()) < 0.2  # lying on its side

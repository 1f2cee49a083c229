"""Domain randomization for transfer: the config, its YAML, the wrapper, novel objects, the real-robot observation."""

from __future__ import annotations

from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

import manyhands  # noqa: F401  (registers the envs)
from manyhands.errors import UserError
from manyhands.sim.objects import NOVEL_OBJECTS, OBJECTS, RELOCATE_OBJECTS
from manyhands.sim.randomization import DomainRandomization, apply, load_dr, make, save_dr
from manyhands.sim.registration import NOVEL_OBJECT_CHOICES

REPO = Path(__file__).resolve().parents[1]
RELOCATE = "manyhands/Relocate-v0"


def _hold(env) -> np.ndarray:
    """The action that keeps every target where it is (zero twist, fingers at their targets)."""
    u = env.unwrapped
    return np.r_[np.zeros(6), np.clip(u.action_codec.encode_fingers(u.data.ctrl[u.finger_actuator_ids]), -1, 1)]


@pytest.fixture(scope="module")
def real_env():
    env = make(RELOCATE, load_dr("real"), seed=0, hand="xarm6_allegro")
    yield env
    env.close()


def test_real_config_draws_stay_in_their_ranges_and_vary(real_env):
    dr, u = load_dr("real"), real_env.unwrapped
    draws = []
    for seed in range(40):
        real_env.reset(seed=seed)
        s, dyn = real_env.sampled, u.dynamics
        draws.append([s["object_size"], s["joint_damping"], s["joint_armature"], s["action_latency"],
                      dyn["object_friction"], dyn["object_density"], dyn["finger_kp"], dyn["finger_kd"]])
    draws = np.array(draws)
    ranges = [dr.object_size_scale, dr.joint_damping_scale, dr.joint_armature_scale, dr.action_latency_steps,
              dr.object_friction_scale, dr.object_density_scale, dr.finger_kp_scale, dr.finger_kd_scale]
    for column, (lo, hi) in zip(draws.T, ranges):
        assert lo <= column.min() and column.max() <= hi
        assert column.std() > 0.1 * (hi - lo)  # drawn afresh, spread over the range
    assert set(draws[:, 3]) == {0, 1, 2}
    assert u.fixed_object_pose and u.object_pos_noise == dr.object_pos_noise


def test_a_seeded_reset_repeats_the_draws(real_env):
    real_env.reset(seed=7)
    first = dict(real_env.sampled), dict(real_env.unwrapped.dynamics)
    real_env.reset(seed=8)
    real_env.reset(seed=7)
    assert (dict(real_env.sampled), dict(real_env.unwrapped.dynamics)) == first


def test_scales_do_not_compound_and_restore_exactly():
    dr = DomainRandomization(object_size_scale=1.2, joint_damping_scale=2.0, joint_armature_scale=0.5)
    env = make(RELOCATE, dr, seed=0, object="mustard_bottle")
    m, u = env.unwrapped.model, env.unwrapped
    before = {k: getattr(m, k).copy() for k in ("geom_size", "geom_pos", "mesh_vert", "dof_damping", "dof_armature",
                                                  "body_mass", "bvh_aabb")}
    obj = u.object_body_id
    geoms = m.geom_bodyid == obj
    dofs = [m.jnt_dofadr[m.joint(n).id] for n in u.hand.root_joints + u.hand.all_finger_joints]
    for seed in range(4):
        env.reset(seed=seed)
        np.testing.assert_allclose(m.geom_size[geoms], 1.2 * before["geom_size"][geoms])
        np.testing.assert_allclose(m.mesh_vert, 1.2 * before["mesh_vert"])
        np.testing.assert_allclose(m.dof_damping[dofs], 2.0 * before["dof_damping"][dofs])
        np.testing.assert_allclose(m.dof_armature[dofs], 0.5 * before["dof_armature"][dofs])
        assert m.body_mass[obj] == pytest.approx(1.2**3 * OBJECTS["mustard_bottle"].mass)
    env.restore_nominal()
    for key in ("geom_size", "geom_pos", "mesh_vert", "dof_damping", "dof_armature", "bvh_aabb"):
        np.testing.assert_array_equal(getattr(m, key), before[key], err_msg=key)
    env.close()


def test_size_scale_resizes_the_collision_mesh():
    # The potted meat can is one convex-hull mesh: resting 30 % higher shows the hull itself grew.
    nominal = gym.make(RELOCATE, object="potted_meat_can").unwrapped
    nominal.reset(seed=0)
    z_nominal = nominal.object_pose()[0][2]
    env = make(RELOCATE, DomainRandomization(object_size_scale=1.3), seed=0, object="potted_meat_can")
    env.reset(seed=0)
    start = env.unwrapped.object_pose()[0]
    for _ in range(60):
        *_, info = env.step(_hold(env))
    end = env.unwrapped.object_pose()[0]
    assert not info["unstable"]
    assert start[2] == pytest.approx(1.3 * z_nominal, abs=1e-3)
    np.testing.assert_allclose(end, start, atol=2e-3)  # started at rest on the table: no jump, no sinking
    env.close()


@pytest.mark.parametrize("k", [0, 1, 2])
def test_latency_delays_an_action_by_exactly_k_steps(k):
    env = make(RELOCATE, DomainRandomization(action_latency_steps=k), seed=0)
    u = env.unwrapped
    env.reset(seed=0)
    start = u.data.ctrl[u.finger_actuator_ids].copy()
    rng = np.random.default_rng(1)
    actions = rng.uniform(-1, 1, (6, env.action_space.shape[0])).astype(np.float32)
    for t, action in enumerate(actions):
        env.step(action)
        applied = u.data.ctrl[u.finger_actuator_ids]
        expected = start if t < k else u.action_codec.decode_fingers(actions[t - k].astype(float))
        np.testing.assert_allclose(applied, expected, atol=1e-6, err_msg=f"step {t}")
    env.close()


def test_jitter_keeps_the_physics_time_of_a_step_in_bounds():
    env = make(RELOCATE, DomainRandomization(control_jitter=0.2), seed=0)
    u = env.unwrapped
    nominal = u.model.opt.timestep
    env.reset(seed=0)
    dts = []
    for _ in range(40):
        t0 = u.data.time
        env.step(_hold(env))
        dts.append((u.data.time - t0) / u.control_dt)
    dts = np.array(dts)
    assert 0.8 - 1e-9 <= dts.min() and dts.max() <= 1.2 + 1e-9
    assert dts.std() > 0.05
    env.reset(seed=1)
    assert u.model.opt.timestep == nominal
    env.close()


def test_yaml_round_trip(tmp_path):
    real = load_dr("real")
    save_dr(real, tmp_path / "copy.yaml")
    assert load_dr(tmp_path / "copy.yaml") == real
    # The repository-root path the issue names is the shipped file.
    assert (REPO / "configs/dr/real.yaml").read_text() == (REPO / "manyhands/sim/dr/real.yaml").read_text()
    assert load_dr(str(REPO / "configs/dr/real.yaml")) == real
    assert real.needs_wrapper and not DomainRandomization().needs_wrapper


@pytest.mark.parametrize(("text", "words"), [
    ("object_fricton_scale: [0.5, 1.5]\n", "unknown key(s) object_fricton_scale"),
    ("object_density_scale: [-1.0, 1.5]\n", "object_density_scale"),
    ("finger_kp_scale: -2\n", "finger_kp_scale"),
    ("action_latency_steps: 5\n", "action_latency_steps: 5 is outside [0, 2]"),
    ("action_latency_steps: [0, 1.5]\n", "expected an integer"),
    ("object_size_scale: [1.2, 0.9]\n", "low 1.2 is above high 0.9"),
    ("control_jitter: 0.9\n", "control_jitter"),
    ("fixed_object_pose: 1\n", "true or false"),
    ("- a list\n", "expected a mapping"),
    ("object_pos_noise: [0.01\n", "not valid YAML"),
])
def test_bad_dr_files_are_one_line_errors(tmp_path, text, words):
    path = tmp_path / "bad.yaml"
    path.write_text(text)
    with pytest.raises(UserError) as err:
        load_dr(path)
    assert words in str(err.value) and "\n" not in str(err.value)


def test_unknown_dr_name_and_env_not_built_with_the_kwargs():
    with pytest.raises(UserError, match="not a shipped config"):
        load_dr("reel")
    env = gym.make(RELOCATE)
    with pytest.raises(UserError, match="object_friction_scale"):
        apply(env, load_dr("real"))
    with pytest.raises(UserError, match="contradict"):
        make(RELOCATE, load_dr("real"), object_pos_noise=0.0)
    env.close()


def test_real_observation_holds_the_noisy_start_pose_and_has_the_target(real_env):
    u = real_env.unwrapped
    obs0, _ = real_env.reset(seed=3)
    lay = u.observation_layout
    true0 = u.object_pose()[0]
    assert 0 < np.linalg.norm(obs0[lay["object_pos"]] - true0) < 0.1  # the estimate has its error ...
    adr = u.model.jnt_qposadr[u.model.body_jntadr[u.object_body_id]]
    u.data.qpos[adr : adr + 3] += [0.05, 0.0, 0.05]  # the object moves; its observed pose must not
    for _ in range(5):
        obs = real_env.step(_hold(real_env))[0]
    np.testing.assert_array_equal(obs[lay["object_pos"]], obs0[lay["object_pos"]])  # ... and is held
    np.testing.assert_array_equal(obs[lay["object_quat"]], obs0[lay["object_quat"]])
    np.testing.assert_allclose(obs[lay["target_pos"]], u.target_pos, atol=1e-6)


@pytest.mark.parametrize("name", NOVEL_OBJECTS)
def test_novel_objects_build_and_rest_on_the_table(name):
    assert name not in RELOCATE_OBJECTS
    env = gym.make(RELOCATE, object=name)
    env.reset(seed=0)
    u = env.unwrapped
    start = u.object_pose()[0]
    assert start[2] == pytest.approx(0.5 * OBJECTS[name].size[2], abs=2e-3)  # upright on the table top
    for _ in range(300):
        _, _, _, _, info = env.step(_hold(env))
    assert not info["unstable"]
    np.testing.assert_allclose(u.object_pose()[0], start, atol=3e-3)
    env.close()


def test_novel_object_group():
    assert len(NOVEL_OBJECTS) >= 5 and not set(NOVEL_OBJECTS) & set(RELOCATE_OBJECTS)
    assert NOVEL_OBJECT_CHOICES == NOVEL_OBJECTS  # registration's copy (it imports no MuJoCo)
    with pytest.raises(UserError, match="not a YCB object"):
        gym.make(RELOCATE, object="novel_sphere", ycb_root="/nonexistent")
    with pytest.raises(UserError, match="novel_box"):
        gym.make(RELOCATE, object="teapot")

"""ManyHandsEnv machinery: seeding, randomization, state, dynamics options, noise, instability, render.

Teleoperation: test_sim_teleop_driver.py; the action mapping: test_action_codec.py.
"""

from __future__ import annotations

import math
import os
import subprocess
import sys

import gymnasium as gym
import mujoco
import numpy as np
import pytest

import manyhands  # noqa: F401
from manyhands.sim.tasks import FlipMugEnv, OpenDoorEnv, RelocateEnv


@pytest.fixture(scope="module")
def relocate():
    return RelocateEnv("customized")


def _zeros(env):
    return np.zeros(env.action_space.shape, dtype=np.float32)


def test_registered_ids_and_cheap_import():
    for env_id, steps in (("manyhands/Relocate-v0", 250), ("manyhands/FlipMug-v0", 200), ("manyhands/OpenDoor-v0", 250)):
        assert gym.spec(env_id).max_episode_steps == steps
    code = "import sys, manyhands; print('mujoco' in sys.modules, 'manyhands.sim.env' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()
    assert out == ["False", "False"]  # registration by entry-point strings only


def test_make_passes_kwargs_and_time_limit_truncates():
    env = gym.make("manyhands/Relocate-v0", hand="customized", object="mustard_bottle", max_episode_steps=3)
    assert env.unwrapped.object_name == "mustard_bottle"
    env.reset(seed=0)
    truncated = [env.step(env.action_space.sample())[3] for _ in range(3)]
    assert truncated == [False, False, True]
    with pytest.raises(ValueError):
        gym.make("manyhands/Relocate-v0", object="banana")


@pytest.mark.parametrize("cls", [RelocateEnv, FlipMugEnv, OpenDoorEnv])
def test_same_seed_same_initial_state(cls):
    a, b = cls("customized"), cls("customized")
    obs_a, _ = a.reset(seed=123)
    a.reset(seed=5)
    obs_b, _ = b.reset(seed=123)
    np.testing.assert_array_equal(a.reset(seed=123)[0], obs_b)
    np.testing.assert_array_equal(obs_a, obs_b)
    np.testing.assert_array_equal(a.get_state(), b.get_state())
    assert not np.array_equal(a.reset(seed=124)[0], obs_b)


def test_relocate_randomization_ranges(relocate):
    objs, targets = [], []
    for seed in range(40):
        relocate.reset(seed=seed)
        objs.append(relocate.object_pose()[0])
        targets.append(relocate.target_pos)
    objs, targets = np.array(objs), np.array(targets)
    assert np.all(np.abs(objs[:, :2]) <= 0.1) and np.ptp(objs[:, 0]) > 0.1
    assert np.all(np.abs(targets[:, :2]) <= 0.2) and np.ptp(targets[:, 1]) > 0.2
    np.testing.assert_allclose(targets[:, 2], 0.25)
    np.testing.assert_allclose(objs[:, 2], objs[0, 2])  # at rest on the table


def test_mug_starts_lying_with_random_yaw():
    env = FlipMugEnv("customized")
    yaws = []
    for seed in range(30):
        env.reset(seed=seed)
        pos, _ = env.object_pose()
        assert np.all(np.abs(pos[:2]) <= 0.1)
        assert abs(env.mug_axis_cos()) < 0.35  # lying on its side (it leans on its handle)
        axis = env.data.xmat[env.object_body_id].reshape(3, 3)[:, 2]
        yaws.append(math.atan2(axis[1], axis[0]))
    assert np.ptp(np.unwrap(yaws)) > 2.0  # spread over U(0, pi)
    # At rest: a few zero-action steps leave it where it is.
    env.reset(seed=0)
    start = env.object_pose()[0]
    for _ in range(25):
        env.step(_zeros(env))
    assert np.linalg.norm(env.object_pose()[0] - start) < 0.003


def test_door_position_randomization():
    env = OpenDoorEnv("customized")
    shifts = []
    for seed in range(30):
        env.reset(seed=seed)
        shifts.append(env.data.mocap_pos[env._door_mocap, :2] - [0.22, 0.0])
    shifts = np.array(shifts)
    assert np.all(np.abs(shifts) <= 0.05) and np.ptp(shifts[:, 0]) > 0.05
    assert env.door_angles() == (0.0, 0.0)


def test_get_set_state_replays_exactly(relocate):
    env = relocate
    env.reset(seed=3)
    rng = np.random.default_rng(0)
    actions = rng.uniform(-1, 1, (30,) + env.action_space.shape).astype(np.float32)
    for a in actions[:10]:
        env.step(a)
    state = env.get_state()
    first = [env.step(a)[0] for a in actions[10:]]
    env.set_state(state)
    second = [env.step(a)[0] for a in actions[10:]]
    np.testing.assert_array_equal(np.array(first), np.array(second))
    # reset(options={"state": ...}) starts from a saved state, too.
    env.reset(options={"state": state})
    np.testing.assert_array_equal(env.get_state(), state)
    with pytest.raises(ValueError):
        env.set_state(state[:-1])


def test_reward_is_the_sum_of_its_terms_and_sparse_option():
    env = RelocateEnv("customized")
    env.reset(seed=0)
    env.action_space.seed(0)
    for _ in range(20):
        _, reward, _, _, info = env.step(env.action_space.sample())
        terms = [v for k, v in info.items() if k.startswith("reward_")]
        assert {k for k in info if k.startswith("reward_")} == {
            "reward_reach", "reward_contact", "reward_lift", "reward_carry", "reward_near_target"}
        assert reward == pytest.approx(sum(terms))
    sparse = RelocateEnv("customized", reward_type="sparse")
    sparse.reset(seed=0)
    _, reward, _, _, info = sparse.step(_zeros(sparse))
    assert reward == 0.0 and info["reward_success"] == 0.0
    # Put the object on the target: the sparse reward becomes 1.
    a = sparse._obj_qpos
    sparse.data.qpos[a : a + 3] = sparse.target_pos
    mujoco.mj_forward(sparse.model, sparse.data)
    assert sparse.step(_zeros(sparse))[1] == 1.0
    with pytest.raises(ValueError):
        RelocateEnv("customized", reward_type="shaped")


def test_dynamics_scales_and_ranges():
    base = RelocateEnv("customized")
    env = RelocateEnv(
        "customized", object_friction_scale=0.5, object_density_scale=2.0, finger_kp_scale=3.0, finger_kd_scale=0.25
    )
    for e in (base, env):
        e.reset(seed=0)
    body = env.object_body_id
    assert env.model.body_mass[body] == pytest.approx(2.0 * base.model.body_mass[body])
    np.testing.assert_allclose(env.model.body_inertia[body], 2.0 * base.model.body_inertia[body])
    g = env._obj_geoms
    np.testing.assert_allclose(env.model.geom_friction[g], 0.5 * base.model.geom_friction[g])
    f = env._finger_act_ids
    np.testing.assert_allclose(env.model.actuator_gainprm[f, 0], 3.0 * base.model.actuator_gainprm[f, 0])
    np.testing.assert_allclose(env.model.actuator_biasprm[f, 1], 3.0 * base.model.actuator_biasprm[f, 1])
    np.testing.assert_allclose(env.model.actuator_biasprm[f, 2], 0.25 * base.model.actuator_biasprm[f, 2])
    # A range draws a fresh value at every reset, from the reset seed.
    rnd = RelocateEnv("customized", object_density_scale=(0.5, 1.5), object_friction_scale=(0.2, 1.0))
    drawn = []
    for seed in range(8):
        rnd.reset(seed=seed)
        drawn.append(rnd.dynamics["object_density"])
        assert rnd.model.body_mass[body] == pytest.approx(drawn[-1] * base.model.body_mass[body])
    assert all(0.5 <= d <= 1.5 for d in drawn) and np.ptp(drawn) > 0.3
    rnd.reset(seed=3)
    assert rnd.dynamics["object_density"] == drawn[3]
    # ...from a stream of their own: the seed's scene is the one the nominal env draws.
    base.reset(seed=3)
    np.testing.assert_array_equal(rnd.object_pose()[0], base.object_pose()[0])
    np.testing.assert_array_equal(rnd.data.mocap_pos, base.data.mocap_pos)
    unseeded = [rnd.reset()[1] and rnd.dynamics["object_density"] for _ in range(3)]
    assert len(set(unseeded)) == 3  # unseeded resets go on drawing
    with pytest.raises(ValueError):
        RelocateEnv("customized", finger_kp_scale=0.0)
    with pytest.raises(ValueError):
        RelocateEnv("customized", object_friction_scale=(1.0, 0.5))


def test_observation_noise_and_fixed_object_pose():
    noisy = RelocateEnv("customized", object_pos_noise=0.01, object_rot_noise=0.05)
    obs, _ = noisy.reset(seed=0)
    lay = noisy.observation_layout
    errors = []
    for _ in range(50):
        obs = noisy.step(_zeros(noisy))[0]
        errors.append(obs[lay["object_pos"]] - noisy.object_pose()[0])
        assert np.linalg.norm(obs[lay["object_quat"]]) == pytest.approx(1.0, abs=1e-5)
    assert 0.005 < np.std(errors) < 0.02

    fixed = RelocateEnv("customized", fixed_object_pose=True, object_pos_noise=0.01)
    obs0, _ = fixed.reset(seed=1)
    a = fixed._obj_qpos
    fixed.data.qpos[a : a + 3] += [0.05, 0.0, 0.1]  # the object moves; the observation must not
    for _ in range(5):
        obs = fixed.step(_zeros(fixed))[0]
    np.testing.assert_array_equal(obs[lay["object_pos"]], obs0[lay["object_pos"]])
    np.testing.assert_array_equal(obs[lay["object_quat"]], obs0[lay["object_quat"]])
    assert np.linalg.norm(obs0[lay["object_pos"]] - fixed._start_state[1 + fixed._obj_qpos : 4 + fixed._obj_qpos]) > 0


def test_unstable_simulation_truncates_without_crashing(capfd, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # MuJoCo logs its warning to ./MUJOCO_LOG.TXT
    env = OpenDoorEnv("customized")
    obs0, _ = env.reset(seed=0)
    env.data.qvel[:] = 1e12  # blows up in the next substep
    obs, reward, terminated, truncated, info = env.step(_zeros(env))
    assert truncated and not terminated and info["unstable"]
    assert np.all(np.isfinite(obs)) and np.isfinite(reward)
    np.testing.assert_array_equal(obs, obs0)  # put back to the episode's start
    _, _, _, truncated, info = env.step(_zeros(env))
    assert not truncated and not info["unstable"]  # the counters moved on with it
    for _ in range(2):  # MuJoCo's reset clears its counters: a second and third instability are seen too
        env.data.qvel[:] = 1e12
        _, _, _, truncated, info = env.step(_zeros(env))
        assert truncated and info["unstable"]
    capfd.readouterr()  # MuJoCo printed its warning


needs_gl = pytest.mark.skipif(
    os.environ.get("MUJOCO_GL") not in ("egl", "osmesa"), reason="needs MUJOCO_GL=egl for offscreen rendering"
)


@needs_gl
def test_render_rgb_array():
    env = gym.make("manyhands/OpenDoor-v0", hand="customized", render_mode="rgb_array", render_width=64, render_height=48)
    env.reset(seed=0)
    frame = env.render()
    assert frame.shape == (48, 64, 3) and frame.dtype == np.uint8 and frame.std() > 5
    env.close()


@needs_gl
def test_check_env_with_rendering():
    import warnings

    from gymnasium.utils.env_checker import check_env

    env = gym.make("manyhands/FlipMug-v0", hand="customized", render_mode="rgb_array", render_width=32,
                   render_height=24).unwrapped
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(env)


@pytest.mark.parametrize("yaw", [0.0, 0.7])
def test_wrist_targets_stay_in_the_workspace(yaw):
    from manyhands.geometry import axis_angle_quat

    class TurnedRelocate(RelocateEnv):
        wrist_quat = tuple(axis_angle_quat([0.0, 0.0, 1.0], yaw))

    env = TurnedRelocate("customized")
    env.reset(seed=0)
    action = _zeros(env)
    action[0], action[2] = 1.0, -1.0  # forward and down, for long enough to leave the box
    for _ in range(40):
        env.step(action)
    m = env.model
    root = m.body(env.hand.root_body).id
    wrist_target = m.body_pos[root] + env._root_rot @ env.data.ctrl[env._root_act_ids[:3]]
    assert wrist_target[0] == pytest.approx(env.workspace_high[0])
    assert wrist_target[2] == pytest.approx(env.workspace_low[2])
    assert abs(wrist_target[1]) < 0.05

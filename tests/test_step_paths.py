"""The per-step fast paths give the numbers of the plain formulas they replace (bit for bit).

``env.step`` decodes a flying hand's twist on plain floats (``ActionCodec.flying_targets``,
``FlyingRoot.step_values``), builds the observation as one concatenation of views of
``data``, and the sampler steps its envs with one array operation per step for all of
them; each is checked here against the straightforward formula, written out from public
names (docs/learning/README.md, "Speed: one DAPG iteration against its physics").
"""

from __future__ import annotations

import math

import gymnasium as gym
import mujoco
import numpy as np
import pytest

import manyhands  # noqa: F401  (registers the ids)
from manyhands.geometry import axis_angle_quat, quat_to_mat
from manyhands.sim.controllers import PalmVelocityController
from manyhands.sim.flying_root import FlyingRoot, nearest_euler_xyz, rotvec_matrix
from manyhands.sim.tasks import FlipMugEnv, OpenDoorEnv, RelocateEnv


def _matmul(m, n) -> tuple[float, ...]:
    return tuple(sum((m[3 * r + k] * n[3 * k + c] for k in range(1, 3)), m[3 * r] * n[c]) for r in range(3)
                 for c in range(3))


def _matvec(m, v) -> tuple[float, ...]:
    return tuple(m[3 * r] * v[0] + m[3 * r + 1] * v[1] + m[3 * r + 2] * v[2] for r in range(3))


def _reference_step(fly: FlyingRoot, root: np.ndarray, step: np.ndarray) -> np.ndarray:
    """FlyingRoot.step from its documented pieces: palm_pose, rotvec_matrix, nearest_euler_xyz."""
    pos, rot = fly.palm_pose(root)
    new_rot = _matmul(rotvec_matrix(*step[3:].tolist()), rot)
    arm = _matvec(new_rot, fly.palm.tolist())
    o = fly.origin.tolist()
    slide = tuple(pos[i] + float(step[i]) - arm[i] - o[i] for i in range(3))
    if not np.array_equal(fly.rot, np.eye(3)):
        r0t = tuple(fly.rot.T.ravel().tolist())
        slide, new_rot = _matvec(r0t, slide), _matmul(r0t, new_rot)
    return np.array([*slide, *nearest_euler_xyz(new_rot, root[3:6])])


@pytest.mark.parametrize("turned", [False, True])
def test_flying_step_values_are_the_composed_formula(turned: bool) -> None:
    rng = np.random.default_rng(1)
    axis = rng.normal(size=3)
    rot = quat_to_mat(axis_angle_quat(axis / np.linalg.norm(axis), 0.7)) if turned else np.eye(3)
    fly = FlyingRoot(rng.normal(size=3), rot, rng.normal(0.0, 0.1, 3))
    for k in range(400):
        root = np.r_[rng.normal(0.0, 0.3, 3), rng.uniform(-8.0, 8.0, 3)]
        if k % 10 == 0:
            root[4] = math.pi / 2  # gimbal lock of the current targets
        step = rng.normal(0.0, 0.05, 6)
        if k % 7 == 0:
            step[3:] = 0.0  # no rotation: the identity branch of rotvec_matrix
        if k % 11 == 0:
            step[3:] = rng.normal(0.0, 2.0, 3)  # a large turn: the other Euler branch
        expected = _reference_step(fly, root, step)
        np.testing.assert_array_equal(np.array(fly.step_values(root.tolist(), step.tolist())), expected)
        np.testing.assert_array_equal(fly.step(root, step, np.empty(6)), expected)


def test_flying_targets_are_decode_root_of_the_numpy_formula() -> None:
    env = RelocateEnv("allegro")
    codec = env.action_codec
    rng = np.random.default_rng(2)
    for _ in range(200):
        action = np.clip(rng.normal(0.0, 0.7, codec.n_actions), -1.0, 1.0)
        root = np.r_[rng.uniform(-0.6, 0.7, 3), rng.uniform(-4.0, 4.0, 3)]
        # The formula before the float path: twist = action * twist_step, FlyingRoot.step, then the limits.
        twist = action[:6] * codec.twist_step
        expected = np.minimum(np.maximum(_reference_step(codec.flying, root, twist), codec.root_low), codec.root_high)
        np.testing.assert_array_equal(np.array(codec.flying_targets(action[:6].tolist(), root.tolist())), expected)
        np.testing.assert_array_equal(codec.decode_root(action, root, None), expected)


class TurnedRelocate(RelocateEnv):
    """A turned root frame: decode_root's array path (the world box) instead of flying_targets."""

    wrist_quat = (float(np.cos(0.35)), 0.0, 0.0, float(np.sin(0.35)))


def _reference_obs(env) -> np.ndarray:
    """The observation written out part by part from public names, as before the concatenation."""
    m, d, hand = env.model, env.data, env.hand
    joints = [m.joint(n) for n in hand.root_joints + hand.all_finger_joints]
    root_dofs = [m.joint(n).dofadr[0] for n in hand.root_joints]
    jac = PalmVelocityController(m, env.palm_site_id, root_dofs).jacobian(d)
    vel = np.empty(6)
    mujoco.mju_mulMatVec(vel, jac, np.ascontiguousarray(d.qvel[root_dofs]))
    pos, quat = env.object_pose()
    parts = [d.qpos[[j.qposadr[0] for j in joints]], d.site_xpos[env.palm_site_id], vel, pos,
             quat if quat[0] >= 0 else -quat]
    if isinstance(env, RelocateEnv):
        parts.append(env.target_pos)
    elif isinstance(env, OpenDoorEnv):
        parts.append(np.array(env.door_angles()))
    return np.concatenate(parts).astype(np.float32)


@pytest.mark.parametrize(("cls", "hand"), [
    (RelocateEnv, "adroit"),  # gathered finger actuators, joints in three runs of qpos
    (RelocateEnv, "svh"),  # joints in five runs
    (RelocateEnv, "xarm6_allegro"),  # an arm: damped least squares on the palm Jacobian
    (TurnedRelocate, "allegro"),  # a turned flying root
    (FlipMugEnv, "shadow"),
    (OpenDoorEnv, "adroit"),  # a task that fills its own observation part
])
def test_env_step_gives_the_plain_formulas(cls, hand: str) -> None:
    env = cls(hand)
    env.reset(seed=4)
    codec = env.action_codec
    root_dofs = [env.model.joint(n).dofadr[0] for n in env.hand.root_joints]
    palm = PalmVelocityController(env.model, env.palm_site_id, root_dofs)
    rng = np.random.default_rng(3)
    root_ids = [env.model.actuator(n).id for n in env.hand.root_actuators]
    ids = np.r_[root_ids, env.finger_actuator_ids]
    for t in range(40):
        if t == 20 and not isinstance(env, OpenDoorEnv):
            # The same rotation with w < 0 (-q): the observation reports +q.
            adr = env.model.joint("object_joint").qposadr[0]
            quat = env.data.qpos[adr + 3 : adr + 7]
            quat *= -np.sign(quat[0])
        action = rng.uniform(-1.3, 1.3, codec.n_actions).astype(np.float32)
        expected_ctrl = codec.decode(action, env.data.ctrl[root_ids].copy(), palm.jacobian(env.data).copy())
        obs, reward, terminated, truncated, info = env.step(action)
        np.testing.assert_array_equal(env.data.ctrl[ids], expected_ctrl)
        np.testing.assert_array_equal(obs, _reference_obs(env))
        if t == 20 and not isinstance(env, OpenDoorEnv):
            assert env.data.xquat[env.object_body_id][0] < 0 < obs[env.observation_layout["object_quat"]][0]
        assert obs.dtype == np.float32 and obs.shape == env.observation_space.shape
        terms = [v for k, v in info.items() if k.startswith("reward_")]
        total = 0.0
        for v in terms:
            total += v
        assert reward == total and not terminated and not truncated
        assert list(info)[:4] == ["success", "stage1", "stage2", "unstable"]


def test_env_step_takes_what_it_took() -> None:
    env = RelocateEnv("allegro")
    a = np.full(env.action_space.shape, 0.25)
    env.reset(seed=0)
    first = env.step(a[None, :])[0]  # (1, n): broadcast by assignment, as before
    env.reset(seed=0)
    np.testing.assert_array_equal(env.step(list(a))[0], first)
    with pytest.raises(ValueError):
        env.step(np.zeros(env.action_space.shape[0] + 1))


def _plain_rollouts(envs, arrays, seqs, horizon):
    """The sampler's lockstep rollout written per env and per step (its numbers before the batching)."""
    from manyhands.learn.sampler import numpy_mean_action

    low, high = envs[0].action_space.low, envs[0].action_space.high
    std = np.exp(arrays["log_std"])
    noise, x = [], []
    for env, seq in zip(envs, seqs):
        env_seed, noise_seed = (int(s) for s in seq.generate_state(2))
        noise.append(np.random.default_rng(noise_seed).standard_normal((horizon, std.shape[0])))
        x.append(np.asarray(env.reset(seed=env_seed)[0], dtype=np.float64))
    x = np.stack(x)
    out = [([], [], []) for _ in envs]
    for t in range(horizon):
        mean = numpy_mean_action(arrays, x)
        for k, env in enumerate(envs):
            action = mean[k] + std * noise[k][t]
            out[k][0].append(x[k].copy())
            out[k][1].append(action)
            obs, reward, *_ = env.step(np.clip(action, low, high).astype(np.float32))
            out[k][2].append(float(reward))
            x[k] = np.asarray(obs, dtype=np.float64).ravel()
    return out


def test_rollout_batch_gives_the_per_env_loop() -> None:
    from manyhands.learn.sampler import rollout_batch, trajectory_seed

    horizon = 12
    make = [lambda: gym.make("manyhands/Relocate-v0", hand="allegro", max_episode_steps=horizon)] * 3
    envs, plain = [f() for f in make], [f().unwrapped for f in make]
    rng = np.random.default_rng(5)
    n_obs, n_act = envs[0].observation_space.shape[0], envs[0].action_space.shape[0]
    arrays = {"obs_mean": rng.normal(0, 0.1, n_obs), "obs_std": rng.uniform(0.5, 2.0, n_obs),
              "log_std": np.full(n_act, -0.5), "w0": rng.normal(0, 0.2, (8, n_obs)), "b0": rng.normal(0, 0.1, 8),
              "w1": rng.normal(0, 0.5, (n_act, 8)), "b1": rng.normal(0, 0.1, n_act)}
    seqs = [trajectory_seed(3, 0, 1, k) for k in range(3)]
    got = rollout_batch(envs, arrays, seqs, deterministic=False)
    for traj, (obs, actions, rewards) in zip(got, _plain_rollouts(plain, arrays, seqs, horizon)):
        assert traj.length == horizon
        np.testing.assert_array_equal(traj.obs, np.asarray(obs, dtype=np.float32))
        np.testing.assert_array_equal(traj.actions, np.asarray(actions, dtype=np.float32))
        np.testing.assert_array_equal(traj.rewards, np.asarray(rewards))


def test_step_batch_is_each_envs_step() -> None:
    from manyhands.sim.env import step_batch

    kinds = [(RelocateEnv, "adroit"), (FlipMugEnv, "allegro"), (OpenDoorEnv, "xarm6_allegro")]
    batched, single = [cls(hand) for cls, hand in kinds], [cls(hand) for cls, hand in kinds]
    for k, (a, b) in enumerate(zip(batched, single)):
        a.reset(seed=k)
        b.reset(seed=k)
    rng = np.random.default_rng(6)
    for t in range(30):
        actions = [rng.uniform(-1.0, 1.0, env.action_space.shape).astype(np.float32) for env in single]
        if t == 12:  # one env goes unstable: it is put back to its start, the others step on
            batched[1].data.qvel[:] = single[1].data.qvel[:] = 1e12
        results = step_batch(batched, actions)
        for got, env, action in zip(results, single, actions):
            expected = env.step(action)
            np.testing.assert_array_equal(got[0], expected[0])
            assert got[1:4] == expected[1:4] and got[4] == expected[4]
        assert [r[4]["unstable"] for r in results] == [False, t == 12, False]

"""ActionCodec: the env's action mapping both ways, shared by env.step, translation and replay."""

from __future__ import annotations

import dataclasses

import gymnasium as gym
import numpy as np
import pytest

import manyhands  # noqa: F401  (registers the ids)
from manyhands.errors import UserError
from manyhands.retarget.actions import RobotModel, compute_actions
from manyhands.retarget.replay import replay_actions
from manyhands.sim.action_codec import ActionCodec
from manyhands.sim.controllers import PalmVelocityController
from manyhands.sim.tasks import RelocateEnv

OBJECT = {"object": "tomato_soup_can"}


class TurnedRelocate(RelocateEnv):
    """The wrist starts turned 40 degrees about z: the workspace box is checked in the world."""

    wrist_quat = (float(np.cos(0.35)), 0.0, 0.0, float(np.sin(0.35)))


def _env(hand: str = "allegro"):
    env = gym.make("manyhands/Relocate-v0", hand=hand, disable_env_checker=True, **OBJECT)
    env.reset(seed=0)
    return env


def _palm_jacobian(raw) -> np.ndarray:
    """The palm Jacobian over the root DoFs at the env's current state (from public names only)."""
    dofs = [raw.model.joint(n).dofadr[0] for n in raw.hand.root_joints]
    return PalmVelocityController(raw.model, raw.palm_site_id, dofs).jacobian(raw.data).copy()


def _root_and_fingers(raw) -> tuple[np.ndarray, np.ndarray]:
    root = np.array([raw.model.actuator(n).id for n in raw.hand.root_actuators])
    return root, raw.finger_actuator_ids


@pytest.fixture(scope="module")
def allegro():
    return _env("allegro")


def test_env_step_decodes_every_action_with_its_codec(allegro):
    raw = allegro.unwrapped
    codec = ActionCodec.from_env(allegro)
    assert codec is raw.action_codec  # the env's own object, not a copy
    root, fingers = _root_and_fingers(raw)
    rng = np.random.default_rng(0)
    allegro.reset(seed=0)
    for _ in range(5):
        action = rng.uniform(-1.3, 1.3, codec.n_actions).astype(np.float32)  # some entries get clipped
        expected = codec.decode(action, raw.data.ctrl[root], _palm_jacobian(raw))
        allegro.step(action)
        np.testing.assert_array_equal(raw.data.ctrl[np.r_[root, fingers]], expected)


@pytest.mark.parametrize("make", [lambda: _env("allegro").unwrapped, lambda: _env("xarm6_allegro").unwrapped,
                                  lambda: TurnedRelocate("allegro", **OBJECT)], ids=["flying", "arm", "turned"])
def test_decode_inverts_encode_inside_the_ranges(make):
    raw = make()
    raw.reset(seed=1)
    codec = raw.action_codec
    root, _ = _root_and_fingers(raw)
    rng = np.random.default_rng(1)
    jac, root_ctrl = _palm_jacobian(raw), raw.data.ctrl[root].copy()
    for _ in range(10):
        fingers = rng.uniform(codec.finger_low, codec.finger_high)
        # A root target half a control period's reach away (|action| <= ~0.5).
        twist = rng.uniform(-0.5, 0.5, 6) * codec.twist_scale
        root_target = codec.decode_root(codec.twist_action(twist), root_ctrl, jac)
        targets = np.r_[root_target, fingers]
        action = codec.encode(targets, root_ctrl, jac)
        assert action.dtype == np.float32 and np.all(np.abs(action) < 1.0)
        # float32 actions: exact up to their rounding.
        np.testing.assert_allclose(codec.decode(action, root_ctrl, jac), targets, rtol=0, atol=1e-6)
        np.testing.assert_allclose(codec.decode_fingers(np.r_[np.zeros(6), codec.encode_fingers(fingers)]), fingers,
                                   rtol=0, atol=1e-12)


def test_targets_out_of_range_saturate_at_the_range(allegro):
    codec = allegro.unwrapped.action_codec
    beyond = codec.finger_high + 1.0
    entries = codec.encode_fingers(beyond)
    assert np.all(entries > 1.0)  # unclipped, so translation can count saturation
    action = np.r_[np.zeros(6), np.clip(entries, -1, 1)]
    np.testing.assert_allclose(codec.decode_fingers(action), codec.finger_high, rtol=0, atol=1e-12)


def test_clip_root_keeps_a_turned_wrist_in_the_world_box():
    raw = TurnedRelocate("allegro", **OBJECT)
    codec = raw.action_codec
    frame = codec.root_frame
    assert frame is not None  # a turned root: the box is not folded into the slide limits
    target = codec.clip_root(np.r_[5.0, -5.0, -5.0, 0.0, 0.0, 0.0])
    world = frame.origin + frame.rot @ target[:3]
    assert np.all(world >= frame.workspace_low - 1e-12) and np.all(world <= frame.workspace_high + 1e-12)
    assert world[0] == pytest.approx(frame.workspace_high[0]) and world[2] == pytest.approx(frame.workspace_low[2])


def test_changing_the_codec_changes_step_translation_and_replay():
    env = _env("allegro")
    raw = env.unwrapped
    root, _ = _root_and_fingers(raw)
    old = raw.action_codec
    robot = RobotModel(env)
    q0 = raw.data.qpos[robot.qpos_ids].copy()
    q = np.tile(q0, (21, 1))
    q[:, 0] += np.linspace(0.0, 0.02, 21)  # 2 cm forward over 0.4 s
    before = compute_actions(robot, q, raw.data.ctrl[root])

    faster = dataclasses.replace(old, twist_scale=2.0 * old.twist_scale)
    assert faster != old and dataclasses.replace(old) == old
    raw.action_codec = faster
    # env.step: the same action from the same state moves the root targets twice as far.
    moves = []
    for _ in range(2):
        env.reset(seed=0)
        start = raw.data.ctrl[root].copy()
        env.step(np.r_[0.5, np.zeros(old.n_actions - 1)].astype(np.float32))
        moves.append(raw.data.ctrl[root][0] - start[0])
        raw.action_codec = old
    assert moves[0] == pytest.approx(2.0 * moves[1], rel=1e-9)

    # Translation reads the env's codec: the same motion needs half the action.
    raw.action_codec = faster
    env.reset(seed=0)
    after = compute_actions(RobotModel(env), q, raw.data.ctrl[root])
    assert after.codec is faster and before.codec is old
    np.testing.assert_allclose(after.actions[:, 0], 0.5 * before.actions[:, 0], rtol=1e-4, atol=1e-6)
    # Replay refuses actions computed for another mapping.
    with pytest.raises(UserError, match="action mapping"):
        replay_actions(env, 0, before.actions, robot.qpos_ids, before.codec)
    assert replay_actions(env, 0, after.actions, robot.qpos_ids, after.codec).robot_qpos.shape == (21, len(q0))


def test_codec_arrays_are_read_only_and_only_task_envs_have_one(allegro):
    codec = allegro.unwrapped.action_codec
    with pytest.raises(ValueError):
        codec.finger_mid[0] = 1.0  # shared by the env and every translation: no silent edits
    with pytest.raises(UserError, match="action_codec"):
        ActionCodec.from_env(gym.make("CartPole-v1"))

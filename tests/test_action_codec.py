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


# ------------------------------------------------------------ the flying wrist as a rotation


def _palm_rot(raw, root_targets: np.ndarray) -> np.ndarray:
    """World rotation of the root body with the root joints at ``root_targets`` (MuJoCo's own kinematics)."""
    import mujoco

    data = mujoco.MjData(raw.model)
    data.qpos[[raw.model.joint(n).qposadr[0] for n in raw.hand.root_joints]] = root_targets
    mujoco.mj_kinematics(raw.model, data)
    return data.xmat[raw.model.body(raw.hand.root_body).id].reshape(3, 3).copy(), data.site_xpos[raw.palm_site_id].copy()


@pytest.mark.parametrize("make", [lambda: _env("allegro").unwrapped, lambda: TurnedRelocate("allegro", **OBJECT)],
                         ids=["flying", "turned"])
def test_flying_wrist_turns_past_pi_without_a_wrap_or_a_clip(make):
    """A constant twist about world x for more than half a turn: the hinge angle goes on past pi, continuously,
    and the wrist's rotation is exactly the integrated rotation vector (the Jacobian is not used)."""
    from manyhands.sim.flying_root import rotvec_matrix

    raw = make()
    raw.reset(seed=0)
    codec = raw.action_codec
    assert codec.flying is not None
    root, _ = _root_and_fingers(raw)
    ctrl = raw.data.ctrl[root].copy()
    rot0, palm0 = _palm_rot(raw, ctrl)
    action = np.zeros(codec.n_actions)
    action[3] = 1.0
    steps = int(np.ceil(1.3 * np.pi / codec.twist_step[3]))  # 1.3 half turns
    angles = []
    for _ in range(steps):
        ctrl = codec.decode_root(action, ctrl, np.full((6, 6), np.nan))  # jac unused: NaN would show
        angles.append(ctrl[3:].copy())
    angles = np.array(angles)
    assert np.abs(np.diff(angles, axis=0)).max() < 2 * codec.twist_step[3]  # no jump of a turn
    turned = steps * codec.twist_step[3]
    assert turned > 1.2 * np.pi
    rot, palm = _palm_rot(raw, ctrl)
    np.testing.assert_allclose(rot, np.array(rotvec_matrix(turned, 0.0, 0.0)).reshape(3, 3) @ rot0, atol=1e-9)
    np.testing.assert_allclose(palm, palm0, atol=1e-9)  # a pure rotation turns the wrist about the palm


def test_flying_wrist_steps_through_gimbal_lock():
    """Pitch through +-pi/2, where the Euler hinges' Jacobian is singular: each step lands on its exact rotation,
    and twist_to gives back the twist that did it."""
    from manyhands.sim.flying_root import rotvec_matrix

    raw = _env("allegro").unwrapped
    codec = raw.action_codec
    ctrl = np.array([0.0, 0.0, 0.0, 0.3, 1.5, -0.2])  # 4 degrees short of the lock
    rng = np.random.default_rng(2)
    for _ in range(20):
        twist = np.r_[rng.uniform(-0.5, 0.5, 3), 0.0, 0.9, 0.0] * codec.twist_scale  # mostly pitching
        rot0, palm0 = _palm_rot(raw, ctrl)
        new = codec.decode_root(codec.twist_action(twist), ctrl, np.eye(6))
        rot1, palm1 = _palm_rot(raw, new)
        step = twist * codec.control_dt
        np.testing.assert_allclose(rot1, np.array(rotvec_matrix(*step[3:])).reshape(3, 3) @ rot0, atol=1e-9)
        np.testing.assert_allclose(palm1 - palm0, step[:3], atol=1e-9)
        np.testing.assert_allclose(codec.twist_to(ctrl, new, np.eye(6)), twist, atol=1e-7)
        ctrl = new
    assert ctrl[4] < 1.45 or abs(ctrl[3]) > 1.0  # it went over the lock (b turned back, or a and c swung round)


def test_nearest_euler_picks_the_branch_and_turn_next_to_the_reference():
    from manyhands.sim.flying_root import euler_xyz_matrix, nearest_euler_xyz

    rng = np.random.default_rng(4)
    for _ in range(50):
        e = rng.uniform(-4.0, 4.0, 3)
        m = euler_xyz_matrix(*e)
        np.testing.assert_allclose(nearest_euler_xyz(m, e + rng.normal(0, 0.05, 3)), e, atol=1e-9)
        # The other branch (a + pi, pi - b, c + pi) is the same rotation: taken when it is the nearer one.
        other = e + [np.pi, np.pi - 2 * e[1], np.pi]
        np.testing.assert_allclose(euler_xyz_matrix(*other), m, atol=1e-12)
        np.testing.assert_allclose(nearest_euler_xyz(m, other + 0.01), other, atol=1e-9)


def test_flip_mug_turns_the_wrist_faster_than_the_other_tasks():
    flip = gym.make("manyhands/FlipMug-v0", hand="allegro", disable_env_checker=True).unwrapped
    relocate = _env("allegro").unwrapped
    assert flip.action_codec.twist_scale[3] == flip.palm_angular_speed == 6.0
    assert relocate.action_codec.twist_scale[3] == 1.57

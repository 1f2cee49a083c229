"""Every task with every registered hand: spaces, check_env, random actions, palm control."""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest
from conftest import SIM_HANDS as HANDS
from conftest import SIM_TASKS as TASKS
from conftest import make_sim_env as make
from gymnasium.utils.env_checker import check_env

import manyhands  # noqa: F401  (registers the ids)


def _hold_fingers(env) -> np.ndarray:
    """Finger action entries that keep the finger targets where they are."""
    codec = env.action_codec
    return np.clip(codec.encode_fingers(env.data.ctrl[env.finger_actuator_ids]), -1.0, 1.0).astype(np.float32)


@pytest.mark.parametrize("hand", HANDS)
@pytest.mark.parametrize("task", sorted(TASKS))
def test_spaces_follow_the_hand(task, hand):
    env = make(task, hand)
    h = env.hand
    assert env.action_space.dtype == np.float32 and env.observation_space.dtype == np.float32
    assert env.action_space.shape == (6 + len(h.finger_actuators),)
    assert np.all(env.action_space.low == -1) and np.all(env.action_space.high == 1)
    layout = env.observation_layout
    assert layout["robot_qpos"].stop - layout["robot_qpos"].start == len(h.root_joints) + len(h.all_finger_joints)
    extra = {"relocate": 3, "relocate_potted": 3, "relocate_mustard": 3, "flip_mug": 0, "open_door": 2}[task]
    assert env.observation_space.shape == (len(h.root_joints) + len(h.all_finger_joints) + 16 + extra,)
    obs, info = env.reset(seed=0)
    assert obs.shape == env.observation_space.shape and np.all(np.isfinite(obs))
    assert set(info) >= {"success", "stage1", "stage2", "unstable"}


@pytest.mark.parametrize("hand", HANDS)
@pytest.mark.parametrize("task", ["relocate", "flip_mug", "open_door"])
def test_check_env(task, hand):
    env_id, kwargs = TASKS[task]
    env = gym.make(env_id, hand=hand, **kwargs).unwrapped
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # any checker warning fails the test
        check_env(env, skip_render_check=True)
    env.close()


@pytest.mark.parametrize("hand", HANDS)
@pytest.mark.parametrize("task", sorted(TASKS))
def test_random_actions_short(task, hand):
    """The short version of the 10,000-step robustness run (see test_sim_robustness.py)."""
    env = make(task, hand)
    env.reset(seed=1)
    env.action_space.seed(1)
    for t in range(150):
        obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
        assert np.all(np.isfinite(obs)) and np.isfinite(reward)
        assert not terminated and not info["unstable"]
        if truncated:
            env.reset()


@pytest.mark.parametrize("hand", HANDS)
@pytest.mark.parametrize("axis", [0, 2])
def test_palm_velocity_moves_the_palm(hand, axis):
    """A constant palm velocity along world x (or z) moves the palm that way, for flying and arm hands."""
    env = make("open_door", hand)
    env.reset(seed=0)
    start, _ = env.palm_pose()
    action = np.zeros(env.action_space.shape, dtype=np.float32)
    action[6:] = _hold_fingers(env)
    sign = -1.0 if axis == 2 else 1.0  # the door is ahead: move forward, or down
    action[axis] = 0.3 * sign
    for _ in range(8):
        env.step(action)
    action[axis] = 0.0
    for _ in range(12):
        env.step(action)
    moved = env.palm_pose()[0] - start
    expected = 0.3 * 8 * env.control_dt  # 0.048 m
    assert sign * moved[axis] == pytest.approx(expected, rel=0.3)
    others = np.delete(moved, axis)
    assert np.all(np.abs(others) < 0.3 * expected)


@pytest.mark.parametrize("hand", HANDS)
def test_palm_rotation_turns_the_palm(hand):
    env = make("relocate", hand)
    env.reset(seed=0)
    _, rot0 = env.palm_pose()
    action = np.zeros(env.action_space.shape, dtype=np.float32)
    action[6:] = _hold_fingers(env)
    action[5] = 0.5  # yaw about world z at 0.785 rad/s
    for _ in range(10):
        env.step(action)
    action[5] = 0.0
    for _ in range(10):
        env.step(action)
    _, rot = env.palm_pose()
    rel = rot @ rot0.T
    yaw = np.arctan2(rel[1, 0], rel[0, 0])
    assert yaw == pytest.approx(0.5 * 1.57 * 10 * env.control_dt, rel=0.25)

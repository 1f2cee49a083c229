"""The scripted operator: start pose, limits, smoothness, and seeded direct-drive success."""

from __future__ import annotations

import numpy as np
import pytest

from manyhands.geometry import quat_to_mat
from manyhands.hand.shape import HandShape
from manyhands.sim.teleop_driver import TeleopDriver
from manyhands.teleop.scripts import TASKS, HandTarget, make_script, run_direct
from manyhands.teleop.scripts.base import (
    MAX_WRIST_SPEED,
    SmoothWrist,
    TargetNoise,
    make_task_env,
    pose_in_limits,
)

# (task, relocate object) pairs the floors are set on.
CASES = [
    ("relocate", "tomato_soup_can"),
    ("relocate", "potted_meat_can"),
    ("relocate", "mustard_bottle"),
    ("flip", None),
    ("door", None),
]


def _episode_targets(
    task: str, obj: str | None, seed: int, fps: float = 25.0
) -> tuple[list[float], list[HandTarget]]:
    """Sample a script at ``fps`` (as the camera wrapper does) while driving the env at its own rate."""
    shape = HandShape.random(1000 + seed)
    env = make_task_env(task, shape, obj)
    teleop = TeleopDriver(env)
    teleop.reset(seed=seed)
    script = make_script(task, shape)
    script.reset(env, np.random.default_rng(seed))
    times = list(np.arange(0.0, script.duration, 1.0 / fps))
    targets = []
    k = 0
    for t in times:
        target = script(env, t)
        targets.append(target)
        # Step the env up to the next frame time with this target.
        while k * env.control_dt < t + 1.0 / fps:
            teleop.step(target.root_target(), target.pose.ravel(), 1.0)
            k += 1
    return times, targets


@pytest.mark.parametrize("task,obj", CASES)
def test_starts_at_the_calibration_pose(task: str, obj: str | None) -> None:
    """At t = 0 the script returns the robot's start pose with a flat hand."""
    shape = HandShape.random(3)
    env = make_task_env(task, shape, obj)
    env.reset(seed=3)
    script = make_script(task, shape)
    script.reset(env, np.random.default_rng(3))
    target = script(env, 0.0)
    assert np.allclose(target.wrist_pos, env.wrist_pos)
    assert np.allclose(target.wrist_rot, quat_to_mat(np.asarray(env.wrist_quat)), atol=1e-9)
    assert np.allclose(target.pose, 0.0)
    assert target.pose.shape == (15, 3)
    assert script.duration <= env.horizon * env.control_dt


@pytest.mark.parametrize("task,obj", [CASES[0], CASES[2], CASES[3], CASES[4]])
def test_motion_is_smooth_and_inside_limits(task: str, obj: str | None) -> None:
    """Sampled at 25 fps: poses inside the limits, wrist speed bounded, rotations proper."""
    times, targets = _episode_targets(task, obj, seed=1)
    assert all(pose_in_limits(tg.pose) for tg in targets)
    pos = np.array([tg.wrist_pos for tg in targets])
    speed = np.linalg.norm(np.diff(pos, axis=0), axis=1) / np.diff(times)
    assert speed.max() <= MAX_WRIST_SPEED * 1.01
    for tg in targets:
        assert np.allclose(tg.wrist_rot.T @ tg.wrist_rot, np.eye(3), atol=1e-9)
        assert np.linalg.det(tg.wrist_rot) == pytest.approx(1.0)
    # Finger joints move at human speeds too (no jumps between frames).
    poses = np.array([tg.pose for tg in targets])
    assert np.abs(np.diff(poses, axis=0)).max() <= 6.0 / 25.0 + 1e-9


def test_smooth_wrist_caps_speed_and_acceleration() -> None:
    """A far goal is approached at no more than the speed cap, velocity continuous."""
    wrist = SmoothWrist(np.zeros(3), np.eye(3))
    velocities = []
    for _ in range(100):
        wrist.update(np.array([1.0, 0.0, 0.0]), np.eye(3), 0.02)
        velocities.append(wrist.vel.copy())
    v = np.array(velocities)
    assert np.linalg.norm(v, axis=1).max() <= MAX_WRIST_SPEED + 1e-9
    assert np.abs(np.diff(v[:, 0])).max() / 0.02 <= wrist.max_accel + 1e-6


@pytest.mark.parametrize("task,obj,seed", [(t, o, s) for t, o in CASES if t != "flip" for s in (2, 3)])
def test_seeded_direct_drive_succeeds(task: str, obj: str | None, seed: int) -> None:
    """Direct drive (no perception) solves seeded relocate and door episodes."""
    shape = HandShape.random(1000 + seed)
    env = make_task_env(task, shape, obj)
    result = run_direct(env, make_script(task, shape), seed)
    assert result["success"], result
    assert result["stage1"] and not result["unstable"]


def test_flip_mostly_succeeds() -> None:
    """The flip (about 80 % in direct drive) solves most of a few seeded episodes; each raises the mug."""
    wins = 0
    for seed in range(3, 8):
        shape = HandShape.random(1000 + seed)
        result = run_direct(make_task_env("flip", shape), make_script("flip", shape), seed)
        assert result["stage1"] and not result["unstable"], result
        wins += result["success"]
    assert wins >= 3


def test_noisy_targets_still_solve_the_door() -> None:
    """Perturbed targets (perception-like error) do not break a scripted episode."""
    shape = HandShape.random(1002)
    env = make_task_env("door", shape)
    assert run_direct(env, make_script("door", shape), 2, noise=TargetNoise())["success"]


def test_unknown_task_is_refused() -> None:
    """make_script names its tasks."""
    assert set(TASKS) == {"relocate", "flip", "door"}
    with pytest.raises(ValueError):
        make_script("juggle", HandShape())


@pytest.mark.slow
@pytest.mark.parametrize("task,obj,floor", [(t, o, 0.9 if t == "relocate" else 0.6) for t, o in CASES])
def test_floors_over_50_seeds(task: str, obj: str | None, floor: float) -> None:
    """The floors hold in direct drive over 50 seeded episodes."""
    wins = 0
    for seed in range(50):
        shape = HandShape.random(1000 + seed)
        env = make_task_env(task, shape, obj)
        wins += run_direct(env, make_script(task, shape), seed)["success"]
    assert wins / 50 >= floor

"""Reward terms point the right way; success and stage flags follow the paper's rules."""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest

from manyhands.geometry import axis_angle_quat
from manyhands.sim.tasks import FlipMugEnv, OpenDoorEnv, RelocateEnv, flip_mug, open_door, relocate
from manyhands.sim.tasks.flip_mug import SETTLE_TIME


def test_relocate_terms_point_the_right_way():
    assert relocate.reach_term(0.05) > relocate.reach_term(0.2) > relocate.reach_term(0.6) == relocate.reach_term(0.9)
    assert relocate.contact_term(True) > relocate.contact_term(False) == 0.0
    assert relocate.lift_term(0.1, True) > relocate.lift_term(0.02, True) > relocate.lift_term(0.0, True) == 0.0
    assert relocate.lift_term(0.1, False) == 0.0  # a lift the hand has nothing to do with earns nothing
    assert relocate.carry_term(0.01, 0.0, 0.0) == 0.0  # not lifted yet
    assert relocate.carry_term(0.1, 0.05, 0.05) > relocate.carry_term(0.1, 0.2, 0.05) > relocate.carry_term(0.1, 0.2, 0.3)
    assert relocate.near_target_term(0.01) > relocate.near_target_term(0.08) > relocate.near_target_term(0.1) == 0.0


def test_flip_terms_point_the_right_way():
    assert flip_mug.reach_term(0.05) > flip_mug.reach_term(0.3)
    assert flip_mug.contact_term(True) > flip_mug.contact_term(False)
    assert flip_mug.upright_term(1.0) > flip_mug.upright_term(0.5) > flip_mug.upright_term(0.0) > flip_mug.upright_term(-1.0)
    assert flip_mug.displacement_term(0.0) > flip_mug.displacement_term(0.1) > flip_mug.displacement_term(0.3)
    assert flip_mug.success_term(True) > flip_mug.success_term(False) == 0.0


def test_door_terms_point_the_right_way():
    assert open_door.reach_term(0.05) > open_door.reach_term(0.3)  # DAPG's sign, not gymnasium-robotics v1's
    assert open_door.contact_term(True) > open_door.contact_term(False)
    assert open_door.handle_term(0.8) > open_door.handle_term(0.2) > open_door.handle_term(0.0)
    assert open_door.open_term(False, 1.0) == 0.0
    assert open_door.open_term(True, 1.0) > open_door.open_term(True, 0.2) > 0.0


def _info_after(env, edit, steps: int = 1) -> dict:
    env.reset(seed=0)
    edit(env)
    mujoco.mj_forward(env.model, env.data)
    for _ in range(steps):
        info = env.step(np.zeros(env.action_space.shape, dtype=np.float32))[4]
    return info


def test_relocate_success_and_stages():
    env = RelocateEnv("customized")
    info = _info_after(env, lambda e: None)
    assert not info["success"] and not info["stage1"] and not info["stage2"]

    def lift(e):
        e.data.qpos[e._obj_qpos + 2] += 0.06

    info = _info_after(env, lift)
    assert info["stage1"] and not info["stage2"]

    def to_target(e):
        a = e._obj_qpos
        e.data.qpos[a : a + 3] = e.target_pos + [0.05, 0.0, 0.0]

    info = _info_after(env, to_target)
    assert info["success"] and info["stage1"] and info["stage2"]
    assert info["reward_near_target"] > 0 and info["reward_carry"] > 0

    def near_but_not_enough(e):
        a = e._obj_qpos
        e.data.qpos[a : a + 3] = e.target_pos + [0.12, 0.0, 0.0]

    assert not _info_after(env, near_but_not_enough)["success"]


def test_flip_success_is_within_five_degrees_of_upright():
    env = FlipMugEnv("customized")

    def stand(angle):
        def edit(e):
            a = e._obj_qpos
            e.data.qpos[a : a + 3] = [0.0, 0.0, 0.5 * 0.081 + 0.001]
            e.data.qpos[a + 3 : a + 7] = axis_angle_quat([1.0, 0.0, 0.0], angle)
        return edit

    info = _info_after(env, stand(math.radians(3.0)))
    assert info["success"] and info["stage1"] and info["stage2"] and info["reward_success"] > 0
    # With a settle_time success waits for the mug to be at rest: not on the first step, after a few.
    settling = FlipMugEnv("customized", settle_time=SETTLE_TIME)
    settle = round(SETTLE_TIME / env.control_dt) + 5  # the placed mug rocks for a few steps first
    assert not _info_after(settling, stand(math.radians(3.0)))["success"]
    assert _info_after(settling, stand(math.radians(3.0)), settle)["success"]
    # A mug upright but moving (spinning about its axis) is not a success then.
    def spinning(e):
        stand(math.radians(3.0))(e)
        e.data.qvel[e._obj_dof + 5] = 10.0
    assert not _info_after(settling, spinning, settle)["success"]
    assert _info_after(env, spinning, settle)["success"]  # without: the angle alone
    info = _info_after(env, stand(math.radians(8.0)))
    assert not info["success"] and info["stage1"]
    info = _info_after(env, lambda e: None)
    assert not info["success"] and not info["stage1"]
    upside_down = _info_after(env, stand(math.pi))
    assert not upside_down["success"] and upside_down["reward_upright"] < 0


def test_door_success_and_unlock_stage():
    env = OpenDoorEnv("customized")
    assert not _info_after(env, lambda e: None)["stage1"]

    def turn_handle(e):
        e.data.qpos[e._handle_qpos] = e.unlock_angle + 0.2

    info = _info_after(env, turn_handle)
    assert info["stage1"] and not info["success"] and info["reward_open"] > 0

    def open_wide(e):
        e.data.qpos[e._hinge_qpos] = math.radians(65.0)

    info = _info_after(env, open_wide)
    assert info["success"] and info["stage1"] and info["stage2"]
    obs = env.step(np.zeros(env.action_space.shape, dtype=np.float32))[0]
    lay = env.observation_layout
    assert obs[lay["door_angle"]][0] == pytest.approx(env.door_angles()[0], abs=1e-5)
    assert obs[lay["handle_angle"]][0] == pytest.approx(env.door_angles()[1], abs=1e-5)

"""Flip mug's own arm base: the arm-mounted xarm6_allegro stands where the task says and reaches the flip's wrist."""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest

from manyhands.geometry import quat_to_mat
from manyhands.sim.controllers import orientation_error, solve_pose_ik
from manyhands.sim.scene import DEFAULT_ARM_BASE, ArmBase
from manyhands.sim.tasks.flip_mug import FLIP_ARM_BASE, FlipMugEnv
from manyhands.sim.tasks.relocate import RelocateEnv

ARM = "xarm6_allegro"

# Operator wrist poses (world position m, quaternion w-x-y-z) recorded in flip demos of
# `manyhands operator --task flip --successes 50 --seed 1000`: the wrist goes low behind
# the mug, the hand turned over, which the arm cannot reach from the scene's default corner.
FLIP_WRIST_POSES = (
    ((0.2619, 0.0513, 0.0591), (-0.0217, -0.3025, 0.9529, 0.0070)),  # seed 1001, step 80: behind the mug
    ((0.1874, 0.0001, 0.0533), (-0.0712, -0.1173, 0.9905, 0.0085)),  # seed 1009, step 72
    ((0.0948, 0.2961, 0.0550), (-0.0149, -0.4408, 0.8975, 0.0078)),  # seed 1005, step 80: to the mug's left
)


class CornerFlipMugEnv(FlipMugEnv):
    """Flip mug with the arm base left at the scene's default corner (as before the task had its own)."""

    arm_base = DEFAULT_ARM_BASE


@pytest.fixture(scope="module")
def flip_arm():
    env = FlipMugEnv(ARM)
    env.reset(seed=0)
    return env


@pytest.fixture(scope="module")
def corner_arm():
    env = CornerFlipMugEnv(ARM)
    env.reset(seed=0)
    return env


def _base_pose(env) -> tuple[np.ndarray, np.ndarray]:
    """Position and quaternion of the arm's base body in the compiled scene (what the translation reads)."""
    m = env.model
    base = int(m.body_rootid[m.body(env.hand.root_body).id])
    return m.body_pos[base].copy(), m.body_quat[base].copy()


def _ee_pose(env, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    m = env.model
    data = mujoco.MjData(m)
    data.qpos[:] = env.data.qpos
    data.qpos[[m.joint(j).qposadr[0] for j in env.hand.root_joints]] = q
    mujoco.mj_kinematics(m, data)
    site = m.site(env.hand.extra["ee_site"]).id
    quat = np.empty(4)
    mujoco.mju_mat2Quat(quat, data.site_xmat[site])
    return data.site_xpos[site].copy(), quat


def _slerp(a: np.ndarray, b: np.ndarray, s: float) -> np.ndarray:
    b = -b if a @ b < 0 else b
    angle = math.acos(min(1.0, float(a @ b)))
    if angle < 1e-9:
        return a.copy()
    return (math.sin((1 - s) * angle) * a + math.sin(s * angle) * b) / math.sin(angle)


def _path(env, pos, quat, n: int = 25) -> tuple[np.ndarray, np.ndarray]:
    """Wrist poses from the task's start pose to ``pos`` / ``quat``: positions (n, 3), quaternions (n, 4)."""
    p0, q0 = np.asarray(env.wrist_pos, float), np.asarray(env.wrist_quat, float)
    q1 = np.asarray(quat, float) / np.linalg.norm(quat)
    s = np.linspace(0.0, 1.0, n)
    return p0 + s[:, None] * (np.asarray(pos) - p0), np.array([_slerp(q0, q1, x) for x in s])


def _follow_with_ik(env, positions, quats) -> tuple[float, float]:
    """Damped least-squares IK along a path from the reset pose, warm-started; the last pose's error (m, rad)."""
    m = env.model
    site = m.site(env.hand.extra["ee_site"]).id
    qids = np.array([m.joint(j).qposadr[0] for j in env.hand.root_joints])
    dids = np.array([m.joint(j).dofadr[0] for j in env.hand.root_joints])
    q = env.data.qpos[qids].copy()
    for p, quat in zip(positions, quats):
        q, _ = solve_pose_ik(m, site, qids, dids, p, quat, q, iterations=60, qpos_base=env.data.qpos.copy())
    pos, quat = _ee_pose(env, q)
    return float(np.linalg.norm(pos - positions[-1])), float(np.linalg.norm(orientation_error(quats[-1], quat)))


def test_the_flip_env_stands_the_arm_base_where_the_task_says(flip_arm):
    pos, quat = _base_pose(flip_arm)
    np.testing.assert_allclose(pos, FLIP_ARM_BASE.pos, atol=1e-12)
    np.testing.assert_allclose(quat, FLIP_ARM_BASE.quat, atol=1e-12)
    assert not np.allclose(pos, DEFAULT_ARM_BASE.pos)
    # On the table's edge, clear of the mug's start area (|xy| <= 0.1 m) by far.
    assert 0.4 <= abs(pos[1]) <= 0.6 and pos[2] == 0.0
    # The arm's start pose puts the wrist at the task's start pose, the arm above the table, touching nothing.
    ee_pos, ee_quat = _ee_pose(flip_arm, flip_arm.data.qpos[[flip_arm.model.joint(j).qposadr[0]
                                                              for j in flip_arm.hand.root_joints]])
    np.testing.assert_allclose(ee_pos, flip_arm.wrist_pos, atol=1e-3)
    assert np.linalg.norm(orientation_error(np.asarray(flip_arm.wrist_quat, float), ee_quat)) < 1e-2
    m, d = flip_arm.model, flip_arm.data
    arm_bodies = {m.body(n).id for n in ("link1", "link2", "link3", "link4", "link5", "link6")}
    touching = [c for c in d.contact[:d.ncon] if {m.geom_bodyid[c.geom1], m.geom_bodyid[c.geom2]} & arm_bodies]
    assert not touching
    assert min(d.xpos[b][2] for b in arm_bodies) > 0.15


def test_other_tasks_and_flying_hands_keep_the_scene_default():
    relocate = RelocateEnv(ARM)
    pos, quat = _base_pose(relocate)
    np.testing.assert_allclose(pos, DEFAULT_ARM_BASE.pos, atol=1e-12)
    np.testing.assert_allclose(quat, DEFAULT_ARM_BASE.quat, atol=1e-12)
    flying = FlipMugEnv("allegro")  # no arm: the root body stands at the task's start wrist pose
    root = flying.model.body(flying.hand.root_body).id
    np.testing.assert_allclose(flying.model.body_pos[root], flying.wrist_pos, atol=1e-12)


@pytest.mark.parametrize("pose", FLIP_WRIST_POSES)
def test_the_arm_reaches_the_flip_wrist_from_the_task_base(flip_arm, corner_arm, pose):
    pos_err, rot_err = _follow_with_ik(flip_arm, *_path(flip_arm, *pose))
    assert pos_err < 0.003 and rot_err < math.radians(2.0)
    # From the default corner the same pose is out of reach (the reason for the task's own base).
    corner_pos, corner_rot = _follow_with_ik(corner_arm, *_path(corner_arm, *pose))
    assert corner_pos + 0.1 * corner_rot > 0.05


def test_the_translation_frame_uses_the_env_base(flip_arm, corner_arm):
    """A short track from the start wrist to a recorded low wrist, retargeted as the translation does it."""
    from manyhands.retarget.actions import RobotModel
    from manyhands.retarget.defaults import human_flat_keypoints
    from manyhands.retarget.episode_keypoints import SourceTrajectory
    from manyhands.retarget.translate import retarget_source

    positions, quats = _path(flip_arm, *FLIP_WRIST_POSES[0])
    rots = np.array([quat_to_mat(q) for q in quats])
    # The operator's flat hand carried rigidly by the wrist.
    keypoints = {name: np.einsum("tij,j->ti", rots, p) + positions for name, p in human_flat_keypoints().items()}
    source = SourceTrajectory(
        episode="synthetic", task="manyhands/FlipMug-v0", env_kwargs={}, seed=0, control_dt=flip_arm.control_dt,
        keypoints=keypoints, wrist_pos=positions, wrist_rot=rots, object_pos=np.zeros((len(positions), 3)),
        success=True,
    )

    def wrist_errors(env) -> list[float]:
        robot = RobotModel(env)
        q, _ = retarget_source(source, env, robot)
        errors = []
        for t in (0, len(q) - 1):
            pos, quat = _ee_pose(env, q[t, :6])
            errors.append(float(np.linalg.norm(pos - positions[t])
                                + 0.1 * np.linalg.norm(orientation_error(quats[t], quat))))
        return errors

    start, end = wrist_errors(flip_arm)
    # The wrist rows trade a little against the (scaled) keypoints: as close at the far end as at the start.
    assert start < 0.03 and end < start + 0.005
    corner_start, corner_end = wrist_errors(corner_arm)
    assert corner_start < 0.03 and corner_end > 0.1


def test_an_arm_base_is_checked():
    with pytest.raises(ValueError, match="pos"):
        ArmBase(pos=(0.0, float("nan"), 0.0))
    with pytest.raises(ValueError, match="yaw"):
        ArmBase(yaw=float("inf"))


def test_the_flip_retarget_default_for_the_arm():
    """Flip mug's per-task default for the arm: wrist rows at weight 1 (docs/sim2real/training.md#demos)."""
    from manyhands.retarget.config import RetargetConfig
    from manyhands.retarget.translate import default_task_retarget_configs

    config = default_task_retarget_configs()["manyhands/FlipMug-v0"][ARM]
    assert config.hand == ARM
    assert config.root.arm_pose_weight == 1.0 < RetargetConfig(hand=ARM).root.arm_pose_weight
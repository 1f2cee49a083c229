"""The customized hand: built from a shape, it *is* the human model in MuJoCo."""

from __future__ import annotations

import json

import mujoco
import numpy as np
import pytest

from manyhands.hand.kinematics import forward_kinematics
from manyhands.hand.limits import POSE_LOWER, POSE_UPPER
from manyhands.hand.shape import N_SHAPE, HandShape
from manyhands.hand.skeleton import LANDMARK_NAMES
from manyhands.robots.customized import build_customized_hand, pose_to_qpos


def _root_rotation(angles: np.ndarray) -> np.ndarray:
    """Rotation of the root's x, y, z hinges chained intrinsically."""
    out = np.eye(3)
    for axis, angle in enumerate(angles):
        quat = np.zeros(4)
        mujoco.mju_axisAngle2Quat(quat, np.eye(3)[axis], angle)
        mat = np.zeros(9)
        mujoco.mju_quat2Mat(mat, quat)
        out = out @ mat.reshape(3, 3)
    return out


def test_model_structure():
    hand = build_customized_hand(HandShape())
    model = hand.compile()
    assert model.nq == 51 and model.nv == 51 and model.nu == 51
    assert hand.dof_per_finger == [9, 9, 9, 9, 9]
    assert len(hand.finger_actuators) == 45
    for name in LANDMARK_NAMES + ("palm",):
        assert model.site(name).id >= 0
    palm_boxes = [g for g in range(model.ngeom) if model.geom(g).name.startswith("palm_") and
                  model.geom_type[g] == mujoco.mjtGeom.mjGEOM_BOX]
    assert len(palm_boxes) == 4
    assert np.allclose(model.geom_size[palm_boxes, 2], 0.011)
    capsules = [g for g in range(model.ngeom) if model.geom(g).name.endswith("_bone")]
    assert len(capsules) == 15 and np.allclose(model.geom_size[capsules, 0], 0.010)
    # Joint ranges are the human model's limits, in radians, and match the actuators'.
    finger = [model.joint(n).id for joints in hand.finger_joints for n in joints]
    assert np.allclose(model.jnt_range[finger], np.stack([POSE_LOWER.ravel(), POSE_UPPER.ravel()], 1))
    acts = [model.actuator(a).id for a in hand.finger_actuators]
    assert np.allclose(model.actuator_ctrlrange[acts], model.jnt_range[finger])
    # Masses and inertias of a real hand's order of magnitude.
    total = model.body_subtreemass[model.body("hand_root").id]
    assert 0.15 < total < 1.0
    assert np.all(model.body_inertia[1:] > 0)


@pytest.mark.parametrize("seed", range(5))
def test_sites_coincide_with_human_model(seed):
    rng = np.random.default_rng(seed)
    shape = HandShape.random(rng)
    hand = build_customized_hand(shape)
    model = hand.compile()
    data = mujoco.MjData(model)
    skeleton = shape.rest_skeleton()
    site_ids = [model.site(n).id for n in LANDMARK_NAMES]
    worst = 0.0
    for _ in range(20):
        pose = rng.uniform(POSE_LOWER, POSE_UPPER)
        wrist_pos = rng.normal(0.0, 0.2, 3)
        wrist_angles = rng.uniform(-np.pi, np.pi, 3)
        data.qpos[:3] = wrist_pos
        data.qpos[3:6] = wrist_angles
        data.qpos[6:] = pose_to_qpos(pose)
        mujoco.mj_kinematics(model, data)
        expected = forward_kinematics(skeleton, pose, wrist_pos, _root_rotation(wrist_angles))
        worst = max(worst, np.abs(data.site_xpos[site_ids] - expected).max())
    assert worst < 1e-3  # the floor; in practice machine precision
    assert worst < 1e-9


def test_shorter_thumb_shows_in_the_model():
    betas = np.zeros(N_SHAPE)
    betas[4] = -3.0  # thumb_length
    short = build_customized_hand(HandShape(betas)).compile()
    average = build_customized_hand(HandShape()).compile()

    def thumb_length(model):
        data = mujoco.MjData(model)
        mujoco.mj_kinematics(model, data)
        return np.linalg.norm(data.site("thumb_tip").xpos - data.site("thumb_cmc").xpos)

    assert thumb_length(short) < thumb_length(average) - 0.015
    assert short.geom("thumb_cmc_bone").size[1] < average.geom("thumb_cmc_bone").size[1]


def test_no_self_collision_even_when_curled():
    hand = build_customized_hand(HandShape())
    model = hand.compile()
    data = mujoco.MjData(model)
    data.qpos[6:] = pose_to_qpos(np.clip(np.tile([0.3, 1.6, 0.0], (15, 1)), POSE_LOWER, POSE_UPPER))
    mujoco.mj_forward(model, data)
    assert data.ncon == 0


def test_stable_under_random_finger_targets():
    hand = build_customized_hand(seed=7)
    model = hand.compile()
    data = mujoco.MjData(model)
    rng = np.random.default_rng(0)
    finger = np.array([model.actuator(a).id for a in hand.finger_actuators])
    lo, hi = model.actuator_ctrlrange[finger].T
    for step in range(1000):
        if step % 20 == 0:
            data.ctrl[finger] = rng.uniform(lo, hi)
        mujoco.mj_step(model, data)
    assert np.all(np.isfinite(data.qpos))
    assert sum(w.number for w in data.warning) == 0
    # Gravity compensation and root PD keep the flying hand where it was.
    assert np.abs(data.qpos[:3]).max() < 0.01


def test_build_custom_cli_writes_loadable_model(tmp_path):
    from manyhands.cli.main import main

    assert main(["hands", "build-custom", "--seed", "4", "--out", str(tmp_path / "a")]) == 0
    model = mujoco.MjModel.from_xml_path(str(tmp_path / "a" / "hand.xml"))
    assert model.nq == 51
    shape = HandShape.load(tmp_path / "a" / "shape.json")
    assert np.allclose(shape.betas, HandShape.random(4).betas)
    # Rebuilding from the written shape gives the same model.
    assert main(["hands", "build-custom", "--shape", str(tmp_path / "a" / "shape.json"),
                 "--out", str(tmp_path / "b")]) == 0
    again = mujoco.MjModel.from_xml_path(str(tmp_path / "b" / "hand.xml"))
    assert np.allclose(again.body_pos, model.body_pos)


def test_build_custom_cli_rejects_bad_shape(tmp_path, capsys):
    from manyhands.cli.main import main

    bad = tmp_path / "shape.json"
    bad.write_text(json.dumps({"betas": [0.0, 1.0]}))
    assert main(["hands", "build-custom", "--shape", str(bad), "--out", str(tmp_path / "o")]) == 2
    assert "parameters" in capsys.readouterr().err

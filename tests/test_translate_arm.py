"""Demo translation to the arm-mounted xarm6_allegro: arm and fingers as one retargeting chain, replay-checked."""

from __future__ import annotations

import json

import mujoco
import numpy as np
import pytest

import manyhands  # noqa: F401  (registers the envs)
from manyhands.cli.main import main

HAND = "xarm6_allegro"


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    """Two successful scripted-operator Relocate demos (the soup can), as ``manyhands operator`` writes them."""
    out = tmp_path_factory.mktemp("arm") / "demos"
    code = main(["operator", "--task", "relocate", "--object", "tomato_soup_can", "--successes", "2",
                 "--max-episodes", "4", "--seed", "1000", "--out", str(out), "--json"])
    assert code == 0
    paths = sorted(out.glob("episode_*.h5"))
    assert len(paths) >= 2
    return out


@pytest.fixture(scope="module")
def translated(demos):
    from manyhands.data.recording import read_episode
    from manyhands.retarget.translate import translate_episode

    paths = [p for p in sorted(demos.glob("episode_*.h5")) if read_episode(p).success][:2]
    return [translate_episode(p, HAND) for p in paths]


def test_translated_demos_replay_to_success_on_the_arm(translated):
    for demo in translated:
        assert demo.success, demo.source_episode
        # The flying Allegro retargets these demos to about 15 mm; the arm's chain does as well.
        assert demo.keypoint_error_mm.mean() < 20.0
        assert demo.translated.saturation < 0.2


def test_the_arm_stays_on_its_start_branch_within_its_limits(translated):
    """The chain starts from the env's reset pose and moves the arm smoothly from there: no branch swap."""
    from manyhands.retarget.translate import target_env

    for demo in translated:
        env, robot = target_env(demo.task, demo.env_kwargs, HAND)
        raw = env.unwrapped
        env.reset(seed=demo.seed)
        arm = demo.translated.qpos[:, :6]
        np.testing.assert_allclose(arm[0], raw.data.qpos[robot.qpos_ids][:6], atol=1e-9)
        lo, hi = raw.model.jnt_range[[raw.model.joint(j).id for j in raw.hand.root_joints]].T
        assert np.all(arm >= lo - 1e-6) and np.all(arm <= hi + 1e-6)
        # No jump between frames: a branch swap moves joints by radians at once; the operator's fastest wrist
        # roll is about 0.11 rad per 25 ms step (4.5 rad/s).
        assert np.abs(np.diff(arm, axis=0)).max() < 0.25
        # The report's tracking compares arm joints, not slides and Euler angles it does not have.
        assert set(demo.tracking) == {"arm_rms_rad", "arm_max_rad", "finger_rms_rad", "finger_max_rad"}
        assert 0.0 < demo.tracking["arm_rms_rad"] <= demo.tracking["arm_max_rad"] < np.pi


def test_the_replayed_palm_follows_the_reference(translated):
    """The demo is in the arm base's frame (the scene turns and moves the base): the palm goes where planned."""
    from manyhands.retarget.translate import target_env

    demo = translated[0]
    env, robot = target_env(demo.task, demo.env_kwargs, HAND)
    raw = env.unwrapped
    data = mujoco.MjData(raw.model)
    palm = raw.model.site(raw.hand.palm_site).id

    def palm_at(q):
        data.qpos[robot.qpos_ids] = q
        mujoco.mj_kinematics(raw.model, data)
        return data.site_xpos[palm].copy()

    n = len(demo.replay.robot_qpos)
    error = [np.linalg.norm(palm_at(a) - palm_at(r)) for a, r in zip(demo.replay.robot_qpos, demo.translated.qpos[:n])]
    assert max(error) < 0.015  # measured up to 9 mm over 20 demos


def test_translate_cli_reports_the_arm(demos, tmp_path, capsys):
    code = main(["translate", str(demos), "--hands", HAND, "--workers", "1", "--no-datasets", "--json",
                 "--out", str(tmp_path / "out")])
    assert code == 0
    report = json.loads(capsys.readouterr().out)
    stats = report["hands"][HAND]
    assert stats["translated"] >= 2 and stats["replay_success_rate"] == 1.0 and not report["failures"]


def test_the_thumb_clears_the_wrist_links():
    """The Allegro's thumb sweeps over the flange: the estimated wrist capsules must not push it (they did,
    in 95 % of random hand poses, and the grasps slipped)."""
    from manyhands.robots.registry import build_hand

    model = build_hand(HAND).compile()
    data = mujoco.MjData(model)
    rng = np.random.default_rng(0)
    wrist = {model.body(b).id for b in ("link5", "link6")}
    hand_start = 6
    lo, hi = model.jnt_range[hand_start:].T
    touching = 0
    for _ in range(300):
        data.qpos[:] = model.key_qpos[model.key("home").id]
        data.qpos[hand_start:] = rng.uniform(lo, hi)
        mujoco.mj_forward(model, data)
        for c in data.contact[: data.ncon]:
            bodies = {int(model.geom_bodyid[c.geom1]), int(model.geom_bodyid[c.geom2])}
            touching += bool(bodies & wrist)
    assert touching == 0

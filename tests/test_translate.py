"""Demo translation: actions and inverse dynamics, replay check, Minari export, bad files, the CLI."""

from __future__ import annotations

import json
import shutil

import gymnasium as gym
import mujoco
import numpy as np
import pytest
from conftest import scripted_relocate_session

import manyhands  # noqa: F401  (registers the envs)
from manyhands.retarget.actions import ActionConfig, RobotModel, compute_actions, tracking_error
from manyhands.retarget.replay import replay_actions

RELOCATE = "manyhands/Relocate-v0"
OBJECT = {"object": "tomato_soup_can"}


def _allegro():
    env = gym.make(RELOCATE, hand="allegro", disable_env_checker=True, **OBJECT)
    env.reset(seed=0)
    return env, RobotModel(env.unwrapped)


def _known_trajectory(raw, robot: RobotModel, steps: int = 120) -> np.ndarray:
    """A smooth reach in free space: 8 cm forward, 4 cm up, a wrist turn, fingers curling and back."""
    q0 = raw.data.qpos[robot.qpos_ids].copy()
    t = np.arange(steps + 1) * raw.control_dt
    s = 0.5 - 0.5 * np.cos(np.pi * np.clip(t / 2.0, 0.0, 1.0))
    q = np.tile(q0, (steps + 1, 1))
    q[:, 0] += 0.08 * s
    q[:, 2] += 0.04 * s
    q[:, 3] += 0.2 * s
    q[:, 5] += 0.4 * s
    rng = raw.model.jnt_range[[raw.model.joint(n).id for n in robot.joint_names[6:]]]
    curl = rng[:, 0] + (rng[:, 1] - rng[:, 0]) * (0.3 + 0.25 * (1 - np.cos(2 * np.pi * t[:, None] / 3.0)))
    q[:, 6:] = q0[6:] + s[:, None] * (curl - q0[6:])
    return q


def test_actions_reproduce_a_known_trajectory():
    env, robot = _allegro()
    raw = env.unwrapped
    q = _known_trajectory(raw, robot)
    errors = {}
    for feedforward in (True, False):
        env.reset(seed=0)
        translated = compute_actions(robot, q, raw.data.ctrl[robot.root_act], ActionConfig(feedforward=feedforward))
        assert translated.actions.dtype == np.float32 and translated.actions.shape == (len(q) - 1, 22)
        assert np.all(np.abs(translated.actions) <= 1.0) and translated.saturation == 0.0
        replay = replay_actions(env, 0, translated.actions, robot.qpos_ids)
        errors[feedforward] = tracking_error(replay.robot_qpos, translated.qpos)
    # Open loop, through the palm-velocity and PD action space, the hand follows closely.
    assert errors[True]["root_pos_rms_mm"] < 1.0 and errors[True]["root_pos_max_mm"] < 2.0
    assert errors[True]["root_rot_rms_rad"] < 0.005
    assert errors[True]["finger_rms_rad"] < 0.02 and errors[True]["finger_max_rad"] < 0.1
    # Feeding the inverse-dynamics force (and the PD lag) forward is what makes it close.
    assert errors[True]["root_pos_rms_mm"] < 0.5 * errors[False]["root_pos_rms_mm"]
    assert errors[True]["finger_rms_rad"] < 0.5 * errors[False]["finger_rms_rad"]


def test_low_pass_and_finite_differences():
    from manyhands.retarget.actions import finite_differences, lowpass

    t = np.linspace(0.0, 1.0, 41)[:, None]
    qd, qdd = finite_differences(np.c_[t**2, np.sin(t)], 0.025)
    assert np.allclose(qd[1:-1, 0], 2 * t[1:-1, 0]) and np.allclose(qdd[1:-1, 0], 2.0)
    step = np.r_[np.zeros(5), np.ones(20)][:, None]
    smooth = lowpass(step, 5.0, 0.025)
    assert smooth[5, 0] < 0.5 and smooth[-1, 0] > 0.99 and np.all(np.diff(smooth[:, 0]) >= 0)
    assert np.array_equal(lowpass(step, 0.0, 0.025), step)


@pytest.mark.parametrize("hand", ["allegro", "svh"])
def test_inverse_dynamics_is_what_the_actuators_must_apply(hand):
    env = gym.make(RELOCATE, hand=hand, disable_env_checker=True, **OBJECT)
    raw = env.unwrapped
    env.reset(seed=0)
    robot = RobotModel(raw)
    if hand == "allegro":
        q = _known_trajectory(raw, robot, 60)
    else:
        q = np.tile(raw.data.qpos[robot.qpos_ids], (61, 1))
        q[:, 0] += np.linspace(0, 0.05, 61)
        index = {n: i for i, n in enumerate(robot.joint_names)}
        master = np.linspace(0, 0.6, 61)
        q[:, index["ff_medial"]] = master
        q[:, index["ff_distal"]] = 1.045 * master  # the coupling the model enforces
    translated = compute_actions(robot, q, raw.data.ctrl[robot.root_act])
    m, d = robot.model, mujoco.MjData(robot.model)  # the contact-free copy the torques came from
    for t in (10, 30, 50):
        d.qpos[robot.qpos_ids] = translated.qpos[t]
        d.qvel[:] = 0.0
        d.qvel[robot.dof_ids] = translated.qvel[t]
        # 1. qfrc_inverse applied as a generalized force (actuators off) gives back q''.
        d.ctrl[:] = 0.0
        m.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_ACTUATION)
        d.qfrc_applied[:] = 0.0
        d.qfrc_applied[robot.dof_ids] = translated.joint_torque[t]
        mujoco.mj_forward(m, d)
        m.opt.disableflags &= ~int(mujoco.mjtDisableBit.mjDSBL_ACTUATION)
        assert np.allclose(d.qacc[robot.dof_ids], translated.qacc[t], atol=1e-6 * (1 + np.abs(translated.qacc[t]).max()))
        # 2. The PD actuators at the feed-forward targets produce exactly the projected forces ...
        d.qfrc_applied[:] = 0.0
        mujoco.mj_forward(m, d)
        ctrl = robot.pd_target(
            translated.actuator_force[t], d.actuator_length[robot.act_ids], d.actuator_velocity[robot.act_ids]
        )
        d.ctrl[robot.act_ids] = ctrl
        mujoco.mj_forward(m, d)
        # (MuJoCo clamps a target outside the ctrlrange, e.g. a finger resting on its stop.)
        lo, hi = m.actuator_ctrlrange[robot.act_ids].T
        inside = ~m.actuator_ctrllimited[robot.act_ids].astype(bool) | ((ctrl >= lo) & (ctrl <= hi))
        assert inside[:6].all() and inside.mean() > 0.5
        assert np.allclose(d.actuator_force[robot.act_ids][inside], translated.actuator_force[t][inside], atol=1e-9)
        # ... and those give the reference acceleration (coupled followers through their masters).
        if hand == "allegro":
            assert np.allclose(d.qacc[robot.dof_ids], translated.qacc[t], atol=1e-6 * (1 + np.abs(translated.qacc[t]).max()))
        assert translated.id_residual[t] < 1e-9
    # 3. Stepping with qfrc_inverse applied moves the velocity by h q'' (one substep).
    d.qpos[robot.qpos_ids], d.qvel[:] = translated.qpos[30], 0.0
    d.qvel[robot.dof_ids] = translated.qvel[30]
    d.qfrc_applied[:] = 0.0
    d.qfrc_applied[robot.dof_ids] = translated.joint_torque[30]
    m.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_ACTUATION)
    before = d.qvel[robot.dof_ids].copy()
    mujoco.mj_step(m, d)
    m.opt.disableflags &= ~int(mujoco.mjtDisableBit.mjDSBL_ACTUATION)
    dv = (d.qvel[robot.dof_ids] - before) / m.opt.timestep
    scale = 1 + np.abs(translated.qacc[30]).max()
    assert np.abs(dv - translated.qacc[30]).max() < 0.05 * scale  # implicit damping shifts it slightly


def test_same_seed_same_scene_for_every_hand():
    for task, kwargs in ((RELOCATE, OBJECT), ("manyhands/FlipMug-v0", {}), ("manyhands/OpenDoor-v0", {})):
        scenes = []
        for hand in ("customized", "allegro", "svh", "adroit"):
            raw = gym.make(task, hand=hand, disable_env_checker=True, **kwargs).unwrapped
            raw.reset(seed=7)
            pos, quat = raw.object_pose()
            scenes.append(np.r_[pos, quat, raw.data.mocap_pos.ravel()])  # object, then targets / markers
        for hand, scene in zip(("allegro", "svh", "adroit"), scenes[1:]):
            assert np.allclose(scene, scenes[0], atol=1e-6), (task, hand)


# ----------------------------------------------------------- recorded episodes


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """A successful scripted-operator Relocate episode recorded through the teleop pipeline."""
    out = tmp_path_factory.mktemp("demos")
    session = scripted_relocate_session(out)
    for seed in range(6):
        result = session.run_episode(seed=seed)
        if result.success:
            for other in out.glob("*.h5"):
                if other != result.path:
                    other.unlink()
            session.close()
            return result.path
    session.close()
    # The scripted operator solves Relocate (48-50 of 50 per object, docs/teleop/README.md):
    # none of 6 is a failure of the pipeline, not a reason to skip the tests below.
    pytest.fail("the scripted operator solved none of 6 Relocate episodes")


@pytest.fixture(scope="module")
def translated(recorded):
    from manyhands.retarget.translate import translate_episode

    return {hand: translate_episode(recorded, hand) for hand in ("allegro", "svh", "adroit")}


def test_source_keypoints_follow_the_recorded_states(recorded):
    from manyhands.data.recording import read_episode
    from manyhands.retarget.episode_keypoints import (
        RESIMULATION_TOLERANCE,
        extract_source,
        rebuild_scene,
        resimulate_states,
        stale_rows,
    )

    episode = read_episode(recorded)
    env = rebuild_scene(episode)
    source = extract_source(episode, env, finger_pose="state")
    assert source.n_frames == len(episode) + 1
    # Frame 0 is the reset scene: the wrist at the task's start pose, the can on the table.
    assert np.allclose(source.wrist_pos[0], env.wrist_pos, atol=1e-9)
    # The wrist went where the operator put it (alignment target, PD-tracked).
    assert np.median(np.linalg.norm(source.wrist_pos[1:] - episode["wrist_pos"], axis=1)) < 0.02
    assert set(source.keypoints) >= {"palm", "wrist", "thumb_tip", "index_tip", "little_tip"}
    # Re-simulating the session's commands reproduces the recording.
    _, error = resimulate_states(episode, env)
    good = ~stale_rows(episode)
    assert good.any() and error < RESIMULATION_TOLERANCE
    # "target" fingers sit where the PD targets are: closed further than the simulated ones while grasping.
    target = extract_source(episode, env)
    assert np.allclose(target.wrist_pos, source.wrist_pos)
    assert not np.allclose(target.keypoints["index_tip"], source.keypoints["index_tip"])
    # The object track for the clearance term: the can's pose per frame, and the simulated
    # hand's distance to it -- clear at the reset, in contact while it carries the can.
    objects = target.objects
    assert objects is not None and objects.bodies == ("object",) and objects.n_frames == source.n_frames
    np.testing.assert_allclose(objects.body_pos[:, 0], source.object_pos, atol=1e-12)
    assert objects.hand_distance[0] > 0.01 and (objects.hand_distance <= 0).sum() > 20
    # Per hand part, at the finger targets (the per-part clearance): the same picture, the targets deeper.
    from manyhands.retarget.clearance import HAND_PARTS

    parts = objects.part_distance
    assert parts is not None and parts.shape == (objects.n_frames, len(HAND_PARTS))
    assert parts[0].min() > 0.01 and (parts.min(axis=1) <= 0).sum() > 20
    assert parts.min() < objects.hand_distance.min()  # a grasp's finger targets lie inside the can
    # The contact term's press: each fingertip at its PD targets minus the simulated one, whichever pose
    # the keypoints are read at; the targets lie past the touch while the hand grasps.
    from manyhands.retarget.contacts import TIP_LANDMARKS

    for track in (objects, source.objects):
        for k, tip in enumerate(TIP_LANDMARKS):
            np.testing.assert_allclose(track.contact_press[:, k], target.keypoints[tip] - source.keypoints[tip],
                                       atol=1e-9)
    touching = np.isfinite(objects.contact_points[..., 0])
    assert touching.any() and np.linalg.norm(objects.contact_press, axis=2)[touching].max() > 0.002
    np.testing.assert_allclose(source.objects.part_distance[0], parts[0])  # clear of the can: the same either way


def test_replay_of_translated_demos_succeeds(translated):
    # This demo (operator HandShape.random(0), seed 0) replays to success on every hand; of
    # seeds 0-5 the SVH succeeds on 0 and 4 only, Allegro and Adroit on all six.
    assert {hand: d.success for hand, d in translated.items()} == {"allegro": True, "svh": True, "adroit": True}
    for hand, demo in translated.items():
        assert len(demo.actions) == len(demo.replay.observations) - 1 == len(demo.replay.rewards)
        assert demo.translated.joint_torque.shape == demo.translated.qpos.shape
        assert np.isfinite(demo.translated.actuator_force).all()
        assert demo.keypoint_error_mm.mean() < 40.0
        assert demo.tracking["root_pos_rms_mm"] < 20.0, hand
        meta = demo.metadata()
        assert meta["replay_success"] == demo.success and meta["source_episode"].endswith(".h5")


def test_minari_dataset_writes_loads_and_recreates_its_env(translated, tmp_path, monkeypatch):
    import minari

    from manyhands.data.minari_export import episode_metadata, write_datasets

    demo = translated["allegro"]
    ids = write_datasets([demo], tmp_path / "minari")
    assert list(ids.values()) == ["manyhands/relocate-tomato_soup_can-allegro-v0"]
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    data = minari.load_dataset("manyhands/relocate-tomato_soup_can-allegro-v0")
    assert data.total_episodes == 1 and data.total_steps == len(demo.actions)
    episode = next(data.iterate_episodes())
    assert np.array_equal(episode.actions, demo.actions)
    assert episode.observations.shape == demo.replay.observations.shape
    assert episode.infos["actuator_force"].shape == (len(episode.observations), 22)
    meta = episode_metadata(data, 0)
    assert meta["replay_success"] == demo.success and meta["source_episode"] == demo.source_episode
    assert meta["mean_keypoint_error_mm"] == pytest.approx(float(demo.keypoint_error_mm.mean()))
    env = data.recover_environment()
    assert env.unwrapped.hand.name == "allegro" and env.unwrapped.object_name == "tomato_soup_can"
    obs, _ = env.reset(seed=demo.seed)
    assert np.allclose(obs, episode.observations[0], atol=1e-6)
    # The stored actions replay to the stored observations in the recreated env.
    replay = replay_actions(env, demo.seed, episode.actions, RobotModel(env.unwrapped).qpos_ids)
    assert np.allclose(replay.observations, episode.observations, atol=1e-5)
    env.close()


def test_corrupt_episode_fails_alone_and_the_cli_reports(recorded, tmp_path, capsys):
    from manyhands.cli.main import main
    from manyhands.retarget.translate import translate_folder

    demos = tmp_path / "demos"
    demos.mkdir()
    shutil.copy(recorded, demos / "episode_0000.h5")
    (demos / "episode_0001.h5").write_bytes(b"this is not an HDF5 file" * 10)
    shutil.copy(recorded, demos / "episode_0002_seed0.partial.h5")  # a run killed mid-episode
    report = translate_folder(demos, ["allegro"], None, workers=1, progress=False)
    # The corrupt file is skipped once (not once per hand) with read_episode's reason; the rest goes on.
    assert report.failures == [] and [u["path"] for u in report.unreadable] == [str(demos / "episode_0001.h5")]
    assert "episode_0001.h5" in report.unreadable[0]["reason"] and "not a readable" in report.unreadable[0]["reason"]
    assert [p["path"] for p in report.partial] == [str(demos / "episode_0002_seed0.partial.h5")]
    assert [d.source_episode for d in report.demos] == [str(demos / "episode_0000.h5")]

    out = tmp_path / "out"
    assert main(["translate", str(demos), "--hands", "allegro", "--out", str(out), "--json", "--workers", "2",
                 "--keep-failed"]) == 0
    summary = json.loads(capsys.readouterr().out)
    row = summary["hands"]["allegro"]
    assert row["demos"] == 1 and row["translated"] == 1 and row["failures"] == 0
    for key in ("mean_keypoint_error_mm", "max_keypoint_error_mm", "replay_success_rate", "seconds"):
        assert row[key] is not None
    assert [s["path"] for s in summary["skipped_unreadable"]] == [str(demos / "episode_0001.h5")]
    assert [s["path"] for s in summary["skipped_partial"]] == [str(demos / "episode_0002_seed0.partial.h5")]
    assert summary["datasets"] and (out / "report.json").exists()
    # The dataset was moved into place whole; no staging folder or temporary report is left.
    assert all((out / "minari" / name / "data").is_dir() for name in summary["datasets"].values())
    assert sorted(p.name for p in out.iterdir()) == ["minari", "report.json"]
    assert main(["translate", str(demos), "--hands", "nohand", "--out", str(out)]) == 2
    # A hand's retarget config from YAML replaces its default (here: a scale no hand would want).
    yaml_path = tmp_path / "allegro.yaml"
    yaml_path.write_text("hand: allegro\nscale: 2.0\n")
    args = ["translate", str(demos), "--hands", "allegro", "--out", str(tmp_path / "out2"), "--json",
            "--workers", "1", "--no-datasets", "--keep-failed"]
    assert main([*args, "--retarget-config", str(yaml_path)]) == 0
    scaled = json.loads(capsys.readouterr().out)["hands"]["allegro"]
    assert scaled["mean_keypoint_error_mm"] > row["mean_keypoint_error_mm"] + 5.0
    yaml_path.write_text("hand: svh\n")
    assert main([*args, "--retarget-config", str(yaml_path)]) == 2  # a config for a hand not translated


def test_translate_with_nothing_to_translate_fails_in_one_line(tmp_path, capsys):
    """An empty folder, or one of corrupt and unfinished files only: exit 2, nothing written."""
    from manyhands.cli.main import main

    empty = tmp_path / "empty"
    empty.mkdir()
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "episode_0000_seed0.h5").write_text("a text file, not an episode")
    (bad / "episode_0001_seed0.partial.h5").write_bytes(b"")
    for demos, expected in ((empty, "no episodes to translate"), (bad, "1 unreadable")):
        out = tmp_path / f"out_{demos.name}"
        assert main(["translate", str(demos), "--hands", "allegro", "--out", str(out), "--json"]) == 2
        captured = capsys.readouterr()
        assert captured.out == "" and captured.err.count("\n") == 1 and expected in captured.err
        assert not out.exists()
    assert "1 unfinished" in main_err(["translate", str(bad), "--hands", "allegro", "--out", str(tmp_path / "o")],
                                      capsys)
    text = tmp_path / "demo.h5"
    text.write_text("x")
    assert "is a file" in main_err(["translate", str(text), "--hands", "allegro", "--out", str(tmp_path / "o")],
                                   capsys)


def main_err(argv, capsys) -> str:
    """Run the CLI, expect exit 2, return its one stderr line."""
    from manyhands.cli.main import main

    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1
    return err


def test_operator_records_until_enough_successes_and_says_when_the_cap_stops_it(tmp_path, capsys, monkeypatch):
    """``manyhands operator --successes N``: the demos a translation needs in one command, with a cap."""
    from manyhands.cli.main import main
    from manyhands.cli.teleop import episode_budget
    from manyhands.errors import UserError

    assert episode_budget(10, None, None) == (10, None)
    assert episode_budget(10, 50, None) == (150, 50)  # the default cap: 3 N episodes
    assert episode_budget(10, 5, 5) == (5, 5)
    for bad in ((10, 0, None), (10, 5, 4), (10, None, 3)):
        with pytest.raises(UserError):
            episode_budget(*bad)
    base = ["operator", "--task", "door", "--no-noise", "--seed", "0", "--json"]
    assert main([*base, "--successes", "2", "--out", str(tmp_path / "a")]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["successes"] == summary["episodes"] == 2 and summary["successes_wanted"] == 2
    assert summary["episode_cap"] == 6
    # An operator that never succeeds: it stops at the cap and fails (exit 2) with a line saying so.
    import dataclasses

    from manyhands.teleop.session import TeleopSession

    original = TeleopSession.run_episode
    monkeypatch.setattr(TeleopSession, "run_episode",
                        lambda self, *a, **k: dataclasses.replace(original(self, *a, **k), success=False))
    assert main([*base, "--successes", "1", "--max-episodes", "2", "--out", str(tmp_path / "c")]) == 2
    captured = capsys.readouterr()
    assert json.loads(captured.out)["episodes"] == 2
    assert "only 0 of the 1 successful episodes" in captured.err and "--max-episodes" in captured.err
